"""Room chunks whose indices or numbers are not the world's: the chunk is left out (its room
stays empty, the link counts it once in `scene_malformed`), the rest of the world still shows,
and nothing the client does with the world afterwards (compile, render, walk, sprites) raises.
Real chunks of real packed worlds (the sample worlds), mutated."""

from __future__ import annotations

import json
import logging
import math
import struct
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

from client import movement
from client.net import scene as net
from client.net.assembly import (
    INDEX_COLUMNS,
    MAX_CYLINDER_FACETS,
    MAX_TABLE_ROWS,
    Assembled,
    assemble_partial,
)
from client.render.renderer import Renderer, camera_in_room
from client.render.sprites import cylinder_sprites, exhibit_sprites
from client.session import Session, SessionConfig
from protocol import scene
from scene_server.manifest import chunk_ref
from tests.client.conftest import step_sessions, two_rooms
from tests.client.test_texture_budget import _scene_server
from tests.protocol.test_scene import VECTORS
from worlds import samples
from worlds.chunks import (
    MAGIC,
    ChunkError,
    PackedWorld,
    decode_container,
    encode_container,
    pack_world,
)
from worlds.compiled import compile_world
from worlds.model import NO_INDEX, ThingKind, World
from worlds.usd_store import load_world

SAMPLES = {name: load_world(samples.path(name)) for name in samples.list_samples()}
RENDERER = Renderer(48, 32)


def _served(world: World) -> tuple[scene.Manifest, dict[str, bytes], PackedWorld]:
    """`world` packed as a server lists it: each room's geometry and exhibit chunks."""
    packed = pack_world(compile_world(world, {}))
    index = {chunk_id: i for i, chunk_id in enumerate(packed.chunks)}
    channel = scene.ChannelRef("239.255.0.2", 5000)
    rooms = tuple(
        scene.RoomEntry(
            world.room_names[r], (0.0,) * 4, (), channel,
            (index[packed.rooms[r]], *(index[e] for e in packed.exhibits[r])),
        )
        for r in range(len(world.rooms))
    )  # fmt: skip
    refs = tuple(chunk_ref(world, c) for c in packed.chunks.values())
    manifest = scene.Manifest(
        world.name, 1, rooms, (), refs, VECTORS["public_key"], channel, (), ()
    )
    return manifest, {c.id: c.data for c in packed.chunks.values()}, packed


def _replaced(
    manifest: scene.Manifest, held: dict[str, bytes], old: str, data: bytes
) -> tuple[scene.Manifest, dict[str, bytes]]:
    """The manifest and chunks with chunk `old` (room geometry, exhibit or meta) swapped
    for `data` under its real id, wherever the manifest lists it."""
    new = scene.chunk_id(data)
    refs = tuple(
        scene.ChunkRef(new, len(data), r.kind, r.name, r.level) if r.id == old else r
        for r in manifest.chunks
    )
    swapped = scene.Manifest(
        manifest.world, manifest.version, manifest.rooms, manifest.spawns, refs,
        manifest.server_key, manifest.update_group, manifest.links, manifest.textures,
    )  # fmt: skip
    return swapped, {k: v for k, v in held.items() if k != old} | {new: data}


def _with_column(data: bytes, table: str, column: str | None, row: int, value) -> bytes:
    """A geometry chunk with one value of one of its arrays changed (`column` None for a
    plain array such as an index)."""
    header, tables = decode_container(data)
    array = tables[table].copy()
    target = array[column] if column else array
    target[row % len(array)] = value
    return encode_container(header, {**tables, table: array})


def _with_header(data: bytes, change) -> bytes:
    """A geometry chunk whose JSON header (arrays layout included) `change` rewrote."""
    (length,) = struct.unpack_from(">I", data, len(MAGIC))
    start = len(MAGIC) + 4
    header = json.loads(data[start : start + length])
    change(header)
    head = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    return MAGIC + struct.pack(">I", len(head)) + head + data[start + length :]


def _exercise(assembled: Assembled) -> None:
    """What the session does with an assembled world: compile, build exhibit and cylinder
    sprites, render them from each room and walk. None of it may raise."""
    world = assembled.world
    walls = world.walls
    assert ((walls["v0"] >= 0) & (walls["v0"] < len(world.vertices))).all()
    assert ((walls["v1"] >= 0) & (walls["v1"] < len(world.vertices))).all()
    for side in ("front", "back"):
        assert ((walls[side] >= NO_INDEX) & (walls[side] < len(world.rooms))).all()
    assert (walls["back"][walls["front"] == NO_INDEX] == NO_INDEX).all()
    for column, table in (("link", world.links), ("source", world.sources)):
        assert ((walls[column] >= NO_INDEX) & (walls[column] < len(table))).all()
    refs = world.things["ref"][world.things["kind"] != 0]  # kind 0: not arrived, a zero row
    assert ((refs >= NO_INDEX) & (refs < len(world.sources))).all()
    compiled = compile_world(world, assembled.textures)
    sprites = exhibit_sprites(world, np.zeros(len(world.things)))
    for thing in np.flatnonzero(world.things["kind"] == ThingKind.CYLINDER):
        sprites += cylinder_sprites(world, int(thing), 1.0, [None, None])
    for room in sorted(assembled.rooms_present):
        mine = (walls["front"] == room) | (walls["back"] == room)
        if not mine.any():
            continue
        x = float(np.mean(compiled.x0[mine]))
        y = float(np.mean(compiled.y0[mine]))
        RENDERER.render(compiled, camera_in_room(compiled, x, y, 0.3), sprites)
        movement.walk(compiled, x, y, 0.4, 0.1)


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_every_sample_world_assembles_whole_and_untouched(name: str) -> None:
    world = SAMPLES[name]
    manifest, held, _ = _served(world)
    assembled = assemble_partial(manifest, held)
    assert assembled is not None and not assembled.malformed
    assert assembled.rooms_present == frozenset(range(len(world.rooms)))
    for table in ("vertices", "walls", "rooms", "things"):
        np.testing.assert_array_equal(getattr(assembled.world, table), getattr(world, table))
    _exercise(assembled)


# Each a hostile edit of one room chunk: (table, column, row, value, words of the message).
HOSTILE = {
    "wall v0 past the vertices": ("walls", "v0", 0, 10**6, "v0 is 1000000"),
    "wall v1 negative": ("walls", "v1", 1, -1, "v1 is -1"),
    "front room past the rooms": ("walls", "front", 0, 99, "front is 99"),
    "front room none": ("walls", "front", 0, NO_INDEX, "front is -1"),
    "back room past the rooms": ("walls", "back", 0, 2**31 - 1, "back is 2147483647"),
    "link past the links": ("walls", "link", 0, 5, "link is 5"),
    "source past the sources": ("walls", "source", 0, 7, "source is 7"),
    "offset not finite": ("walls", "front_xoff", 0, np.nan, "front_xoff is nan"),
    "vertex at infinity": ("vertices", "x", 0, np.inf, "beyond"),
    "vertex far away": ("vertices", "y", 0, 1e9, "beyond"),
    "wall row past the world": ("wall_index", None, 0, 10**5, "is 100000, not in 0..38"),
    "vertex row negative": ("vertex_index", None, 0, -3, "a vertex row is -3"),
    "room height not finite": ("room", "ceiling", 0, np.nan, "room 2's ceiling is nan"),
    "channel past the channels": ("room", "channel", 0, 40, "channel is 40"),
}


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_a_hostile_room_chunk_is_left_out_and_the_rest_shows(case: str) -> None:
    table, column, row, value, words = HOSTILE[case]
    world = SAMPLES["mall"]
    manifest, held, packed = _served(world)
    room = 2
    hostile = _with_column(held[packed.rooms[room]], table, column, row, value)
    manifest, held = _replaced(manifest, held, packed.rooms[room], hostile)
    assembled = assemble_partial(manifest, held)
    assert assembled is not None
    assert assembled.rooms_present == frozenset(range(len(world.rooms))) - {room}
    (problem,) = assembled.malformed
    assert problem.chunk == scene.chunk_id(hostile)
    assert f"room chunk of room {room}" in problem.message and words in problem.message
    assert "\n" not in problem.message
    _exercise(assembled)


def _thing_chunk(packed: PackedWorld, kind: ThingKind) -> tuple[str, int]:
    """A chunk holding a thing of `kind` (a room chunk for cylinders, an exhibit chunk for
    exhibits) and that thing's row in it."""
    for chunk in packed.chunks.values():
        if chunk.kind in ("room", "exhibit"):
            tables = decode_container(chunk.data)[1]
            rows = np.flatnonzero(tables["things"]["kind"] == kind) if "things" in tables else []
            if len(rows):
                return chunk.id, int(rows[0])
    raise AssertionError(f"no {kind.name} in the world")


@pytest.mark.parametrize(
    ("sample", "kind", "column", "value", "words"),
    [
        ("museum", ThingKind.EXHIBIT, "ref", 99, "ref is 99"),
        ("museum", ThingKind.EXHIBIT, "width", np.inf, "width is inf"),
        ("mall", ThingKind.CYLINDER, "facets", 2, "facets"),
        ("mall", ThingKind.CYLINDER, "facets", MAX_CYLINDER_FACETS + 1, "facets"),
        ("mall", ThingKind.CYLINDER, "radius", 0.0, "positive radius"),
        ("mall", ThingKind.CYLINDER, "x", np.nan, "beyond"),
    ],
)
def test_a_hostile_thing_is_left_out_with_its_chunk(sample, kind, column, value, words) -> None:
    world = SAMPLES[sample]
    manifest, held, packed = _served(world)
    chunk, row = _thing_chunk(packed, kind)
    hostile = _with_column(held[chunk], "things", column, row, value)
    manifest, held = _replaced(manifest, held, chunk, hostile)
    assembled = assemble_partial(manifest, held)
    assert assembled is not None
    (problem,) = assembled.malformed
    assert words in problem.message
    kinds = assembled.world.things["kind"]
    assert (kinds == kind).sum() == (world.things["kind"] == kind).sum() - 1
    _exercise(assembled)


@pytest.mark.parametrize(
    "change",
    [
        lambda h: h.update(room=1),  # another room's number
        lambda h: h.update(room=True),
        lambda h: h.update(room=10**9),
        lambda h: next(a for a in h["arrays"] if a["name"] == "wall_index").update(dtype="<f4"),
        lambda h: next(a for a in h["arrays"] if a["name"] == "walls").update(
            dtype="table:things", count=0
        ),
    ],
    ids=["other room", "bool room", "room past the rooms", "float index", "walls as things"],
)
def test_a_room_chunk_whose_header_lies_is_left_out(change) -> None:
    manifest, held, packed = _served(SAMPLES["dungeon"])
    hostile = _with_header(held[packed.rooms[0]], change)
    manifest, held = _replaced(manifest, held, packed.rooms[0], hostile)
    assembled = assemble_partial(manifest, held)
    assert assembled is not None and 0 not in assembled.rooms_present
    assert len(assembled.malformed) == 1
    _exercise(assembled)


def test_a_wall_of_another_room_is_not_this_rooms_to_send() -> None:
    world = SAMPLES["office"]
    manifest, held, packed = _served(world)
    header, tables = decode_container(held[packed.rooms[0]])
    stranger = np.flatnonzero((world.walls["front"] != 0) & (world.walls["back"] != 0))[0]
    tables["wall_index"] = np.append(tables["wall_index"], np.int32(stranger))
    tables["walls"] = np.append(tables["walls"], world.walls[stranger : stranger + 1])
    hostile = encode_container(header, tables)
    manifest, held = _replaced(manifest, held, packed.rooms[0], hostile)
    assembled = assemble_partial(manifest, held)
    assert assembled is not None and "does not bound room 0" in assembled.malformed[0].message


@pytest.mark.parametrize(
    "counts",
    [{"vertices": -1}, {"walls": MAX_TABLE_ROWS + 1}, {"rooms": "7"}, {"things": 2.5}, None,
     {"vertices": 0}],
)  # fmt: skip
def test_a_meta_chunk_with_bad_table_sizes_is_one_chunk_error(counts) -> None:
    manifest, held, packed = _served(SAMPLES["museum"])

    def change(header: dict) -> None:
        header["counts"] = None if counts is None else {**header["counts"], **counts}

    hostile = _with_header(held[packed.meta], change)
    manifest, held = _replaced(manifest, held, packed.meta, hostile)
    with pytest.raises(ChunkError, match=r"^meta chunk: table sizes"):
        assemble_partial(manifest, held)


def test_a_meta_chunk_naming_fewer_sources_leaves_out_what_points_past_them() -> None:
    world = SAMPLES["museum"]
    manifest, held, packed = _served(world)
    hostile = _with_header(held[packed.meta], lambda h: h.update(sources=h["sources"][:2]))
    manifest, held = _replaced(manifest, held, packed.meta, hostile)
    assembled = assemble_partial(manifest, held)
    assert assembled is not None
    assert len(assembled.malformed) == len(world.sources) - 2  # one exhibit per source
    assert all("exhibit chunk" in p.message for p in assembled.malformed)
    _exercise(assembled)


# -- the fuzz ----------------------------------------------------------------------------------

INTERESTING_INTS = st.sampled_from([-(2**31), -2, -1, 0, 1, 2, 3, 7, 40, 10**5, 2**31 - 1])
INTERESTING_FLOATS = st.sampled_from([np.nan, np.inf, -np.inf, 0.0, -1.0, 1e-9, 5.0, 4e4, 1e300])


def _column_value(dtype: np.dtype, data: st.DataObject):
    if dtype.kind == "f":
        return data.draw(INTERESTING_FLOATS | st.floats(-1e6, 1e6))
    low, high = np.iinfo(dtype).min, np.iinfo(dtype).max
    return data.draw((INTERESTING_INTS | st.integers(-50, 50)).filter(lambda v: low <= v <= high))


def _mutated(data: bytes, draw: st.DataObject, how: str | None = None) -> bytes:
    """One hostile edit of a geometry chunk: a value of an array, a table (with its index)
    taken out, a byte, or its end."""
    how = how or draw.draw(
        st.sampled_from(["value", "value", "value", "strip", "byte", "truncate"])
    )
    if how == "byte":
        at = draw.draw(st.integers(0, len(data) - 1))
        return data[:at] + bytes([data[at] ^ draw.draw(st.integers(1, 255))]) + data[at + 1 :]
    if how == "truncate":
        return data[: draw.draw(st.integers(0, len(data) - 1))]
    header, tables = decode_container(data)
    if how == "strip":
        name = draw.draw(st.sampled_from(sorted(tables)))
        gone = {name, INDEX_COLUMNS.get(name)}
        return encode_container(header, {k: v for k, v in tables.items() if k not in gone})
    name = draw.draw(st.sampled_from(sorted(n for n, a in tables.items() if len(a))))
    array = tables[name].copy()
    column = draw.draw(st.sampled_from(array.dtype.names)) if array.dtype.names else None
    target = array[column] if column else array
    dtype = target.dtype
    with np.errstate(over="ignore"):  # 1e300 as float32 is inf, as hostile as it gets
        target[draw.draw(st.integers(0, len(array) - 1))] = _column_value(dtype, draw)
    return encode_container(header, {**tables, name: array})


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(sorted(SAMPLES)), st.data())
def test_fuzzed_room_chunks_assemble_or_are_left_out(name: str, draw: st.DataObject) -> None:
    world = SAMPLES[name]
    manifest, held, packed = _served(world)
    geometry = [packed.rooms[r] for r in range(len(world.rooms))]
    exhibits = [e for room in packed.exhibits for e in room]
    targets = draw.draw(st.lists(st.sampled_from(geometry + exhibits), min_size=1, max_size=3))
    for chunk in dict.fromkeys(targets):
        hostile = _mutated(held[chunk], draw)
        assume(hostile == held[chunk] or scene.chunk_id(hostile) not in held)  # a manifest's
        manifest, held = _replaced(manifest, held, chunk, hostile)  # ids are distinct
    assembled = assemble_partial(manifest, held)
    assert assembled is not None  # at most three of its seven or more rooms are left out
    left_out = {p.chunk for p in assembled.malformed}
    event(f"{len(left_out)} of {len(set(targets))} mutated chunks left out")
    for room in range(len(world.rooms)):
        chunk = manifest.room_geometry(room).id
        assert (room in assembled.rooms_present) != (chunk in left_out)
    _exercise(assembled)


def _mutated_meta(data: bytes, draw: st.DataObject) -> bytes:
    """One hostile edit of a meta chunk: a table size, a string table cut short or holding
    a number, a byte, or its end."""
    how = draw.draw(st.sampled_from(["count", "strings", "strings", "byte", "truncate"]))
    if how in ("byte", "truncate"):
        return _mutated(data, draw, how)
    key = draw.draw(st.sampled_from(["textures", "channels", "links", "sources", "room_names"]))

    def change(header: dict) -> None:
        if how == "count":
            table = draw.draw(st.sampled_from(sorted(header["counts"])))
            header["counts"][table] = draw.draw(INTERESTING_INTS | st.integers(0, 60))
        elif header[key] and draw.draw(st.booleans()):
            header[key][draw.draw(st.integers(0, len(header[key]) - 1))] = 7
        else:
            header[key] = header[key][: draw.draw(st.integers(0, len(header[key])))]

    return _with_header(data, change)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(sorted(SAMPLES)), st.data())
def test_a_fuzzed_meta_chunk_assembles_or_is_one_chunk_error(name: str, draw) -> None:
    """The meta chunk mutated, and up to two room chunks beside it (a meta's sizes and the
    rooms' rows are checked against each other)."""
    manifest, held, packed = _served(SAMPLES[name])
    rooms = draw.draw(st.lists(st.sampled_from(packed.rooms), max_size=2, unique=True))
    for chunk in [packed.meta, *rooms]:
        mutate = _mutated_meta if chunk == packed.meta else _mutated
        hostile = mutate(held[chunk], draw)
        assume(hostile == held[chunk] or scene.chunk_id(hostile) not in held)
        manifest, held = _replaced(manifest, held, chunk, hostile)
    try:
        assembled = assemble_partial(manifest, held)
    except ChunkError as error:
        assert "\n" not in str(error)
        return
    if isinstance(assembled, Assembled):  # or nothing shows: every room chunk left out
        _exercise(assembled)


# -- a real session --------------------------------------------------------------------------


def test_a_session_shown_a_hostile_room_keeps_running_and_counts_it_once(caplog) -> None:
    """A loopback server whose `east` chunk points a wall at a vertex that does not exist:
    the client walks `west`, counts the chunk once however often it rebuilds, logs it once."""
    world = two_rooms("hostile-geometry", 29)
    manifest, held, packed = _served(world)
    hostile = _with_column(held[packed.rooms[1]], "walls", "v0", 0, 10**6)
    manifest, held = _replaced(manifest, held, packed.rooms[1], hostile)
    spawn = scene.SpawnPoint(3.0, 3.0, 0.0, 0.0, 0)
    update = scene.ChannelRef("239.255.253.200", 50010)
    manifest = scene.Manifest(
        manifest.world, 1, manifest.rooms, (spawn,), manifest.chunks, manifest.server_key,
        update, (), (),
    )  # fmt: skip
    caplog.set_level(logging.WARNING, logger=net.__name__)
    with _scene_server(manifest, held) as url:
        session = Session(SessionConfig(url, manifest.world, "alice", 64, 48))
        session.connect(time.monotonic)
        try:
            assert step_sessions(
                [session], 20, lambda: len(session.link.shared.chunks) == len(held)
            )
            for _ in range(4):  # rebuilds: still one count, one warning
                session._follow_world(time.monotonic(), force=True)
                session.link.shared.serial += 1
            session.motion.forward = 1.0
            step_sessions([session], 1.0)
            assembled, malformed = session.assembled, session.link.shared.scene_malformed
        finally:
            session.close(time.monotonic())
    assert assembled.rooms_present == frozenset({0})
    assert malformed == 1
    warnings = [r.getMessage() for r in caplog.records if "left out" in r.getMessage()]
    assert len(warnings) == 1 and "v0 is 1000000" in warnings[0]
    assert not any(r.exc_info for r in caplog.records)
    assert math.isfinite(session.x) and session.x > 3.0  # it walked
