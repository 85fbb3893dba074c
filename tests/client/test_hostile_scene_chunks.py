"""A scene server's chunks are as untrusted as its manifest: assembling the world a client
holds leaves malformed room chunks out (their rooms empty), never an exception that would
end the client's loop. Real chunks of a real packed world, some replaced by hostile ones.
When every room is malformed there is nothing to show: the chunks are still counted and
logged as they arrive, and the client says so in one line instead of waiting for a world."""

from __future__ import annotations

import logging
import subprocess
import sys
import time

import numpy as np
import pytest

from client.net import scene as net
from client.net.assembly import Unassembled, assemble_partial
from client.session import Session, SessionConfig
from protocol import scene
from scene_server.manifest import chunk_ref
from tests.client.conftest import REPO, two_rooms
from tests.client.test_hostile_room_geometry import _replaced, _served, _with_column
from tests.client.test_texture_budget import _scene_server
from tests.protocol.test_scene import VECTORS
from tests.scene_server.conftest import gallery_world
from worlds.chunks import PackedWorld, encode_container, pack_world
from worlds.compiled import compile_world
from worlds.model import World


def _packed() -> tuple[World, PackedWorld, scene.Manifest]:
    world = gallery_world()
    packed = pack_world(compile_world(world, {}))
    index = {chunk_id: i for i, chunk_id in enumerate(packed.chunks)}
    channel = scene.ChannelRef("239.255.0.2", 5000)
    rooms = tuple(
        scene.RoomEntry(f"r{room}", (0.0,) * 4, (), channel, (index[packed.rooms[room]],))
        for room in range(len(world.rooms))
    )
    refs = tuple(chunk_ref(world, c) for c in packed.chunks.values())
    update_group = scene.ChannelRef("239.255.0.1", 5000)
    manifest = scene.Manifest("g", 1, rooms, (), refs, VECTORS["public_key"], update_group)
    return world, packed, manifest


def _with_room_chunk(manifest: scene.Manifest, room: int, data: bytes) -> scene.Manifest:
    """`manifest` with room `room`'s geometry chunk replaced by `data` (its real id)."""
    ref = scene.ChunkRef(scene.chunk_id(data), len(data), scene.ChunkKind.ROOM)
    rooms = list(manifest.rooms)
    rooms[room] = scene.RoomEntry(
        "hostile", (0.0,) * 4, (), rooms[room].channel, (len(manifest.chunks),)
    )
    return scene.Manifest(
        manifest.world, manifest.version, tuple(rooms), (), (*manifest.chunks, ref),
        manifest.server_key, manifest.update_group,
    )  # fmt: skip


def test_honest_chunks_assemble_the_whole_world() -> None:
    world, packed, manifest = _packed()
    held = {c.id: c.data for c in packed.chunks.values()}
    assembled = assemble_partial(manifest, held)
    assert assembled is not None and assembled.rooms_present == frozenset(range(len(world.rooms)))
    np.testing.assert_array_equal(assembled.world.walls, world.walls)


def test_a_room_chunk_that_does_not_decode_is_left_out_and_the_rest_shows() -> None:
    world, packed, manifest = _packed()
    garbage = b"not a geometry chunk"
    held = {c.id: c.data for c in packed.chunks.values()} | {scene.chunk_id(garbage): garbage}
    assembled = assemble_partial(_with_room_chunk(manifest, 0, garbage), held)
    assert assembled is not None
    assert assembled.rooms_present == frozenset(range(1, len(world.rooms)))
    assert [p.chunk for p in assembled.malformed] == [scene.chunk_id(garbage)]


def test_a_wall_index_without_walls_does_not_reach_outside_the_world() -> None:
    world, packed, manifest = _packed()
    hostile = encode_container(
        {"kind": "room", "room": 0},
        {"room": world.rooms[0:1], "wall_index": np.array([10**6], np.int32)},
    )
    held = {c.id: c.data for c in packed.chunks.values()} | {scene.chunk_id(hostile): hostile}
    assembled = assemble_partial(_with_room_chunk(manifest, 0, hostile), held)
    assert assembled is not None  # the other rooms still show
    ours = np.flatnonzero((world.walls["front"] == 0) & (world.walls["back"] < 0))
    assert ours.size and (assembled.world.walls["front"][ours] < 0).all()  # made inert


def test_a_world_whose_room_chunks_are_all_malformed_reports_every_one() -> None:
    world, packed, manifest = _packed()
    held = {c.id: c.data for c in packed.chunks.values()}
    for room in range(len(world.rooms)):
        garbage = f"not the chunk of room {room}".encode()
        manifest = _with_room_chunk(manifest, room, garbage)
        held[scene.chunk_id(garbage)] = garbage
    assembled = assemble_partial(manifest, held)
    assert isinstance(assembled, Unassembled)
    rooms = {manifest.room_geometry(r).id for r in range(len(world.rooms))}
    assert {p.chunk for p in assembled.malformed} == rooms


def _rooms_hostile(
    name: str, block: int, rooms: slice = slice(None)
) -> tuple[scene.Manifest, dict[str, bytes]]:
    """Two rooms served (the spawn in the first), with the room chunks of `rooms` each
    having its first wall point at a vertex not there."""
    manifest, held, packed = _served(two_rooms(name, block))
    for chunk in packed.rooms[rooms]:
        hostile = _with_column(held[chunk], "walls", "v0", 0, 10**6)
        manifest, held = _replaced(manifest, held, chunk, hostile)
    spawn = scene.SpawnPoint(3.0, 3.0, 0.0, 0.0, 0)
    update = scene.ChannelRef(f"239.255.253.{block}", 50010)
    manifest = scene.Manifest(
        manifest.world, 1, manifest.rooms, (spawn,), manifest.chunks, manifest.server_key,
        update, (), (),
    )  # fmt: skip
    return manifest, held


def test_a_session_counts_and_logs_malformed_rooms_as_they_come_with_no_sound_room(caplog):
    manifest, held = _rooms_hostile("all-malformed", 25)
    caplog.set_level(logging.WARNING, logger=net.__name__)
    with _scene_server(manifest, held) as url:
        session = Session(SessionConfig(url, manifest.world, "ada", 64, 48))
        started = time.monotonic()
        try:
            with pytest.raises(net.SceneError, match=r"every room of the world .* came malformed"):
                session.connect(time.monotonic)
            waited = time.monotonic() - started
            malformed = session.link.shared.scene_malformed
        finally:
            session.close(time.monotonic())
    assert malformed == len(manifest.rooms)  # each counted once, with no room to show
    warnings = [r.getMessage() for r in caplog.records if "left out" in r.getMessage()]
    assert len(warnings) == len(manifest.rooms) and all("v0 is 1000000" in w for w in warnings)
    assert waited < 10  # said once every room had come, not after waiting for a world


def test_the_client_says_in_one_line_that_the_worlds_rooms_were_all_malformed() -> None:
    manifest, held = _rooms_hostile("all-malformed-cli", 26)
    with _scene_server(manifest, held) as url:
        command = [sys.executable, "-m", "tools.client_cli", "--server", url, "--world",
                   manifest.world, "--name", "ada", "--headless", "--no-video",
                   "--no-audio"]  # fmt: skip
        done = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 1, done.stderr
    assert "Traceback" not in done.stderr
    lines = [line for line in done.stderr.splitlines() if line.startswith("cuvr-client:")]
    assert lines[-1].startswith("cuvr-client: http://127.0.0.1:"), done.stderr
    assert "every room of the world 'all-malformed-cli' came malformed" in lines[-1]
    left_out = [line for line in lines if line.endswith("; left out")]
    assert len(left_out) == len(manifest.rooms), done.stderr


def test_a_malformed_spawn_room_is_arrived_beside_at_once(caplog):
    """The spawn room's chunk will not come whole, so the client does not wait the world's
    whole allowance for it: it arrives in the room that did come."""
    manifest, held = _rooms_hostile("spawn-malformed", 27, slice(0, 1))
    caplog.set_level(logging.WARNING, logger=net.__name__)
    with _scene_server(manifest, held) as url:
        session = Session(SessionConfig(url, manifest.world, "ada", 64, 48))
        started = time.monotonic()
        try:
            session.connect(time.monotonic)
            waited = time.monotonic() - started
            assert session.assembled.rooms_present == frozenset({1})
            assert session.room == 1 == session.compiled.room_at(session.x, session.y)
        finally:
            session.close(time.monotonic())
    assert waited < 10, waited  # the world's allowance is 15 s
    said = [r.getMessage() for r in caplog.records]
    assert any("room chunk of room 0" in line and "left out" in line for line in said), said
    assert "spawn room 'west' came malformed; arriving in 'east' instead" in said[-1], said
