"""A `room` array in a chunk that is not a room chunk (an exhibit chunk, or the meta chunk).
Assembly ignores it there (only a room chunk's room row is scattered), so it must not reach
the row checks either: before, one of another dtype raised ValueError and one of two rows
with a bad channel IndexError out of assemble_partial, past the link's ChunkError handling.
Real chunks of the museum sample, with the array added."""

from __future__ import annotations

import numpy as np
import pytest

from client.net.assembly import assemble_partial
from tests.client.test_hostile_room_geometry import SAMPLES, _exercise, _replaced, _served
from worlds.chunks import decode_container, encode_container
from worlds.model import ROOM_DTYPE


def _two_rooms_one_bad_channel() -> np.ndarray:
    rows = np.zeros(2, ROOM_DTYPE)
    rows["channel"][1] = 999  # the museum has no channel 999
    return rows


STRAY = {
    "int32 array": lambda: np.zeros(1, np.int32),
    "two room rows, a bad channel": _two_rooms_one_bad_channel,
}


@pytest.mark.parametrize("target", ["exhibit", "meta"])
@pytest.mark.parametrize("stray", sorted(STRAY))
def test_a_room_array_outside_a_room_chunk_is_ignored(target: str, stray: str) -> None:
    world = SAMPLES["museum"]
    manifest, held, packed = _served(world)
    chunk = packed.meta if target == "meta" else packed.exhibits[_with_exhibits(packed)][0]
    header, tables = decode_container(held[chunk])
    hostile = encode_container(header, {**tables, "room": STRAY[stray]()})
    manifest, held = _replaced(manifest, held, chunk, hostile)
    assembled = assemble_partial(manifest, held)
    assert assembled is not None
    assert assembled.malformed == ()  # what assembly ignores is no fault of the chunk
    assert len(assembled.world.things) == len(world.things)
    assert assembled.rooms_present == frozenset(range(len(world.rooms)))
    _exercise(assembled)


def _with_exhibits(packed) -> int:
    return next(room for room, exhibits in enumerate(packed.exhibits) if exhibits)
