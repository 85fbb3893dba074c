"""One hostile peer against a real server process: it must not starve the others, grow the
server without bound, flood the operator's log or end streams it has no business ending."""

from __future__ import annotations

import asyncio
import json
import re
import socket
import sys
import time
from pathlib import Path

import aiohttp
import pytest

from protocol import scene
from scene_server.server import MAX_FINDINGS
from tests.scene_server.conftest import EDITOR, Launcher, ServerProcess, free_port
from tests.scene_server.test_server_process import (
    _manifest,
    _mcast_range,
    _post,
    _spawn_pose,
    run,
)
from worlds.synthetic import lattice_world
from worlds.usd_store import save_world


def limited_server(
    gallery_dir: Path, server_process: Launcher, tmp_path: Path, limits: str
) -> ServerProcess:
    port = free_port()
    config = tmp_path / "server.toml"
    config.write_text(f'worlds_dir = "{gallery_dir}"\nlisten = "127.0.0.1:{port}"\n'
                      f'state_path = "state.sqlite"\n[limits]\n{limits}')  # fmt: skip
    command = [sys.executable, "-m", "tools.server_cli", "--config", str(config), *_mcast_range()]
    return server_process.command(command, port)


def test_one_address_cannot_take_every_connection(gallery_dir, server_process, tmp_path):
    server = limited_server(gallery_dir, server_process, tmp_path, "max_connections_per_peer = 2\n")
    stream, worlds = f"{server.url}/worlds/gallery/stream", f"{server.url}/worlds"

    async def crowd():
        # Another client address on the loopback: 127.0.0.0/8 is all this machine.
        elsewhere = aiohttp.TCPConnector(local_addr=("127.0.0.2", 0))
        async with (
            aiohttp.ClientSession() as hog,
            aiohttp.ClientSession(connector=elsewhere) as other,
        ):
            async with hog.ws_connect(stream), hog.ws_connect(stream):
                async with hog.get(worlds) as reply:
                    refused = reply.status, (await reply.json())["error"]
                async with other.get(worlds) as reply:
                    served = reply.status
            await asyncio.sleep(0.2)
            async with hog.get(worlds) as reply:
                return refused, served, reply.status

    (status, message), served, after = run(crowd())
    assert status == 429 and "too many connections from your address" in message
    assert served == 200 and after == 200


def test_a_stream_that_never_speaks_is_closed_and_a_quiet_one_is_not(
    gallery_dir, server_process, tmp_path
):
    server = limited_server(gallery_dir, server_process, tmp_path, "first_frame_seconds = 0.5\n")
    stream = f"{server.url}/worlds/gallery/stream"

    async def silent_then_quiet():
        async with aiohttp.ClientSession() as session:
            manifest = await _manifest(session, server.url, "gallery")
            async with session.ws_connect(stream) as silent:
                refusal = scene.decode_server_frame((await silent.receive(timeout=10)).data)
                await silent.receive(timeout=10)
            async with session.ws_connect(stream, max_msg_size=0) as quiet:
                await quiet.send_str(scene.encode_text_frame(scene.Hello("gallery")))
                await quiet.send_str(scene.encode_text_frame(_spawn_pose(manifest)))
                while not isinstance(scene.decode_server_frame((await quiet.receive()).data),
                                     scene.Done):  # fmt: skip
                    pass
                with pytest.raises(asyncio.TimeoutError):  # no frame, and no close either
                    await quiet.receive(timeout=1.5)
        return refusal, silent.close_code

    refusal, code = run(silent_then_quiet())
    assert isinstance(refusal, scene.Error) and "no Hello or pose within 0.5 s" in refusal.message
    assert code == 1008


def _resident_mib(server: ServerProcess) -> float:
    status = Path(f"/proc/{server.process.pid}/status").read_text()
    return (
        int(next(line.split()[1] for line in status.splitlines() if line.startswith("VmRSS")))
        / 1024
    )


def test_hellos_full_of_unknown_chunk_ids_do_not_grow_the_server(gallery_dir, server_process):
    """Each Hello's ids were added to the stream's set: 20 Hellos of 100,000 made-up ids grew
    the server by about 20 MB each, until the socket closed."""
    server = server_process(gallery_dir, *_mcast_range())

    def hello(batch: int) -> str:
        made_up = (scene.chunk_id(b"%d %d" % (batch, i)) for i in range(scene.MAX_HAVE))
        return scene.encode_text_frame(scene.Hello("gallery", tuple(made_up)))

    async def flood():
        stream = f"{server.url}/worlds/gallery/stream"
        async with aiohttp.ClientSession() as session, session.ws_connect(stream) as ws:
            await ws.send_str(hello(0))
            await asyncio.sleep(1)
            before = _resident_mib(server)
            for batch in range(1, 21):
                await ws.send_str(hello(batch))
            await asyncio.sleep(3)  # every Hello read and handled
            return before, _resident_mib(server), ws.closed

    before, after, closed = run(flood())
    assert not closed and server.alive()
    assert after - before < 100, (before, after)  # it was ~400 MiB more


def test_requests_that_do_not_parse_are_short_json_lines(gallery_dir, server_process):
    server = server_process(gallery_dir, *_mcast_range())
    garbage = [
        b"GET / HTTP/9.9\r\n\r\n",
        b"GET /\x00 HTTP/1.1\r\nHost: x\r\n\r\n",
        b"POST / HTTP/1.1\r\nContent-Length: 5\r\nTransfer-Encoding: chunked\r\n\r\n",
    ]
    replies = []
    for index in range(60):  # a flood: at most a few lines a second may reach the log
        with socket.create_connection(("127.0.0.1", server.port), timeout=10) as connection:
            connection.sendall(garbage[index % len(garbage)])
            replies.append(connection.recv(64))
    time.sleep(1.2)  # a new second: the next bad request's line counts those left out
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as connection:
        connection.sendall(garbage[0])
        connection.recv(64)
    assert all(b" 400 Bad Request" in reply for reply in replies), replies[:3]
    lines = server.log.read_text().splitlines()
    entries = [json.loads(line) for line in lines]  # every line is one JSON object
    bad = [e for e in entries if e["event"] == "bad request"]
    assert 1 <= len(bad) < 30 and all(e["level"] == "warning" and e["peer"] for e in bad)
    assert "traceback" not in json.dumps(bad) and sum(e["left_out"] for e in bad) > 0
    assert server.alive()


def test_numbers_out_of_range_in_a_path_or_query_are_4xx(gallery_dir, server_process):
    server = server_process(gallery_dir, *_mcast_range())

    async def ask():
        statuses = {}
        async with aiohttp.ClientSession() as session:
            for path in ("/worlds/gallery/updates?since=99999999999999999999999999999",
                         "/worlds/gallery/updates?since=-1", "/worlds/gallery/rooms/%D9%A3.sdp",
                         "/worlds/gallery/rooms/%20%201.sdp",
                         f"/worlds/gallery/rooms/{'1' * 5000}.sdp"):  # fmt: skip
                async with session.get(server.url + path) as reply:
                    statuses[path] = reply.status
            async with session.get(f"{server.url}/worlds/gallery/rooms/1.sdp") as reply:
                statuses["room 1"] = reply.status
        return statuses

    statuses = run(ask())
    assert list(statuses.values()) == [400, 400, 404, 404, 404, 200], statuses
    assert '"request failed"' not in server.log.read_text()


def test_a_pose_far_beyond_the_world_is_still_a_pose(gallery_dir, server_process):
    """x = 1e308 and a yaw of 1e300 radians overflowed the quantising and ended the stream
    silently."""
    server = server_process(gallery_dir, *_mcast_range())

    async def stream_from_far_away():
        stream = f"{server.url}/worlds/gallery/stream"
        async with (
            aiohttp.ClientSession() as session,
            session.ws_connect(stream, max_msg_size=0) as ws,
        ):
            await ws.send_str(scene.encode_text_frame(scene.Hello("gallery")))
            far = scene.PoseUpdate(1e308, -1e308, 0.0, 1e300, 1.5)
            await ws.send_str(scene.encode_text_frame(far))
            kinds = []
            while not kinds or kinds[-1] is not scene.Done:
                kinds.append(type(scene.decode_server_frame((await ws.receive()).data)))
            return kinds

    kinds = run(stream_from_far_away())
    assert kinds.count(scene.Chunk) > 1 and scene.Error not in kinds


def test_a_client_gone_mid_body_is_no_server_error(gallery_dir, server_process):
    server = server_process(gallery_dir, *_mcast_range())
    head = (f"POST /worlds/gallery/edits HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {EDITOR}\r\n"
            "Content-Length: 100000\r\n\r\n").encode()  # fmt: skip
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as connection:
        connection.sendall(head + b"{" * 1000)
    deadline = time.monotonic() + 10
    while '"client went away"' not in server.log.read_text() and time.monotonic() < deadline:
        time.sleep(0.1)
    events = [json.loads(line) for line in server.log.read_text().splitlines()]
    gone = [e for e in events if e["event"] == "client went away"]
    assert [e["level"] for e in gone] == ["info"] and gone[0]["path"] == "/worlds/gallery/edits"
    assert not any(e["level"] == "error" for e in events) and server.alive()


def test_a_batch_that_breaks_every_room_gets_the_first_findings(server_process, tmp_path):
    """A 422 carried one finding per broken wall or room, however many."""
    save_world(lattice_world(12, 12), tmp_path / "worlds" / "grid.usda")
    server = server_process(tmp_path / "worlds", *_mcast_range())
    upside_down = [scene.SetHeights(room, 3.0, 1.0) for room in range(144)]

    async def edit():
        async with aiohttp.ClientSession() as session:
            return await _post(session, server.url, "grid", upside_down)

    status, body = run(edit())
    assert status == 422 and len(body["findings"]) == MAX_FINDINGS
    total = int(re.search(r"the first \d+ of (\d+) findings", body["error"]).group(1))
    assert total >= 144
