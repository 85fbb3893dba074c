"""A scene server's chunks are as untrusted as its manifest: assembling the world a client
holds leaves malformed room chunks out (their rooms empty), never an exception that would
end the client's loop. Real chunks of a real packed world, some replaced by hostile ones."""

from __future__ import annotations

import numpy as np

from client.net.assembly import assemble_partial
from protocol import scene
from scene_server.manifest import chunk_ref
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
