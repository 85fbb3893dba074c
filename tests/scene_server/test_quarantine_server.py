"""A real `cuvr-scene-server` keeps freed groups in quarantine: a room asking for one gets
another, an edit that would need one is refused 409 saying when the first is free again, a
restart keeps the quarantine, and once it is over the group is handed out, lowest first."""

from __future__ import annotations

import calendar
import json
import math
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import aiohttp

from protocol import scene
from scene_server.allocation import utc
from scene_server.store import StateStore
from tests.scene_server.conftest import REPO, ServerProcess
from tests.scene_server.test_hostile_start import assert_one_line, start
from tests.scene_server.test_server_process import _manifest, _post, run
from tools.demo import free_port
from tools.server_cli import MAX_QUARANTINE_WAIT_S, PROGRESS_EVERY_S
from worlds.builder import RoomSpec, build_world
from worlds.usd_store import save_world

RANGE = "239.255.252.0/29"  # six groups, of this file's tests only
QUARANTINE = 15.0  # long enough to span a restart on a busy machine
WAITED = 20.0  # a quarantine a restart waits out, still seeing a progress line after it
FREE_AT = re.compile(r"free again in \d+ s, at (\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ)")


def tiny_world(name: str = "tiny", rooms: int = 3):
    """Rooms asking for the range's first groups: the three of `tiny` take three, its update
    group the fourth, so two are left."""
    specs = [RoomSpec(f"r{i}", [(4 * i, 0), (4 * i + 4, 0), (4 * i + 4, 4), (4 * i, 4)])
             for i in range(rooms)]  # fmt: skip
    return build_world(specs, name=name, base_group="239.255.252.0")


def _group(r: int) -> str:
    return f"239.255.252.{r}"


def _outside(r: int) -> str:
    """A request outside the range, room r's own (rooms asking alike would share a group)."""
    return f"239.254.0.{r + 1}"


def _groups(manifest: scene.Manifest) -> list[str]:
    return [room.channel.group for room in manifest.rooms]


def _edit(server: ServerProcess, ops: list[scene.Op]) -> tuple[int, object, scene.Manifest]:
    async def go():
        async with aiohttp.ClientSession() as session:
            status, body = await _post(session, server.url, "tiny", ops)
            return status, body, await _manifest(session, server.url, "tiny")

    return run(go())


def _free_at(body: object) -> float:
    (named,) = FREE_AT.findall(body["error"])
    return calendar.timegm(time.strptime(named, "%Y-%m-%dT%H:%M:%SZ"))


def test_freed_groups_wait_out_their_quarantine_across_a_restart(tmp_path, server_process):
    worlds, state = tmp_path / "worlds", tmp_path / "state.sqlite"
    save_world(tiny_world(), worlds / "tiny.usda")
    flags = ("--mcast-range", RANGE, "--mcast-quarantine", str(QUARANTINE))
    server = server_process(worlds, *flags, state=state)
    first = time.time()
    status, _, manifest = _edit(server, [scene.SetChannel(0, _outside(0), 50000)])
    freed = time.time()  # r0's group was freed between `first` and now
    assert status == 200 and _groups(manifest) == [_group(5), _group(2), _group(3)]
    # r1 asks for the group r0 gave up: it is in quarantine, so r1 gets the last free one.
    status, _, manifest = _edit(server, [scene.SetChannel(1, _group(1), 50000)])
    assert status == 200 and _groups(manifest) == [_group(5), _group(6), _group(3)]
    status, body, after = _edit(server, [scene.SetChannel(2, _outside(2), 50000)])
    assert status == 409 and after == manifest, body
    assert "only 0 of its 6 left" in body["error"], body
    assert f"2 more are in quarantine for {QUARANTINE:g} s" in body["error"], body
    free_at = _free_at(body)
    assert math.ceil(first + QUARANTINE) <= free_at <= math.ceil(freed + QUARANTINE)
    server.kill(signal.SIGTERM)
    logged = [json.loads(line) for line in server.log.read_text().splitlines()]
    assert [(e["group"], e["quarantine_s"]) for e in logged if e["event"] == "channel freed"] == [
        (_group(1), QUARANTINE),
        (_group(2), QUARANTINE),
    ]

    restarted = server_process(worlds, *flags, state=state)
    status, body, after = _edit(restarted, [scene.SetChannel(2, _outside(2), 50000)])
    assert time.time() < free_at, "the restart took longer than the quarantine"
    assert status == 409 and after == manifest and _free_at(body) == free_at, body
    time.sleep(max(free_at - time.time(), 0) + 0.2)
    status, _, manifest = _edit(restarted, [scene.SetChannel(2, _outside(2), 50000)])
    assert status == 200 and _groups(manifest) == [_group(5), _group(6), _group(1)]


def _two_in_quarantine(tmp_path, server_process) -> tuple[Path, Path, float]:
    """A real run frees r0's and r1's groups (they move to the two free ones), then a second
    world of one room is added: it needs two groups, which the range holds beside tiny's
    four, but none is free, and two are in quarantine. Returns when the second was freed."""
    worlds, state = tmp_path / "worlds", tmp_path / "state.sqlite"
    save_world(tiny_world(), worlds / "tiny.usda")
    server = server_process(worlds, "--mcast-range", RANGE, state=state)
    for room in range(2):
        assert _edit(server, [scene.SetChannel(room, _outside(room), 50000)])[0] == 200
    server.kill(signal.SIGTERM)
    save_world(tiny_world("more", rooms=1), worlds / "more.usda")
    store = StateStore(state)
    freed = store.freed()
    store.close()
    assert sorted(freed) == [_group(1), _group(2)]
    return worlds, state, max(freed.values())


def _events(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line.startswith("{")]


def test_a_start_that_needs_quarantined_groups_waits_for_them(tmp_path, server_process):
    worlds, state, freed = _two_in_quarantine(tmp_path, server_process)
    flags = ("--mcast-range", RANGE, "--mcast-quarantine", str(WAITED))
    server = server_process(worlds, *flags, state=state)
    events = _events(server.log.read_text())
    served = time.time()
    names = [e["event"] for e in events]
    (waiting,) = [e for e in events if e["event"] == "waiting for groups in quarantine"]
    progress = [e for e in events if e["event"] == "still waiting for groups in quarantine"]
    (listening,) = [e for e in events if e["event"] == "listening"]
    assert waiting["groups"] == [_group(1), _group(2)] and waiting["until"] == utc(freed + WAITED)
    assert f"({_group(1)}, {_group(2)}); serving in {waiting['wait_s']} s" in waiting["message"]
    assert waiting["wait_s"] > PROGRESS_EVERY_S + 1, "the restart took too long to see progress"
    # A line every PROGRESS_EVERY_S while it waits, counting down; serving only once free.
    lefts = [e["left_s"] for e in progress]
    assert lefts and lefts == sorted(lefts, reverse=True) and lefts[0] < waiting["wait_s"]
    assert all(e["until"] == waiting["until"] for e in progress)
    assert names.index("waiting for groups in quarantine") < names.index("listening")
    assert listening["ts"] >= freed + WAITED and served >= freed + WAITED
    assert "Traceback" not in server.log.read_text()

    async def fetch():
        async with aiohttp.ClientSession() as session:
            return await _manifest(session, server.url, "more")

    more = run(fetch())
    server.kill(signal.SIGTERM)
    channels = [room.channel.group for room in more.rooms] + [more.update_group.group]
    assert sorted(channels) == [_group(1), _group(2)]


def _starting(worlds: Path, state: Path, log: Path, *flags: str) -> subprocess.Popen:
    command = [sys.executable, "-m", "tools.server_cli", "--worlds", str(worlds), "--state",
               str(state), "--listen", f"127.0.0.1:{free_port()}", "--mcast-if", "127.0.0.1",
               "--mcast-range", RANGE, *flags]  # fmt: skip
    with log.open("wb") as out:
        return subprocess.Popen(command, cwd=REPO, stdout=out, stderr=subprocess.STDOUT)


def _wait_for_event(process: subprocess.Popen, log: Path, event: str) -> None:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and process.poll() is None:
        if any(e["event"] == event for e in _events(log.read_text())):
            return
        time.sleep(0.1)
    raise AssertionError(f"no {event!r} line: {log.read_text()[-1500:]}")


def test_a_stop_signal_ends_the_wait_cleanly(tmp_path, server_process):
    worlds, state, _ = _two_in_quarantine(tmp_path, server_process)
    for sig, status in ((signal.SIGTERM, 0), (signal.SIGINT, 130)):
        log = tmp_path / f"{sig.name}.log"
        process = _starting(worlds, state, log)  # the default quarantine, 60 s
        try:
            _wait_for_event(process, log, "waiting for groups in quarantine")
            process.send_signal(sig)
            assert process.wait(timeout=10) == status
        finally:
            if process.poll() is None:
                process.kill()
        text = log.read_text()
        assert "Traceback" not in text, text
        (stopped,) = [e for e in _events(text) if e["event"] == "stopped"]
        assert stopped["signal"] == sig.name
        store = StateStore(state)
        try:
            assert {a.world for a in store.allocations()} == {"tiny"}  # nothing taken
        finally:
            store.close()


def test_a_start_that_would_wait_too_long_or_cannot_fit_is_one_line(tmp_path, server_process):
    worlds, state, _ = _two_in_quarantine(tmp_path, server_process)
    long = str(MAX_QUARANTINE_WAIT_S * 6)
    refused = start("--worlds", worlds, "--state", state, "--listen", "127.0.0.1:0",
                    "--mcast-range", RANGE, "--mcast-quarantine", long)  # fmt: skip
    assert_one_line(refused, f"{RANGE} is full", f"({_group(1)}, {_group(2)})",
                    f"longer than a start waits ({MAX_QUARANTINE_WAIT_S:g} s)")  # fmt: skip
    assert "waiting for groups in quarantine" not in refused.stderr
    # A world the range could never hold beside the others does not wait either.
    save_world(tiny_world("big", rooms=2), worlds / "big.usda")
    never = start("--worlds", worlds, "--state", state, "--listen", "127.0.0.1:0",
                  "--mcast-range", RANGE)  # fmt: skip
    assert_one_line(never, "multicast groups", f"the range {RANGE} holds 6")
    assert "waiting for groups in quarantine" not in never.stderr
    bad = start("--worlds", worlds, "--state", state, "--mcast-range", RANGE,
                "--mcast-quarantine", "nan")  # fmt: skip
    assert_one_line(bad, "multicast quarantine nan is not 0 (off) or a number of seconds")
