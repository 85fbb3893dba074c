"""What a session reports about itself, and how it rides out a scene server crash: a real
scene-server process on loopback, in-process sessions, real multicast.

Regressions from the whole-system trial (tests/system): the stream never came back after the
server was killed and restarted, and there was no event for a participant's first decoded
frame (join lag) nor running totals of what was received and dropped.
"""

from __future__ import annotations

import asyncio
import dataclasses
import http.server
import json
import math
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest

from client.net.scene import SceneError
from client.outgoing import LocalVideo
from client.session import Session, SessionConfig, world_digest
from client.video.capture import SyntheticScene, SyntheticSource
from protocol import scene
from protocol.edit_batch import encode_batch
from tests.client.conftest import step_sessions
from tools.demo import free_port, wait_for_server
from worlds.builder import RoomSpec, build_world, spawn
from worlds.usd_store import save_world

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[2]
EDITOR = "reports-editor"


def _start_server(folder: Path, port: int) -> subprocess.Popen:
    command = [sys.executable, "-m", "tools.server_cli", "--worlds", str(folder / "worlds"),
               "--state", str(folder / "state.sqlite"), "--listen", f"127.0.0.1:{port}",
               "--mcast-if", "127.0.0.1", "--mcast-range", "239.255.240.0/24",
               "--token", f"{EDITOR}:editor"]  # fmt: skip
    log = folder / "server.log"
    with log.open("ab") as out:  # appended: a restarted server logs after the killed one
        process = subprocess.Popen(command, cwd=REPO, stdout=out, stderr=subprocess.STDOUT)
    wait_for_server(f"http://127.0.0.1:{port}", process, log)
    return process


@pytest.fixture
def served(tmp_path: Path):
    rooms = [RoomSpec("west", [(0, 0), (10, 0), (10, 6), (0, 6)]),
             RoomSpec("east", [(10, 0), (20, 0), (20, 6), (10, 6)])]  # fmt: skip
    world = build_world(rooms, [spawn(3, 3, 0.0), spawn(6, 3, math.pi)], name="reports",
                        base_group="239.255.240.0")  # fmt: skip
    save_world(world, tmp_path / "worlds" / "reports.usda")
    port = free_port()
    processes = [_start_server(tmp_path, port)]
    yield tmp_path, port, processes
    for process in processes:
        process.kill()
        process.wait()


def _edit(port: int, ceiling: float) -> int:
    request = urllib.request.Request(
        f"http://127.0.0.1:{port}/worlds/reports/edits", method="POST",
        data=encode_batch([scene.SetHeights(0, 0.0, ceiling)]),
        headers={"Authorization": f"Bearer {EDITOR}"},
    )  # fmt: skip
    with urllib.request.urlopen(request, timeout=5) as reply:
        return int(json.load(reply)["seq"])


def _kinds(session: Session, kind: str) -> list:
    return [e for e in session.events if e.kind == kind]


def test_the_stream_comes_back_after_the_server_is_killed_and_restarted(served) -> None:
    folder, port, processes = served
    bob = Session(SessionConfig(f"http://127.0.0.1:{port}", "reports", "bob", 160, 120))
    bob.connect(time.monotonic)
    try:
        processes[0].send_signal(signal.SIGKILL)
        processes[0].wait()
        assert step_sessions([bob], 10, lambda: _kinds(bob, "scene-lost"))
        processes.append(_start_server(folder, port))
        assert step_sessions([bob], 15, lambda: _kinds(bob, "scene-reconnected"))
        seq = _edit(port, 4.25)
        assert step_sessions([bob], 10, lambda: bob.assembled.version == seq)
        assert float(bob.compiled.world.rooms["ceiling"][0]) == pytest.approx(4.25)
        assert step_sessions([bob], 3, lambda: _kinds(bob, "stats")[-1].stats.version == seq)
        stats = _kinds(bob, "stats")[-1].stats
        assert stats.connected
        assert stats.digest == world_digest(bob.assembled.world)
    finally:
        bob.close(time.monotonic())


def test_first_frame_and_running_totals_are_reported(served) -> None:
    _, port, _ = served
    url = f"http://127.0.0.1:{port}"
    video = LocalVideo(SyntheticSource(SyntheticScene(seed=3)))
    ada = Session(SessionConfig(url, "reports", "ada", 160, 120, spawn=1), video=video)
    bob = Session(SessionConfig(url, "reports", "bob", 160, 120))
    for session in (ada, bob):
        session.connect(time.monotonic)
    try:
        assert step_sessions([ada, bob], 20, lambda: len(_kinds(bob, "stats")) >= 3)
        seen = _kinds(bob, "participant-seen")
        firsts = _kinds(bob, "first-frame")
        assert [e.ssrc for e in firsts] == [ada.outgoing.ssrc] == [e.ssrc for e in seen]
        assert seen[0].time <= firsts[0].time < seen[0].time + 0.5  # 10 frames a second
        totals = _kinds(bob, "stats")[-1].stats
        ada_heard = bob.table.participants[ada.outgoing.ssrc]
        assert totals.frames == ada_heard.frame_serial > 0
        assert totals.heard == 1 and totals.malformed == 0 and totals.updates_rejected == 0
        assert totals.scene_malformed == 0
        assert 0 < totals.datagrams <= bob.net.received_packets
        assert totals.bytes >= totals.datagrams * 12  # every one an RTP/RTCP packet at least
    finally:
        ada.close(time.monotonic())
        bob.close(time.monotonic())


def _served_manifest(port: int) -> scene.Manifest:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/worlds/reports", timeout=5) as reply:
        return scene.decode_manifest(reply.read())


def test_a_late_older_manifest_or_a_failed_fetch_does_not_wedge_the_world(served) -> None:
    """Regression (10% loss of every packet in tests/system/test_lossy_links.py): refreshes
    run side by side, an older one finished last and put its manifest back while the version
    stayed newer, so no later refresh fetched the newer geometry again."""
    _, port, _ = served
    bob = Session(SessionConfig(f"http://127.0.0.1:{port}", "reports", "bob", 160, 120))
    bob.connect(time.monotonic)
    try:
        _edit(port, 3.5)
        older = _served_manifest(port)
        seq = _edit(port, 3.75)
        assert step_sessions([bob], 10, lambda: bob.assembled.version == seq)
        bob.link.install(older)  # the slow refresh answering last
        assert bob.link.shared.manifest.version == seq
        # A newer version whose geometry cannot be fetched is not taken as held.
        missing = scene.ChunkRef("0" * 64, 10, scene.ChunkKind.ROOM, "west")
        broken = dataclasses.replace(older, version=seq + 1, chunks=(*older.chunks, missing))
        fetch = asyncio.run_coroutine_threadsafe(bob.link._fetch_missing(broken), bob.link._loop)
        with pytest.raises(SceneError):
            fetch.result(timeout=10)
        assert bob.link.shared.version == seq
        final = _edit(port, 4.0)
        assert step_sessions([bob], 10, lambda: bob.assembled.version == final)
        assert float(bob.compiled.world.rooms["ceiling"][0]) == pytest.approx(4.0)
    finally:
        bob.close(time.monotonic())


def _answering(body: bytes, status: int = 200) -> http.server.ThreadingHTTPServer:
    """A loopback HTTP server that answers every GET with `body`."""

    class Hostile(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args) -> None:
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Hostile)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


def test_a_broken_journal_answer_costs_one_repair_not_the_link(served) -> None:
    _, port, _ = served
    bob = Session(SessionConfig(f"http://127.0.0.1:{port}", "reports", "bob", 160, 120))
    bob.connect(time.monotonic)
    real = bob.link.address
    try:
        assert step_sessions([bob], 10, lambda: bob.assembled is not None)
        refused = [(b"not json", 200), (b"[1, 2]", 200), (b'{"updates": 5}', 200),
                   (b'{"updates": [7, null]}', 200), (b'{"updates": []}', 500)]  # fmt: skip
        # Too far behind, the server says resync: no updates, and the refresh that follows
        # the repair fetches the manifest (a raise would skip it, every time).
        resync = (b'{"resync": true, "manifest": {}}', 200)
        for body, status in [*refused, resync, (b'{"updates": ["zz", "00"]}', 200)]:
            hostile = _answering(body, status)
            bob.link.address = dataclasses.replace(
                real, server=f"http://127.0.0.1:{hostile.server_address[1]}"
            )
            repair = asyncio.run_coroutine_threadsafe(bob.link._repair(0), bob.link._loop)
            try:
                if (body, status) in refused:
                    with pytest.raises(SceneError, match="not a list of updates"):
                        repair.result(timeout=10)
                else:
                    repair.result(timeout=10)
            finally:
                hostile.shutdown()
        assert bob.link.shared.updates_rejected == 2  # the bad hex entries, counted
        bob.link.address = real
        final = _edit(port, 4.25)  # the link still follows the world
        assert step_sessions([bob], 10, lambda: bob.assembled.version == final)
    finally:
        bob.link.address = real
        bob.close(time.monotonic())
