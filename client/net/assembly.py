"""A world from a scene server's chunks, as many as have arrived, none of them trusted.

`assemble_partial` builds the `World` the client renders from the meta chunk, the room and
exhibit chunks held and the finest texture levels held. A chunk whose rows would send numpy
indexing (in compile_world or the render kernels, which do not bounds-check) outside the
world's tables is left out and reported; the texture images stay within a budget, so a
manifest naming thousands of textures cannot exhaust the client's memory.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from protocol import scene
from worlds.chunks import (
    TABLE_DTYPES,
    ChunkError,
    assemble_world,
    decode_container,
    decode_texture,
    png_size,
)
from worlds.compiled import MAX_TEXTURE_SIZE, PLACEHOLDER_SIZE
from worlds.model import (
    MAX_CYLINDER_FACETS,
    NO_INDEX,
    ROOM_DTYPE,
    SIDE_TEXTURES,
    ThingKind,
    WallFlag,
    World,
)
from worlds.validate import SAFE_COORDINATE

# Full-size texture images a client holds for one world, placeholders included (the atlas
# copies each again, with its mips): a manifest may name one tiny chunk under thousands of
# textures at a high mip level. Freedoom2 MAP12, the largest world we serve, takes 4.7 MiB.
TEXTURE_BUDGET_BYTES = 128 * 2**20
# Texture names a world may have; later ones are dropped and the surfaces naming them drawn
# untextured. MAP12 has 200; every name costs a placeholder in the atlas.
MAX_WORLD_TEXTURES = 4096
PLACEHOLDER_BYTES = PLACEHOLDER_SIZE * PLACEHOLDER_SIZE * 3


@dataclass(frozen=True)
class TextureRefusal:
    """What one assembly of a world left out to stay within the texture budget."""

    world: str
    textures: int  # images refused: they keep their placeholder
    nbytes: int  # what those images would have taken at full size
    names_dropped: int = 0  # texture names past MAX_WORLD_TEXTURES

    def message(self) -> str:
        parts = []
        if self.textures:
            mib = self.nbytes / 2**20
            budget = TEXTURE_BUDGET_BYTES >> 20
            parts.append(f"{self.textures} texture images ({mib:.1f} MiB) refused by the "
                         f"{budget} MiB texture budget")  # fmt: skip
        if self.names_dropped:
            parts.append(f"{self.names_dropped} texture names past the {MAX_WORLD_TEXTURES} "
                         "a world may have dropped")  # fmt: skip
        return f"world {self.world!r}: {' and '.join(parts)}; drawn with placeholders instead"


@dataclass(frozen=True)
class Assembled:
    world: World
    version: int
    textures: dict[str, np.ndarray]
    rooms_present: frozenset[int]
    refused: TextureRefusal | None = None
    malformed: tuple[Malformed, ...] = ()  # room and exhibit chunks left out


@dataclass(frozen=True)
class Unassembled:
    """No world to show: every room chunk held was left out. What was is reported now, not
    once a sound room arrives (which may be never)."""

    malformed: tuple[Malformed, ...]  # room and exhibit chunks left out


def _best_textures(
    manifest: scene.Manifest, chunks: dict[str, bytes], world: World, names_dropped: int = 0
) -> tuple[dict[str, np.ndarray], TextureRefusal | None]:
    """Per texture the world names, the finest mip level that has arrived, at the texture's
    full size, while the budget lasts; a texture past it keeps its placeholder. Textures on
    the world's surfaces are served first, and every texture showing the same level of the
    same chunk shares one array."""
    entries = {t.name: t for t in manifest.textures}
    names = _shown_first(world)
    spent = len(names) * PLACEHOLDER_BYTES  # each name costs a placeholder until its image comes
    shared: dict[tuple[str, int], np.ndarray | None] = {}
    images: dict[str, np.ndarray] = {}
    refused = refused_bytes = 0
    for name in names:
        best = _finest_held(manifest, entries.get(name), chunks)
        if best is None:
            continue
        try:
            width, height = png_size(chunks[best.id])
        except ChunkError:
            continue
        full_h, full_w = full_shape(width, height, best.level)
        cost = full_h * full_w * 3 - PLACEHOLDER_BYTES
        if spent + cost > TEXTURE_BUDGET_BYTES:
            refused, refused_bytes = refused + 1, refused_bytes + cost + PLACEHOLDER_BYTES
            continue
        key = (best.id, best.level)
        if key not in shared:
            shared[key] = _decoded_full_size(chunks[best.id], best.level)
        if shared[key] is not None:
            images[name] = shared[key]
            spent += cost
    if not (refused or names_dropped):
        return images, None
    return images, TextureRefusal(manifest.world, refused, refused_bytes, names_dropped)


def _finest_held(
    manifest: scene.Manifest, entry: scene.TextureEntry | None, chunks: dict[str, bytes]
) -> scene.ChunkRef | None:
    if entry is None:
        return None
    held = [manifest.chunks[c] for c in entry.levels if manifest.chunks[c].id in chunks]
    return min(held, key=lambda ref: ref.level, default=None)


def _decoded_full_size(data: bytes, level: int) -> np.ndarray | None:
    try:
        return full_size(decode_texture(data), level)
    except ChunkError:
        return None


def _shown_first(world: World) -> list[str]:
    """The world's texture names (each once), those its walls, flats and exhibits show first:
    under the budget, what is on screen wins over what is merely declared."""
    names = list(dict.fromkeys(world.texture_names))
    columns = [world.walls[side] for side in SIDE_TEXTURES]
    indices = np.concatenate([*columns, world.rooms["floor_tex"], world.rooms["ceiling_tex"]])
    shown = {world.texture_names[i] for i in np.unique(indices[indices >= 0]).tolist()}
    refs = world.things["ref"][world.things["kind"] == ThingKind.EXHIBIT]
    shown.update(world.sources[r] for r in refs.tolist() if 0 <= r < len(world.sources))
    return sorted(names, key=lambda name: name not in shown)


def _factor(width: int, height: int, level: int) -> int:
    """How many times each texel of a `level` image is repeated: 2**level, capped at the
    largest texture size, whatever level a server claims."""
    factor = 1 << max(level, 0)
    while factor > 1 and max(width, height) * factor > MAX_TEXTURE_SIZE:
        factor //= 2
    return factor


def full_shape(width: int, height: int, level: int) -> tuple[int, int]:
    """(height, width) of `full_size`'s image for a `width` x `height` level `level`, known
    from a PNG's header before anything is decoded."""
    factor = _factor(width, height, level)
    return min(height * factor, MAX_TEXTURE_SIZE), min(width * factor, MAX_TEXTURE_SIZE)


def full_size(image: np.ndarray, level: int) -> np.ndarray:
    """A mip level blown up to level 0's size, each texel repeated: the renderer measures
    textures in full-size texels per metre, and this image's own 2x2 reductions give back
    that level and every coarser one exactly, so what the view samples there is the real thing.
    A level 0 over the largest texture size (no honest server sends one: its mips are built
    at most that size) is shrunk to it here rather than held at up to 4096x4096."""
    height, width = image.shape[:2]
    factor = _factor(width, height, level)
    if max(height, width) > MAX_TEXTURE_SIZE:
        size = (min(width, MAX_TEXTURE_SIZE), min(height, MAX_TEXTURE_SIZE))
        return cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return np.repeat(np.repeat(image, factor, axis=0), factor, axis=1)


def assemble_partial(
    manifest: scene.Manifest, chunks: dict[str, bytes]
) -> Assembled | Unassembled | None:
    """A World from the meta chunk and the room chunks present; absent rooms have no walls.
    None while the meta chunk or every room chunk is still to come.

    A server's chunks are as untrusted as its manifest. A room or exhibit chunk that is
    malformed, or whose indices or numbers are not the world's, is left out (the room stays
    empty) and listed in `Assembled.malformed`, or in `Unassembled.malformed` when no room
    chunk held is sound; a malformed meta chunk is a ChunkError."""
    meta = next((c.id for c in manifest.chunks if c.kind == scene.ChunkKind.WORLD), None)
    if meta is None or meta not in chunks:
        return None
    base = _meta_world(chunks[meta])
    room_chunks, exhibit_chunks = _candidates(manifest, chunks)
    rooms, bad_rooms = _screened(room_chunks, chunks, base)
    exhibits, bad_exhibits = _screened(exhibit_chunks, chunks, base)
    malformed = tuple(bad_rooms + bad_exhibits)
    if not rooms:
        return Unassembled(malformed) if bad_rooms else None
    world = assemble_world(
        chunks[meta], [chunks[c.chunk] for c, _ in rooms], [chunks[c.chunk] for c, _ in exhibits]
    )
    received = [t["wall_index"] for _, t in rooms if "walls" in t]
    world = _without_missing_walls(world, np.concatenate([np.empty(0, np.int32), *received]))
    world, dropped = _textures_in_range(world)
    images, refused = _best_textures(manifest, chunks, world, dropped)
    present = frozenset(c.room for c, _ in rooms)
    return Assembled(world, manifest.version, images, present, refused, malformed)


def _textures_in_range(world: World) -> tuple[World, int]:
    """At most MAX_WORLD_TEXTURES texture names, and every surface naming one past the end
    drawn untextured: the renderer's kernels index the atlas without a bounds check, and a
    room chunk's texture columns are the server's word. Also says how many names went."""
    textures = world.textures[:MAX_WORLD_TEXTURES]
    count = len(textures)
    walls, rooms = world.walls, world.rooms
    wall_bad = [walls[side] >= count for side in SIDE_TEXTURES]
    room_bad = [rooms[flat] >= count for flat in ("floor_tex", "ceiling_tex")]
    if count == len(world.textures) and not any(bad.any() for bad in (*wall_bad, *room_bad)):
        return world, 0
    walls, rooms = walls.copy(), rooms.copy()
    for side, bad in zip(SIDE_TEXTURES, wall_bad, strict=True):
        walls[side][bad] = NO_INDEX
    for flat, bad in zip(("floor_tex", "ceiling_tex"), room_bad, strict=True):
        rooms[flat][bad] = NO_INDEX
    dropped = len(world.textures) - count
    return world.with_changes(walls=walls, rooms=rooms, textures=textures), dropped


def _without_missing_walls(world: World, received: np.ndarray) -> World:
    """Walls of rooms not yet arrived are zero rows; make them inert, impassable points."""
    missing = np.ones(len(world.walls), bool)
    missing[received] = False
    if not missing.any():
        return world
    walls = world.walls.copy()
    walls["v0"][missing] = walls["v1"][missing] = 0
    walls["front"][missing] = walls["back"][missing] = NO_INDEX
    walls["flags"][missing] = WallFlag.IMPASSABLE
    for side in (*SIDE_TEXTURES, "link", "source"):
        walls[side][missing] = NO_INDEX
    return world.with_changes(walls=walls)


# -- untrusted geometry chunks -----------------------------------------------------------------
# assemble_world checks that a chunk decodes and scatters inside the world's tables; the rows'
# own indices and numbers reach numpy indexing in compile_world and the render kernels (which
# do not bounds-check), so they are checked here, against the meta chunk's tables, to the
# limits the server's validator holds its worlds to (an honest chunk always passes). The rows
# of all chunks are checked together: MAP12 has 1,661 rooms, and per-chunk numpy calls would
# double the cost of an assembly.

# Rows per table a meta chunk may declare: 100k-wall worlds are the largest we design for.
MAX_TABLE_ROWS = 1 << 20
INDEX_COLUMNS = {"vertices": "vertex_index", "walls": "wall_index", "things": "thing_index"}
TABLE_OR_ROOM = {**TABLE_DTYPES, "room": ROOM_DTYPE}
ROW_NAMES = {"vertices": "vertex", "walls": "wall", "things": "thing", "room": "room"}
FINITE_COLUMNS = {
    "walls": ("front_xoff", "front_yoff", "back_xoff", "back_yoff"),
    "room": ("floor", "ceiling", "light", "absorption"),
    "things": ("z", "angle", "width", "height", "radius", "speed"),
}


@dataclass(frozen=True)
class Malformed:
    """A chunk assembly left out, and why (one line naming the chunk and the offending row)."""

    chunk: str  # its id
    message: str


@dataclass(frozen=True)
class _Candidate:
    chunk: str  # id
    where: str
    room: int = NO_INDEX  # the room a geometry chunk is of


@dataclass(frozen=True, eq=False)
class _Rows:
    """One table's rows from several chunks: the world row each fills and whose they are."""

    name: str
    rows: np.ndarray
    index: np.ndarray  # world row (a room row: its room)
    owner: np.ndarray  # position of the chunk in the batch
    room: np.ndarray  # the room of that chunk, NO_INDEX for none

    def note(self, faults: dict[int, str], ok: np.ndarray, problem: Callable[[int], str]) -> None:
        """Give each chunk with a row not `ok` its first problem, `problem(row)`."""
        bad = np.flatnonzero(~ok)
        if bad.size:
            owners, first = np.unique(self.owner[bad], return_index=True)
            for owner, row in zip(owners.tolist(), bad[first].tolist(), strict=True):
                faults.setdefault(owner, problem(row))

    def label(self, row: int) -> str:
        return f"{ROW_NAMES[self.name]} {self.index[row]}"


def _candidates(
    manifest: scene.Manifest, chunks: dict[str, bytes]
) -> tuple[list[_Candidate], list[_Candidate]]:
    """The room geometry and exhibit chunks held."""
    rooms = []
    for room in range(len(manifest.rooms)):
        geometry = manifest.room_geometry(room)
        if geometry is not None and geometry.id in chunks:
            rooms.append(_Candidate(geometry.id, f"room chunk of room {room}", room))
    exhibit = scene.ChunkKind.EXHIBIT
    held = [c for c in manifest.chunks if c.kind == exhibit and c.id in chunks]
    return rooms, [_Candidate(c.id, "exhibit chunk") for c in held]


def _meta_world(data: bytes) -> World:
    """The world the meta chunk declares: every table at its size, loose rows scattered."""
    header, tables = decode_container(data, "meta chunk")
    counts = header.get("counts")
    sizes = [counts.get(name) for name in TABLE_DTYPES] if isinstance(counts, dict) else [None]
    if not all(type(n) is int and 0 <= n <= MAX_TABLE_ROWS for n in sizes):
        raise ChunkError("meta chunk", f"table sizes {counts!r} are not counts up to "
                         f"{MAX_TABLE_ROWS}")  # fmt: skip
    if counts["walls"] and not counts["vertices"]:  # walls not yet arrived point at vertex 0
        raise ChunkError("meta chunk", f"table sizes {counts!r} give walls but no vertices")
    _check_layout(tables, "meta chunk")
    base = assemble_world(data, ())
    faults = _row_faults([tables], [NO_INDEX], base)
    if faults:
        raise ChunkError("meta chunk", faults[0])
    return base


def _screened(
    candidates: list[_Candidate], chunks: dict[str, bytes], base: World
) -> tuple[list[tuple[_Candidate, dict[str, np.ndarray]]], list[Malformed]]:
    """The candidates whose chunks are sound, with their tables; the rest, and why."""
    decoded, malformed = [], []
    for candidate in candidates:
        try:
            header, tables = decode_container(chunks[candidate.chunk], candidate.where)
            _check_layout(tables, candidate.where)
            if candidate.room != NO_INDEX:
                _check_room_header(header, tables, candidate, base)
        except ChunkError as error:
            malformed.append(Malformed(candidate.chunk, str(error)))
            continue
        decoded.append((candidate, tables))
    faults = _row_faults([t for _, t in decoded], [c.room for c, _ in decoded], base)
    for i, problem in sorted(faults.items()):
        candidate = decoded[i][0]
        malformed.append(Malformed(candidate.chunk, f"{candidate.where}: {problem}"))
    return [d for i, d in enumerate(decoded) if i not in faults], malformed


def _check_layout(tables: dict[str, np.ndarray], where: str) -> None:
    """Each table in its own dtype beside an int32 index of as many rows (the container
    lets any array name any of its dtypes)."""
    for name, index_name in INDEX_COLUMNS.items():
        if name not in tables:
            continue
        index = tables.get(index_name)
        if tables[name].dtype != TABLE_DTYPES[name] or index is None or index.dtype != np.int32:
            raise ChunkError(where, f"{name} are not {name} rows with an int32 {index_name}")
        if len(index) != len(tables[name]):
            raise ChunkError(where, f"{name} come without a matching index")


def _check_room_header(
    header: dict, tables: dict[str, np.ndarray], candidate: _Candidate, base: World
) -> None:
    room = header.get("room")
    if type(room) is not int or room != candidate.room or room >= len(base.rooms):
        raise ChunkError(candidate.where, f"names room {room!r} (the world has "
                         f"{len(base.rooms)})")  # fmt: skip
    rows = tables.get("room")
    if rows is None or rows.dtype != ROOM_DTYPE or len(rows) != 1:
        raise ChunkError(candidate.where, "does not hold exactly one room row")


def _row_faults(
    tables: list[dict[str, np.ndarray]], rooms: list[int], base: World
) -> dict[int, str]:
    """Per chunk (position in `tables`) with a row whose indices do not point into `base`'s
    tables, or whose numbers are not finite, its first problem; `rooms[i]`'s walls must all
    bound it."""
    faults: dict[int, str] = {}
    for name in ("vertices", "walls", "things", "room"):
        batch = _gathered(tables, rooms, name)
        if batch is None:
            continue
        if name != "room":
            _require_index(batch, faults, batch.index, len(getattr(base, name)))
        for column in FINITE_COLUMNS.get(name, ()):
            _require_finite(batch, faults, column)
        _CHECKS[name](batch, faults, base)
    return faults


def _gathered(tables: list[dict[str, np.ndarray]], rooms: list[int], name: str) -> _Rows | None:
    # A room row counts only in a room chunk (checked to hold exactly one): assembly ignores
    # a `room` array anywhere else, whatever its dtype or length.
    held = [
        (i, t)
        for i, t in enumerate(tables)
        if name in t and len(t[name]) and (name != "room" or rooms[i] != NO_INDEX)
    ]
    if not held:
        return None
    index_name = INDEX_COLUMNS.get(name)
    sizes = [len(t[name]) for _, t in held]
    index = [t[index_name] if index_name else np.full(1, rooms[i]) for i, t in held]
    # As bytes: concatenating structured arrays resolves their dtypes field by field, per array.
    rows = np.concatenate([t[name].view(np.uint8) for _, t in held]).view(TABLE_OR_ROOM[name])
    return _Rows(
        name,
        rows,
        np.concatenate(index),
        np.repeat([i for i, _ in held], sizes),
        np.repeat([rooms[i] for i, _ in held], sizes),
    )


def _require_index(
    batch: _Rows, faults: dict[int, str], values: np.ndarray, count: int, column: str = "",
    none_ok: bool = False,
) -> None:  # fmt: skip
    """`values` (the batch's world rows, or one of its columns) index a table of `count`."""
    low = NO_INDEX if none_ok else 0
    span = f"{low}..{count - 1}" if count > low else "nothing"
    row = f"a {ROW_NAMES[batch.name]} row"  # the chunk's index says which world row it fills
    what = (lambda r: f"{batch.label(r)}'s {column}") if column else (lambda r: row)
    batch.note(faults, (values >= low) & (values < count),
               lambda r: f"{what(r)} is {values[r]}, not in {span}")  # fmt: skip


def _require_finite(batch: _Rows, faults: dict[int, str], column: str) -> None:
    values = batch.rows[column]
    batch.note(faults, np.isfinite(values), lambda r: f"{batch.label(r)}'s {column} is {values[r]}")


def _check_positions(batch: _Rows, faults: dict[int, str], base: World) -> None:
    x, y = batch.rows["x"], batch.rows["y"]
    ok = np.isfinite(x) & np.isfinite(y) & (np.abs(x) <= SAFE_COORDINATE)
    batch.note(faults, ok & (np.abs(y) <= SAFE_COORDINATE),
               lambda r: f"{batch.label(r)} at ({x[r]:g}, {y[r]:g}) is beyond |x|, |y| <= "
               f"{SAFE_COORDINATE:g} m")  # fmt: skip


def _check_walls(batch: _Rows, faults: dict[int, str], base: World) -> None:
    walls, rooms = batch.rows, len(base.rooms)
    for column, count, none_ok in (
        ("v0", len(base.vertices), False), ("v1", len(base.vertices), False),
        ("front", rooms, False), ("back", rooms, True),
        ("link", len(base.links), True), ("source", len(base.sources), True),
    ):  # fmt: skip
        _require_index(batch, faults, walls[column], count, column, none_ok)
    bounds = (
        (batch.room == NO_INDEX) | (walls["front"] == batch.room) | (walls["back"] == batch.room)
    )
    batch.note(faults, bounds, lambda r: f"{batch.label(r)} does not bound room {batch.room[r]}")


def _check_things(batch: _Rows, faults: dict[int, str], base: World) -> None:
    _check_positions(batch, faults, base)
    things = batch.rows
    _require_index(batch, faults, things["ref"], len(base.sources), "ref", none_ok=True)
    facets, radius = things["facets"], things["radius"]
    sound = (facets >= 3) & (facets <= MAX_CYLINDER_FACETS) & (radius > 0)
    batch.note(faults, (things["kind"] != ThingKind.CYLINDER) | sound,
               lambda r: f"cylinder {batch.index[r]} has {facets[r]} facets and radius "
               f"{radius[r]:g} (needs 3..{MAX_CYLINDER_FACETS} and a positive radius)")  # fmt: skip


def _check_room(batch: _Rows, faults: dict[int, str], base: World) -> None:
    _require_index(batch, faults, batch.rows["channel"], len(base.channels), "channel", True)


_CHECKS = {
    "vertices": _check_positions,
    "walls": _check_walls,
    "things": _check_things,
    "room": _check_room,
}
