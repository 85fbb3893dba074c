"""Packing a world into content-addressed chunks and assembling it back."""

import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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
from worlds.model import World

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
