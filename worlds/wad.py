"""Doom WAD files: the lump directory, map lumps and the graphics formats, read from bytes.

A WAD is a 12-byte header ("IWAD" or "PWAD", lump count, directory offset), then a directory
of 16-byte entries (offset, size, 8-byte name). Map lumps are fixed-size little-endian records,
so each becomes a numpy structured array in one `frombuffer`. Graphics are palette indices:
flats are raw 64x64 bytes, patches are Doom's column-of-posts picture format, and wall textures
are composited from patches as TEXTURE1/TEXTURE2 and PNAMES describe.

Every count and offset is checked against the bytes that hold it, so a truncated or corrupt
WAD raises `WorldError` naming the lump and what is wrong; nothing here loops on input-chosen
counts without a bound.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
from numba import njit

from worlds.errors import WorldError

HEADER_DTYPE = np.dtype([("ident", "S4"), ("count", "<i4"), ("offset", "<i4")])
LUMP_DTYPE = np.dtype([("offset", "<i4"), ("size", "<i4"), ("name", "S8")])

THING_DTYPE = np.dtype(
    [("x", "<i2"), ("y", "<i2"), ("angle", "<i2"), ("type", "<i2"), ("flags", "<i2")]
)
LINEDEF_DTYPE = np.dtype(
    [
        ("v1", "<u2"),
        ("v2", "<u2"),
        ("flags", "<u2"),
        ("special", "<u2"),
        ("tag", "<u2"),
        ("right", "<u2"),
        ("left", "<u2"),
    ]
)
SIDEDEF_DTYPE = np.dtype(
    [
        ("xoff", "<i2"),
        ("yoff", "<i2"),
        ("upper", "S8"),
        ("lower", "S8"),
        ("middle", "S8"),
        ("sector", "<u2"),
    ]
)
VERTEX_DTYPE = np.dtype([("x", "<i2"), ("y", "<i2")])
SECTOR_DTYPE = np.dtype(
    [
        ("floor", "<i2"),
        ("ceiling", "<i2"),
        ("floor_flat", "S8"),
        ("ceiling_flat", "S8"),
        ("light", "<i2"),
        ("special", "<u2"),
        ("tag", "<u2"),
    ]
)
# TEXTURE1/2 entries: a 22-byte header, then one 10-byte record per patch.
TEXTURE_HEADER_DTYPE = np.dtype(
    [
        ("name", "S8"),
        ("masked", "<i4"),
        ("width", "<i2"),
        ("height", "<i2"),
        ("column_directory", "<i4"),
        ("patch_count", "<i2"),
    ]
)
PATCH_PLACEMENT_DTYPE = np.dtype(
    [
        ("origin_x", "<i2"),
        ("origin_y", "<i2"),
        ("patch", "<i2"),
        ("step_dir", "<i2"),
        ("colormap", "<i2"),
    ]
)
PICTURE_HEADER_DTYPE = np.dtype(
    [("width", "<u2"), ("height", "<u2"), ("left", "<i2"), ("top", "<i2")]
)

NO_SIDEDEF = 0xFFFF
FLAT_SIZE = 64
TRANSPARENT = -1  # palette index of a texel no patch covers
# Doom's largest real textures and patches are 1024 texels a side; past this it is corruption.
MAX_IMAGE_SIZE = 4096
# A texture's patches may overlap, but Freedoom's busiest paints 131,072 texels (a 1024x128
# sky). A few full overdraws of the largest canvas is far past any real one; 32,767 patches
# of 4096x4096 on it kept an importer busy for hours.
MAX_PAINTED_TEXELS = 4 * MAX_IMAGE_SIZE * MAX_IMAGE_SIZE

# The lumps that follow a map marker, in order; the first five are the map itself.
MAP_LUMP_NAMES = (
    "THINGS",
    "LINEDEFS",
    "SIDEDEFS",
    "VERTEXES",
    "SEGS",
    "SSECTORS",
    "NODES",
    "SECTORS",
    "REJECT",
    "BLOCKMAP",
    "BEHAVIOR",
)


def lump_name(raw: bytes) -> str:
    """An 8-byte name: up to its first NUL, upper-cased (Doom looks names up that way)."""
    return raw.split(b"\0", 1)[0].decode("latin-1").upper()


@dataclass(frozen=True, eq=False)
class MapLumps:
    """One map's records, straight from the WAD (Doom map units, Doom indices)."""

    name: str
    things: np.ndarray  # THING_DTYPE
    linedefs: np.ndarray  # LINEDEF_DTYPE
    sidedefs: np.ndarray  # SIDEDEF_DTYPE
    vertexes: np.ndarray  # VERTEX_DTYPE
    sectors: np.ndarray  # SECTOR_DTYPE


@dataclass(frozen=True, eq=False)
class Wad:
    where: str  # the file, for error messages
    data: bytes
    kind: str  # "IWAD" or "PWAD"
    directory: np.ndarray  # LUMP_DTYPE
    names: tuple[str, ...]

    def index(self, name: str, start: int = 0, stop: int | None = None) -> int:
        """The last lump called `name` in [start, stop) (later lumps override earlier ones),
        or -1."""
        stop = len(self.names) if stop is None else stop
        for i in range(stop - 1, start - 1, -1):
            if self.names[i] == name:
                return i
        return -1

    def lump(self, index: int) -> bytes:
        entry = self.directory[index]
        offset, size = int(entry["offset"]), int(entry["size"])
        return self.data[offset : offset + size]

    def named(self, name: str) -> bytes:
        index = self.index(name)
        if index < 0:
            hint = "is this a Doom IWAD?"
            if self.kind == "PWAD":  # a PWAD takes what it lacks from its game
                hint = "pass its game's IWAD too: --iwad freedoom2.wad, or the one it was made for"
            raise WorldError(self.where, f"has no {name} lump", hint)
        return self.lump(index)

    def map_names(self) -> tuple[str, ...]:
        """Every map marker: a lump followed by THINGS then LINEDEFS (any naming scheme)."""
        names = self.names
        return tuple(
            names[i]
            for i in range(len(names) - 2)
            if names[i + 1] == "THINGS" and names[i + 2] == "LINEDEFS"
        )

    def map_lumps(self, map_name: str) -> MapLumps:
        marker = self.index(map_name.upper())
        if marker < 0 or map_name.upper() not in self.map_names():
            known = ", ".join(self.map_names()) or "none"
            raise WorldError(self.where, f"has no map {map_name!r}", f"maps here: {known}")
        block = self._map_block(marker)
        where = f"{self.where} {self.names[marker]}"
        if "BEHAVIOR" in block:
            raise WorldError(where, "is a Hexen-format map", "only Doom-format maps are read")
        records = {}
        for lump, dtype in (
            ("THINGS", THING_DTYPE),
            ("LINEDEFS", LINEDEF_DTYPE),
            ("SIDEDEFS", SIDEDEF_DTYPE),
            ("VERTEXES", VERTEX_DTYPE),
            ("SECTORS", SECTOR_DTYPE),
        ):
            if lump not in block:
                raise WorldError(where, f"has no {lump} lump", "the map is incomplete")
            records[lump] = records_of(self.lump(block[lump]), dtype, f"{where} {lump}")
        return MapLumps(
            self.names[marker],
            records["THINGS"],
            records["LINEDEFS"],
            records["SIDEDEFS"],
            records["VERTEXES"],
            records["SECTORS"],
        )

    def _map_block(self, marker: int) -> dict[str, int]:
        block: dict[str, int] = {}
        for i in range(marker + 1, min(marker + 1 + len(MAP_LUMP_NAMES), len(self.names))):
            if self.names[i] not in MAP_LUMP_NAMES or self.names[i] in block:
                break
            block[self.names[i]] = i
        return block

    @cached_property
    def palette(self) -> np.ndarray:
        """PLAYPAL palette 0 as (256, 3) RGB uint8."""
        playpal = self.named("PLAYPAL")
        if len(playpal) < 768:
            raise WorldError(f"{self.where} PLAYPAL", f"is {len(playpal)} bytes, needs 768")
        return np.frombuffer(playpal, np.uint8, 768).reshape(256, 3)

    def namespace(self, starts: tuple[str, ...], ends: tuple[str, ...]) -> dict[str, int]:
        """Lumps between start and end markers (e.g. F_START..F_END), name -> last index."""
        found: dict[str, int] = {}
        inside = False
        for i, name in enumerate(self.names):
            if name in starts:
                inside = True
            elif name in ends:
                inside = False
            elif inside:
                found[name] = i
        return found

    @cached_property
    def flats(self) -> dict[str, int]:
        return self.namespace(("F_START", "FF_START"), ("F_END", "FF_END"))

    @cached_property
    def patches(self) -> dict[str, int]:
        return self.namespace(("P_START", "PP_START"), ("P_END", "PP_END"))

    @cached_property
    def library(self) -> TextureLibrary:
        return texture_library(self)


def read_wad(path: str | Path) -> Wad:
    path = Path(path)
    return parse_wad(path.read_bytes(), str(path))


def parse_wad(data: bytes, where: str) -> Wad:
    if len(data) < HEADER_DTYPE.itemsize:
        raise WorldError(where, f"is {len(data)} bytes, too short for a WAD header")
    header = np.frombuffer(data, HEADER_DTYPE, 1)[0]
    kind = header["ident"].decode("latin-1")
    if kind not in ("IWAD", "PWAD"):
        raise WorldError(where, f"starts with {header['ident']!r}, not IWAD or PWAD")
    count, offset = int(header["count"]), int(header["offset"])
    end = offset + count * LUMP_DTYPE.itemsize
    if count < 0 or offset < HEADER_DTYPE.itemsize or end > len(data):
        raise WorldError(
            where,
            f"directory of {count} lumps at offset {offset} does not fit in {len(data)} bytes",
            "the file is truncated or corrupt",
        )
    directory = np.frombuffer(data, LUMP_DTYPE, count, offset)
    outside = (directory["offset"] < 0) | (directory["size"] < 0)
    outside |= directory["offset"].astype(np.int64) + directory["size"] > len(data)
    names = tuple(lump_name(bytes(n)) for n in directory["name"])
    if outside.any():
        bad = int(np.argmax(outside))
        raise WorldError(
            f"{where} {names[bad]}",
            f"lump {bad} spans {directory['offset'][bad]}+{directory['size'][bad]} bytes, "
            f"past the end of the {len(data)}-byte file",
            "the file is truncated or corrupt",
        )
    return Wad(where, data, kind, directory, names)


def combine_wads(wads: Sequence[Wad]) -> Wad:
    """Load order as Doom's `-file`: later WADs' lumps override earlier ones of the same name,
    so a PWAD's maps and textures take the IWAD's palette, patches and flats."""
    if not wads:
        raise ValueError("combine_wads needs at least one WAD")
    where = " + ".join(w.where for w in wads)
    starts = np.cumsum([0] + [len(w.data) for w in wads[:-1]])
    if starts[-1] + len(wads[-1].data) > np.iinfo(np.int32).max:
        raise WorldError(where, "together exceed 2 GiB")
    directory = np.concatenate([w.directory for w in wads])
    directory["offset"] += np.repeat(starts, [len(w.directory) for w in wads]).astype(np.int32)
    names = tuple(name for w in wads for name in w.names)
    return Wad(where, b"".join(w.data for w in wads), wads[-1].kind, directory, names)


def records_of(lump: bytes, dtype: np.dtype, where: str, skip: int = 0) -> np.ndarray:
    """The lump's bytes from `skip` on as an array of `dtype` records; they must fill it."""
    size = len(lump) - skip
    if size < 0 or size % dtype.itemsize:
        raise WorldError(
            where,
            f"is {len(lump)} bytes, not a whole number of {dtype.itemsize}-byte records",
            "the file is truncated or corrupt",
        )
    return np.frombuffer(lump, dtype, size // dtype.itemsize, skip)


def _counted_table(lump: bytes, where: str, item_size: int) -> int:
    """A lump opening with a 32-bit count of `item_size`-byte items: check the count fits."""
    if len(lump) < 4:
        raise WorldError(where, f"is {len(lump)} bytes, too short for its count")
    count = int(np.frombuffer(lump, "<i4", 1)[0])
    if count < 0 or 4 + count * item_size > len(lump):
        raise WorldError(
            where,
            f"claims {count} entries of {item_size} bytes but is {len(lump)} bytes",
            "the file is truncated or corrupt",
        )
    return count


@dataclass(frozen=True, eq=False)
class TextureDef:
    name: str
    width: int
    height: int
    placements: np.ndarray  # PATCH_PLACEMENT_DTYPE; "patch" indexes the PNAMES tuple


@dataclass(frozen=True, eq=False)
class TextureLibrary:
    """A WAD's wall textures and flats, decoded to RGB on request."""

    wad: Wad
    patch_names: tuple[str, ...]
    textures: Mapping[str, TextureDef]
    decoded: dict[str, np.ndarray] = field(default_factory=dict, repr=False)  # patch cache

    def wall_texture(self, name: str) -> np.ndarray:
        """The composited wall texture as (height, width, 3) RGB; uncovered texels are black
        (palette-independent, and what most renderers show through an unmasked hole)."""
        return self._rgb(self.wall_indices(name))

    def wall_indices(self, name: str) -> np.ndarray:
        """The composited texture as int16 palette indices, TRANSPARENT where uncovered."""
        texture = self.textures[name]
        canvas = np.full((texture.height, texture.width), TRANSPARENT, np.int16)
        painted = 0
        for placement in texture.placements:
            patch = self.patch_indices(int(placement["patch"]), texture.name)
            painted += _draw(canvas, patch, int(placement["origin_x"]), int(placement["origin_y"]))
            if painted > MAX_PAINTED_TEXELS:
                raise WorldError(f"{self.wad.where} TEXTURE {name}",
                                 f"its {len(texture.placements)} patches paint over "
                                 f"{MAX_PAINTED_TEXELS} texels, far more than any real texture",
                                 "the WAD is corrupt or built to stall importers")  # fmt: skip
        return canvas

    def patch_indices(self, number: int, texture: str) -> np.ndarray:
        where = f"{self.wad.where} TEXTURE {texture}"
        if not 0 <= number < len(self.patch_names):
            raise WorldError(where, f"uses patch {number} of {len(self.patch_names)} in PNAMES")
        name = self.patch_names[number]
        if name not in self.decoded:
            index = self.wad.patches.get(name)
            index = self.wad.index(name) if index is None else index
            if index < 0:
                raise WorldError(where, f"uses patch {name}, which the WAD does not have")
            self.decoded[name] = decode_picture(self.wad.lump(index), f"{self.wad.where} {name}")
        return self.decoded[name]

    def flat(self, name: str) -> np.ndarray:
        """A 64x64 flat as RGB."""
        raw = self.wad.lump(self.wad.flats[name])
        if len(raw) < FLAT_SIZE * FLAT_SIZE:
            raise WorldError(f"{self.wad.where} {name}", f"flat is {len(raw)} bytes, needs 4096")
        indices = np.frombuffer(raw, np.uint8, FLAT_SIZE * FLAT_SIZE)
        return self._rgb(indices.reshape(FLAT_SIZE, FLAT_SIZE).astype(np.int16))

    def _rgb(self, indices: np.ndarray) -> np.ndarray:
        image = self.wad.palette[np.maximum(indices, 0)]
        image[indices == TRANSPARENT] = 0
        return image


def texture_library(wad: Wad) -> TextureLibrary:
    pnames = wad.named("PNAMES")
    count = _counted_table(pnames, f"{wad.where} PNAMES", 8)
    patch_names = tuple(lump_name(pnames[4 + 8 * i : 12 + 8 * i]) for i in range(count))
    textures: dict[str, TextureDef] = {}
    for lump in ("TEXTURE1", "TEXTURE2"):
        index = wad.index(lump)
        if index >= 0:
            for texture in _texture_defs(wad.lump(index), f"{wad.where} {lump}"):
                textures.setdefault(texture.name, texture)  # the first definition wins
    return TextureLibrary(wad, patch_names, textures)


def _texture_defs(lump: bytes, where: str) -> list[TextureDef]:
    count = _counted_table(lump, where, 4)
    offsets = np.frombuffer(lump, "<i4", count, 4)
    header_size, placement_size = TEXTURE_HEADER_DTYPE.itemsize, PATCH_PLACEMENT_DTYPE.itemsize
    defs = []
    for number, offset in enumerate(offsets.tolist()):
        if not 4 + 4 * count <= offset <= len(lump) - header_size:
            raise WorldError(where, f"texture {number} at offset {offset} is outside the lump")
        header = np.frombuffer(lump, TEXTURE_HEADER_DTYPE, 1, offset)[0]
        name = lump_name(bytes(header["name"]))
        patches = int(header["patch_count"])
        end = offset + header_size + patches * placement_size
        if patches < 0 or end > len(lump):
            raise WorldError(where, f"texture {name} claims {patches} patches past the lump end")
        if not (0 < header["width"] <= MAX_IMAGE_SIZE and 0 < header["height"] <= MAX_IMAGE_SIZE):
            raise WorldError(where, f"texture {name} is {header['width']}x{header['height']}")
        placements = np.frombuffer(lump, PATCH_PLACEMENT_DTYPE, patches, offset + header_size)
        defs.append(TextureDef(name, int(header["width"]), int(header["height"]), placements))
    return defs


def _draw(canvas: np.ndarray, patch: np.ndarray, x: int, y: int) -> int:
    """Paint the patch's covered texels onto the canvas at (x, y), clipped to the canvas;
    returns the area of the clipped patch, the work it took."""
    height, width = canvas.shape
    x0, y0 = max(x, 0), max(y, 0)
    x1, y1 = min(x + patch.shape[1], width), min(y + patch.shape[0], height)
    if x0 >= x1 or y0 >= y1:
        return 0
    source = patch[y0 - y : y1 - y, x0 - x : x1 - x]
    target = canvas[y0:y1, x0:x1]
    covered = source != TRANSPARENT
    target[covered] = source[covered]
    return (x1 - x0) * (y1 - y0)


def decode_picture(lump: bytes, where: str) -> np.ndarray:
    """A picture-format patch as (height, width) int16 palette indices, TRANSPARENT between
    posts. Posts whose top delta does not exceed the previous one continue from it
    (DeePsea's tall-patch convention, so patches over 254 texels tall decode)."""
    header_size = PICTURE_HEADER_DTYPE.itemsize
    if len(lump) < header_size:
        raise WorldError(where, f"picture is {len(lump)} bytes, too short for its header")
    header = np.frombuffer(lump, PICTURE_HEADER_DTYPE, 1)[0]
    width, height = int(header["width"]), int(header["height"])
    if not (0 < width <= MAX_IMAGE_SIZE and 0 < height <= MAX_IMAGE_SIZE):
        raise WorldError(where, f"picture is {width}x{height}, not 1 to {MAX_IMAGE_SIZE} a side")
    if header_size + 4 * width > len(lump):
        raise WorldError(where, f"picture of {width}x{height} does not fit in {len(lump)} bytes")
    columns = np.frombuffer(lump, "<u4", width, header_size).astype(np.int64)
    pixels, bad_column = _decode_posts(np.frombuffer(lump, np.uint8), columns, height)
    if bad_column >= 0:
        raise WorldError(
            where,
            f"picture column {bad_column} runs past the end of the {len(lump)}-byte lump",
            "the file is truncated or corrupt",
        )
    return pixels


@njit(cache=True, nogil=True)
def _decode_posts(data, columns, height):
    """Decode every column's posts; returns (pixels, -1) or (partial pixels, bad column).
    Each post consumes at least 4 bytes, so a column ends within len(data) / 4 steps."""
    width = len(columns)
    pixels = np.full((height, width), -1, np.int16)
    size = len(data)
    for x in range(width):
        position = columns[x]
        top = -1
        while True:
            if position >= size:
                return pixels, x
            delta = data[position]
            if delta == 0xFF:
                break
            if position + 3 >= size:
                return pixels, x
            top = top + delta if delta <= top else delta
            length = data[position + 1]
            first = position + 3
            if first + length + 1 > size:
                return pixels, x
            for i in range(length):
                y = top + i
                if 0 <= y < height:
                    pixels[y, x] = data[first + i]
            position = first + length + 1
    return pixels, -1
