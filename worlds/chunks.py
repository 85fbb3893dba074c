"""Pack a world into content-addressed chunks, and assemble it back.

A chunk is immutable bytes named by their SHA-256, so any HTTP cache can serve it. Kinds:

- ``world`` (the meta chunk): the world's string tables (names, textures, channels, links,
  sources), its table sizes, and whatever vertices or things lie in no room;
- ``room``: one room's row, every wall touching it (portals appear in both rooms' chunks) with
  their vertices, and the non-exhibit things standing in it;
- ``texture-mip``: one mip level of one texture, as a PNG (lossless, and small for Doom's flats);
- ``exhibit``: one exhibit thing and the name of its media.

Geometry chunks are a small binary container: ``CUVRCHK1``, a 4-byte big-endian header length,
a sorted-key JSON header naming each array's dtype and row count, then the arrays' raw
little-endian bytes. Every table row carries its global index, so assembly is a scatter.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import struct
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from worlds.compiled import CompiledWorld, MipAtlas
from worlds.errors import WorldError
from worlds.model import (
    NO_INDEX,
    ROOM_DTYPE,
    THING_DTYPE,
    VERTEX_DTYPE,
    WALL_DTYPE,
    Channel,
    Texture,
    ThingKind,
    World,
)

MAGIC = b"CUVRCHK1"
MAX_HEADER_BYTES = 1 << 20
# A decoded texture level may not exceed this many texels (decompression bombs).
MAX_TEXTURE_TEXELS = 4096 * 4096
MAX_TEXTURE_SIDE = 4096

# Chunk kinds, spelt as protocol.scene.ChunkKind's JSON names.
WORLD, ROOM, TEXTURE_MIP, EXHIBIT = "world", "room", "texture-mip", "exhibit"

TABLE_DTYPES = {
    "vertices": VERTEX_DTYPE,
    "walls": WALL_DTYPE,
    "rooms": ROOM_DTYPE,
    "things": THING_DTYPE,
}
ROOM_WALL_SIDES = ("front_upper", "front_middle", "front_lower")
BACK_WALL_SIDES = ("back_upper", "back_middle", "back_lower")


class ChunkError(WorldError):
    """A chunk's bytes are malformed, oversized or inconsistent with the world they belong to."""


@dataclass(frozen=True)
class Chunk:
    """One packed chunk. `room` is the room it belongs to (NO_INDEX for world-wide chunks);
    `texture` and `level` name a texture chunk's mip level (0 is full size)."""

    id: str
    kind: str
    data: bytes
    room: int = NO_INDEX
    texture: int = NO_INDEX
    level: int = NO_INDEX
    width: int = 0
    height: int = 0

    @property
    def size(self) -> int:
        return len(self.data)


@dataclass(frozen=True, eq=False)
class PackedWorld:
    """Every chunk of a world, and how they relate to its rooms and textures."""

    chunks: Mapping[str, Chunk]
    meta: str
    rooms: tuple[str, ...]  # room geometry chunk per room
    texture_levels: tuple[tuple[str, ...], ...]  # per texture, level chunks coarse to fine
    exhibits: tuple[tuple[str, ...], ...]  # per room, its exhibit chunks
    room_textures: tuple[tuple[int, ...], ...]  # per room, the textures it shows


def chunk_id(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _make(kind: str, data: bytes, **where: int) -> Chunk:
    return Chunk(chunk_id(data), kind, data, **where)


# -- the container -----------------------------------------------------------------------------


def encode_container(header: Mapping[str, object], tables: Mapping[str, np.ndarray]) -> bytes:
    layout = [
        {"name": name, "dtype": _dtype_spec(array.dtype), "count": len(array)}
        for name, array in tables.items()
    ]
    head = json.dumps({**header, "arrays": layout}, sort_keys=True, separators=(",", ":"))
    head_bytes = head.encode()
    body = b"".join(
        np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<")).tobytes() for a in tables.values()
    )
    return MAGIC + struct.pack(">I", len(head_bytes)) + head_bytes + body


def decode_container(
    data: bytes, where: str = "chunk"
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The header and arrays of a geometry chunk; ChunkError for anything malformed."""
    if len(data) < len(MAGIC) + 4 or not data.startswith(MAGIC):
        raise ChunkError(where, "is not a cuvr geometry chunk (bad magic)")
    (length,) = struct.unpack_from(">I", data, len(MAGIC))
    start = len(MAGIC) + 4
    if length > MAX_HEADER_BYTES or start + length > len(data):
        raise ChunkError(where, f"header length {length} overruns the chunk")
    try:
        header = json.loads(data[start : start + length])
        layout = header.pop("arrays")
    except (ValueError, KeyError, AttributeError, TypeError, RecursionError) as error:
        raise ChunkError(where, f"header is not valid JSON with arrays ({error})") from None
    if not isinstance(header, dict) or not isinstance(layout, list):
        raise ChunkError(where, "header is not an object with an array layout")
    offset = start + length
    tables = {}
    for entry in layout:
        name, dtype, count = _layout_entry(entry, where)
        size = dtype.itemsize * count
        if offset + size > len(data):
            raise ChunkError(where, f"array {name!r} overruns the chunk")
        tables[name] = np.frombuffer(data, dtype, count, offset).astype(dtype.newbyteorder("="))
        offset += size
    if offset != len(data):
        raise ChunkError(where, f"{len(data) - offset} stray bytes after the arrays")
    return header, tables


def _dtype_spec(dtype: np.dtype) -> object:
    if dtype.names:
        return "table:" + next(k for k, v in TABLE_DTYPES.items() if v == dtype)
    return dtype.newbyteorder("<").str


def _layout_entry(entry: object, where: str) -> tuple[str, np.dtype, int]:
    try:
        name, spec, count = str(entry["name"]), str(entry["dtype"]), int(entry["count"])
    except (TypeError, KeyError, ValueError):
        raise ChunkError(where, f"array layout entry {entry!r} is malformed") from None
    if spec.startswith("table:") and spec[6:] in TABLE_DTYPES:
        dtype = TABLE_DTYPES[spec[6:]].newbyteorder("<")
    elif spec in ("<i4", "<f8", "<f4", "|u1", "<u2"):
        dtype = np.dtype(spec)
    else:
        raise ChunkError(where, f"array {name!r} has an unsupported dtype {spec!r}")
    if count < 0:
        raise ChunkError(where, f"array {name!r} has a negative row count")
    return name, dtype, count


# -- packing -----------------------------------------------------------------------------------


def pack_world(compiled: CompiledWorld) -> PackedWorld:
    """All chunks of a compiled world (its texture mips come from the compiled atlas)."""
    world = compiled.world
    room_of_thing = thing_rooms(compiled)
    exhibit_mask = world.things["kind"] == ThingKind.EXHIBIT
    count = len(world.rooms)
    walls_of = _walls_by_room(world.walls, count)
    everything = np.arange(len(world.things))
    standing_in = _grouped(np.where(exhibit_mask, NO_INDEX, room_of_thing), everything, count)
    exhibits_in = _grouped(np.where(exhibit_mask, room_of_thing, NO_INDEX), everything, count)
    chunks: list[Chunk] = []
    room_ids = []
    exhibits = []
    for room in range(count):
        data = _room_bytes(world, room, walls_of[room], standing_in[room])
        chunk = _make(ROOM, data, room=room)
        chunks.append(chunk)
        room_ids.append(chunk.id)
        exhibit_chunks = [
            _make(EXHIBIT, _exhibit_bytes(world, i), room=room) for i in exhibits_in[room]
        ]
        chunks += exhibit_chunks
        exhibits.append(tuple(c.id for c in exhibit_chunks))
    meta = _make(WORLD, _meta_bytes(world, room_of_thing))
    texture_levels = []
    for texture in range(len(world.textures)):
        levels = [
            _make(TEXTURE_MIP, png, texture=texture, level=level, width=w, height=h)
            for level, (png, w, h) in enumerate(
                _texture_pngs(compiled.mips, texture, world.textures[texture].name)
            )
        ]
        chunks += levels
        texture_levels.append(tuple(c.id for c in reversed(levels)))
    chunks.append(meta)
    return PackedWorld(
        chunks={c.id: c for c in chunks},
        meta=meta.id,
        rooms=tuple(room_ids),
        texture_levels=tuple(texture_levels),
        exhibits=tuple(exhibits),
        room_textures=room_textures(world, room_of_thing),
    )


def thing_rooms(compiled: CompiledWorld) -> np.ndarray:
    things = compiled.world.things
    xy = zip(things["x"].tolist(), things["y"].tolist(), strict=True)
    return np.array([compiled.room_at(x, y) for x, y in xy], dtype=np.int32)


def room_textures(world: World, room_of_thing: np.ndarray) -> tuple[tuple[int, ...], ...]:
    """Per room, every texture its floor, ceiling, walls (seen from it) and exhibits show."""
    rooms, walls = world.rooms, world.walls
    every_room = np.arange(len(rooms))
    keys = [every_room, every_room]
    values = [rooms["floor_tex"], rooms["ceiling_tex"]]
    for side, columns in (("front", ROOM_WALL_SIDES), ("back", BACK_WALL_SIDES)):
        keys += [walls[side]] * len(columns)
        values += [walls[column] for column in columns]
    names = world.texture_names
    for thing in np.flatnonzero(world.things["kind"] == ThingKind.EXHIBIT):
        ref = int(world.things["ref"][thing])
        if ref != NO_INDEX and world.sources[ref] in names:
            keys.append(room_of_thing[thing : thing + 1])
            values.append(np.array([names.index(world.sources[ref])]))
    key, value = np.concatenate(keys), np.concatenate(values)
    shown = value != NO_INDEX
    return tuple(tuple(t.tolist()) for t in _grouped(key[shown], value[shown], len(rooms)))


def _walls_by_room(walls: np.ndarray, count: int) -> list[np.ndarray]:
    """Per room, the walls touching it (portals in both of their rooms), ascending."""
    index = np.arange(len(walls))
    return _grouped(np.concatenate([walls["front"], walls["back"]]), np.tile(index, 2), count)


def _grouped(keys: np.ndarray, values: np.ndarray, count: int) -> list[np.ndarray]:
    """Per key 0..count-1, the distinct values paired with it, ascending; other keys are
    dropped. One sort of the pairs: scanning every row once per room is quadratic, and made
    an edit of a 45,000-wall world take seconds."""
    inside = (keys >= 0) & (keys < count)
    pairs = np.stack([keys[inside], values[inside]], axis=1).astype(np.int64).reshape(-1, 2)
    pairs = np.unique(pairs, axis=0)
    bounds = np.searchsorted(pairs[:, 0], np.arange(count + 1))
    return [pairs[start:end, 1] for start, end in itertools.pairwise(bounds)]


def _room_bytes(world: World, room: int, walls: np.ndarray, things: np.ndarray) -> bytes:
    vertices = np.unique(np.concatenate([world.walls["v0"][walls], world.walls["v1"][walls]]))
    return encode_container(
        {"kind": "room", "room": room},
        {
            "room": world.rooms[room : room + 1],
            "wall_index": walls.astype(np.int32),
            "walls": world.walls[walls],
            "vertex_index": vertices.astype(np.int32),
            "vertices": world.vertices[vertices],
            "thing_index": things.astype(np.int32),
            "things": world.things[things],
        },
    )


def _exhibit_bytes(world: World, thing: int) -> bytes:
    ref = int(world.things["ref"][thing])
    media = world.sources[ref] if ref != NO_INDEX else None
    return encode_container(
        {"kind": "exhibit", "media": media},
        {"thing_index": np.array([thing], np.int32), "things": world.things[thing : thing + 1]},
    )


def _meta_bytes(world: World, room_of_thing: np.ndarray) -> bytes:
    referenced = np.zeros(len(world.vertices), bool)
    referenced[world.walls["v0"]] = True
    referenced[world.walls["v1"]] = True
    loose_vertices = np.flatnonzero(~referenced)
    loose_things = np.flatnonzero(room_of_thing == NO_INDEX)
    header = {
        "kind": "meta",
        "name": world.name,
        "room_names": list(world.room_names),
        "textures": [[t.name, t.path] for t in world.textures],
        "channels": [[c.group, c.port] for c in world.channels],
        "links": list(world.links),
        "sources": list(world.sources),
        "counts": {name: len(getattr(world, name)) for name in TABLE_DTYPES},
    }
    return encode_container(
        header,
        {
            "vertex_index": loose_vertices.astype(np.int32),
            "vertices": world.vertices[loose_vertices],
            "thing_index": loose_things.astype(np.int32),
            "things": world.things[loose_things],
        },
    )


def _texture_pngs(mips: MipAtlas, texture: int, name: str) -> list[tuple[bytes, int, int]]:
    """Each mip level of `texture`, full size first, as lossless PNG."""
    first, count = int(mips.first_level[texture]), int(mips.level_count[texture])
    result = []
    for level in mips.levels[first : first + count]:
        offset, w, h = int(level["offset"]), int(level["width"]), int(level["height"])
        rgb = mips.texels[offset : offset + w * h].reshape(h, w, 3)
        ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        if not ok:
            raise ChunkError(f"texture {texture}", "PNG encoding failed")
        result.append((_with_name(png.tobytes(), name), w, h))
    return result


def _with_name(png: bytes, name: str) -> bytes:
    """The PNG with a tEXt chunk naming its texture right after IHDR, so two textures whose
    levels happen to look alike are still two chunks, each naming one texture."""
    body = b"tEXt" + b"cuvr-texture\0" + name.encode("latin-1", "replace")
    text = struct.pack(">I", len(body) - 4) + body + struct.pack(">I", zlib.crc32(body))
    end_of_ihdr = 8 + 4 + 4 + 13 + 4
    return png[:end_of_ihdr] + text + png[end_of_ihdr:]


# -- assembly ----------------------------------------------------------------------------------


def decode_texture(data: bytes, where: str = "texture chunk") -> np.ndarray:
    """An RGB uint8 image from a texture chunk, refusing oversized images before decoding."""
    width, height = png_size(data, where)
    if width > MAX_TEXTURE_SIDE or height > MAX_TEXTURE_SIDE or width * height > MAX_TEXTURE_TEXELS:
        raise ChunkError(where, f"texture is {width}x{height}, over the size limit")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ChunkError(where, "PNG data does not decode")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def png_size(data: bytes, where: str = "texture") -> tuple[int, int]:
    """Width and height from a PNG's IHDR, without decoding the pixels."""
    if len(data) < 24 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        raise ChunkError(where, "is not a PNG image")
    return struct.unpack(">II", data[16:24])


def assemble_world(meta: bytes, rooms: Sequence[bytes], exhibits: Sequence[bytes] = ()) -> World:
    """The world whose meta, room and exhibit chunks these are (extras are not carried)."""
    header, loose = decode_container(meta, "meta chunk")
    try:
        counts = {name: int(header["counts"][name]) for name in TABLE_DTYPES}
        strings = _meta_strings(header)
    except (KeyError, TypeError, ValueError) as error:
        raise ChunkError("meta chunk", f"header is incomplete ({error})") from None
    tables = {name: np.zeros(counts[name], dtype) for name, dtype in TABLE_DTYPES.items()}
    _scatter(tables, loose, "meta chunk")
    for i, data in enumerate(rooms):
        room_header, room_tables = decode_container(data, f"room chunk {i}")
        _scatter(tables, room_tables, f"room chunk {i}")
        _scatter_rooms(tables["rooms"], room_header, room_tables, f"room chunk {i}")
    for i, data in enumerate(exhibits):
        _scatter(tables, decode_container(data, f"exhibit chunk {i}")[1], f"exhibit chunk {i}")
    try:
        return World(**tables, **strings)
    except (TypeError, ValueError) as error:
        raise ChunkError("chunks", f"do not assemble into a world ({error})") from None


def _meta_strings(header: Mapping[str, Any]) -> dict[str, object]:
    return {
        "name": str(header["name"]),
        "room_names": tuple(str(n) for n in header["room_names"]),
        "textures": tuple(Texture(str(n), str(p)) for n, p in header["textures"]),
        "channels": tuple(Channel(str(g), int(p)) for g, p in header["channels"]),
        "links": tuple(str(u) for u in header["links"]),
        "sources": tuple(str(s) for s in header["sources"]),
    }


def _scatter(tables: dict[str, np.ndarray], found: Mapping[str, np.ndarray], where: str) -> None:
    for name in ("vertices", "walls", "things"):
        if name not in found:
            continue
        index = found.get(f"{name[:-1] if name != 'vertices' else 'vertex'}_index")
        rows = found[name]
        if index is None or len(index) != len(rows):
            raise ChunkError(where, f"{name} come without a matching index")
        if len(index) and (index.min() < 0 or index.max() >= len(tables[name])):
            raise ChunkError(where, f"{name} index outside the world's {len(tables[name])} rows")
        tables[name][index] = rows


def _scatter_rooms(
    rooms: np.ndarray, header: Mapping[str, object], found: Mapping[str, np.ndarray], where: str
) -> None:
    room = header.get("room")
    if not isinstance(room, int) or not 0 <= room < len(rooms) or len(found.get("room", ())) != 1:
        raise ChunkError(where, f"names room {room!r}, not one of the world's {len(rooms)}")
    rooms[room] = found["room"][0]
