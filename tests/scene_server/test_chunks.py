"""Packing a world into content-addressed chunks and assembling it back."""

import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from worlds.builder import RoomSpec, build_world, exhibit, spawn
from worlds.chunks import (
    MAGIC,
    MAX_TEXTURE_SIDE,
    ChunkError,
    assemble_world,
    chunk_id,
    decode_container,
    decode_texture,
    pack_world,
)
from worlds.compiled import compile_world
from worlds.model import NO_INDEX, ThingKind, World

TABLES = ("vertices", "walls", "rooms", "things")


def assert_same_world(a: World, b: World) -> None:
    for name in TABLES:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    for name in ("room_names", "textures", "channels", "links", "sources", "name"):
        assert getattr(a, name) == getattr(b, name), name


def _assemble(packed):
    chunks = packed.chunks
    return assemble_world(
        chunks[packed.meta].data,
        [chunks[c].data for c in packed.rooms],
        [chunks[c].data for room in packed.exhibits for c in room],
    )


def test_gallery_round_trips_and_ids_are_sha256(gallery):
    compiled = compile_world(gallery)
    packed = pack_world(compiled)
    assert_same_world(_assemble(packed), gallery)
    for cid, chunk in packed.chunks.items():
        assert cid == chunk.id == chunk_id(chunk.data)
    # Every texture level decodes to the compiled atlas's texels.
    mips = compiled.mips
    for texture, levels in enumerate(packed.texture_levels):
        first = mips.first_level[texture]
        for level, cid in enumerate(reversed(levels)):
            row = mips.levels[first + level]
            offset, w, h = int(row["offset"]), int(row["width"]), int(row["height"])
            expected = mips.texels[offset : offset + w * h].reshape(h, w, 3)
            np.testing.assert_array_equal(decode_texture(packed.chunks[cid].data), expected)


def test_packing_is_deterministic(gallery):
    assert set(pack_world(compile_world(gallery)).chunks) == set(
        pack_world(compile_world(gallery)).chunks
    )


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_damaged_chunks_raise_chunk_error_only(gallery, data):
    packed = pack_world(compile_world(gallery))
    raw = packed.chunks[data.draw(st.sampled_from([packed.meta, *packed.rooms]))].data
    changed = bytearray(raw)
    for _ in range(data.draw(st.integers(1, 6))):
        changed[data.draw(st.integers(0, len(changed) - 1))] = data.draw(st.integers(0, 255))
    cut = bytes(changed[: data.draw(st.integers(0, len(changed)))])
    for candidate in (bytes(changed), cut):
        try:
            decode_container(candidate)
            assemble_world(candidate, [packed.chunks[c].data for c in packed.rooms])
        except ChunkError:
            pass


def test_a_header_nested_past_the_parsers_depth_is_a_chunk_error():
    """A chunk off the network may carry a 1 MiB header: 100,000 nested '[' raised
    RecursionError, which no caller expects."""
    header = b"[" * 100_000
    with pytest.raises(ChunkError, match="header is not valid JSON"):
        decode_container(MAGIC + struct.pack(">I", len(header)) + header)


def _png_header(width: int, height: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    return (
        b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + chunk + struct.pack(">I", zlib.crc32(chunk))
    )


def test_texture_bomb_is_refused_before_decoding():
    with pytest.raises(ChunkError, match="over the size limit"):
        decode_texture(_png_header(MAX_TEXTURE_SIDE * 16, MAX_TEXTURE_SIDE * 16) + b"\0" * 64)
    with pytest.raises(ChunkError, match="not a PNG"):
        decode_texture(b"GIF89a" + b"\0" * 40)


@st.composite
def grid_worlds(draw) -> World:
    """Some cells of a grid as rooms (neighbours share portals), each with its own wall
    texture, and spawns and exhibits dropped anywhere, some of them outside every room."""
    cells = draw(st.sets(st.tuples(st.integers(0, 4), st.integers(0, 4)), min_size=1))
    rooms = [
        RoomSpec(f"r{i}_{j}", [(i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)], wall_tex=f"w{i}{j}")
        for i, j in sorted(cells)
    ]
    spot = st.tuples(st.floats(-1, 6), st.floats(-1, 6))
    things = [spawn(x, y) for x, y in draw(st.lists(spot, max_size=6))]
    pictures = st.sampled_from(["w00", "w11", "photo"])
    things += [exhibit(x, y, 0.0, draw(pictures)) for x, y in draw(st.lists(spot, max_size=6))]
    return build_world(rooms, things)


@settings(max_examples=60, deadline=None)
@given(grid_worlds())
def test_each_room_chunk_holds_what_touches_or_stands_in_that_room(world):
    compiled = compile_world(world)
    packed = pack_world(compiled)
    walls, things = world.walls, world.things
    standing = [compiled.room_at(x, y) for x, y in zip(things["x"], things["y"], strict=True)]
    names = world.texture_names
    for room, cid in enumerate(packed.rooms):
        _, tables = decode_container(packed.chunks[cid].data)
        touching = [w for w in range(len(walls)) if room in (walls["front"][w], walls["back"][w])]
        assert tables["wall_index"].tolist() == touching
        stood = [t for t in range(len(things)) if standing[t] == room]
        plain = [t for t in stood if things["kind"][t] != ThingKind.EXHIBIT]
        assert tables["thing_index"].tolist() == plain
        shown = {int(world.rooms[room][column]) for column in ("floor_tex", "ceiling_tex")}
        for w in touching:
            side = "front" if walls["front"][w] == room else "back"
            shown |= {int(walls[f"{side}_{part}"][w]) for part in ("upper", "middle", "lower")}
        for t in set(stood) - set(plain):
            source = world.sources[things["ref"][t]]
            shown |= {names.index(source)} if source in names else set()
        assert packed.room_textures[room] == tuple(sorted(shown - {NO_INDEX}))
        exhibits = [decode_container(packed.chunks[e].data)[1] for e in packed.exhibits[room]]
        assert [int(e["thing_index"][0]) for e in exhibits] == sorted(set(stood) - set(plain))
