"""A real `cuvr-scene-server` keeps freed groups in quarantine: a room asking for one gets
another, an edit that would need one is refused 409 saying when the first is free again, a
restart keeps the quarantine, and once it is over the group is handed out, lowest first."""

from __future__ import annotations

import calendar
import json
import math
import re
import signal
import time

import aiohttp

from protocol import scene
from tests.scene_server.conftest import ServerProcess
from tests.scene_server.test_hostile_start import assert_one_line, start
from tests.scene_server.test_server_process import _manifest, _post, run
from worlds.builder import RoomSpec, build_world
from worlds.usd_store import save_world

RANGE = "239.255.252.0/29"  # six groups, of this file's tests only
QUARANTINE = 15.0  # long enough to span a restart on a busy machine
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


def test_a_start_that_needs_a_quarantined_group_is_one_line(tmp_path, server_process):
    worlds, state = tmp_path / "worlds", tmp_path / "state.sqlite"
    save_world(tiny_world(), worlds / "tiny.usda")
    flags = ("--mcast-range", RANGE)  # the default quarantine, 60 s
    server = server_process(worlds, *flags, state=state)
    for room in range(2):  # r0 and r1 to the two free groups: theirs are freed
        assert _edit(server, [scene.SetChannel(room, _outside(room), 50000)])[0] == 200
    server.kill(signal.SIGTERM)
    # A second world of one room needs two groups: the range holds them beside tiny's four,
    # but none is free, and two are in quarantine.
    save_world(tiny_world("more", rooms=1), worlds / "more.usda")
    refused = start("--worlds", worlds, "--state", state, "--listen", "127.0.0.1:0", *flags)
    assert_one_line(refused, f"{RANGE} is full", "2 more are in quarantine for 60 s")
    bad = start("--worlds", worlds, "--state", state, *flags, "--mcast-quarantine", "nan")
    assert_one_line(bad, "multicast quarantine nan is not 0 (off) or a number of seconds")
