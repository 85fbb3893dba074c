"""The 2.5D world model: struct-of-arrays over numpy, in metres.

A `World` is immutable. Its tables are numpy structured arrays, so a 100k-wall world is a
handful of contiguous columns rather than 100k Python objects. Strings (texture names, room
names, link URLs) live in tuples and the arrays index into them; -1 means "none".

Conventions (shared with Doom): a wall runs v0 -> v1 and its *front* side is on the right of
that direction, so a room whose walls all face it is bounded clockwise when seen from above
with y pointing up.
"""

from __future__ import annotations

import enum
import ipaddress
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np

NO_INDEX = -1


class WallFlag(enum.IntFlag):
    NONE = 0
    DOOR = 1
    WINDOW = 2  # shows a live video source instead of a texture
    IMPASSABLE = 4
    LINK = 8  # leads to a room of a world on another scene server


class ThingKind(enum.IntEnum):
    SPAWN = 1
    EXHIBIT = 2
    CYLINDER = 3  # anchor of the rotating multi-faceted cylinder for pose-less participants


VERTEX_DTYPE = np.dtype([("x", "f8"), ("y", "f8")])

# Side textures are indices into World.textures. Offsets are in metres.
WALL_DTYPE = np.dtype(
    [
        ("v0", "i4"),
        ("v1", "i4"),
        ("front", "i4"),
        ("back", "i4"),
        ("flags", "u2"),
        ("front_upper", "i4"),
        ("front_middle", "i4"),
        ("front_lower", "i4"),
        ("back_upper", "i4"),
        ("back_middle", "i4"),
        ("back_lower", "i4"),
        ("front_xoff", "f4"),
        ("front_yoff", "f4"),
        ("back_xoff", "f4"),
        ("back_yoff", "f4"),
        ("link", "i4"),  # index into World.links
        ("source", "i4"),  # window walls: index into World.sources
    ]
)
# The wall columns that hold texture indices.
SIDE_TEXTURES = (
    "front_upper", "front_middle", "front_lower", "back_upper", "back_middle", "back_lower"
)  # fmt: skip

# light is 0..1 (Doom's 0..255 scaled); absorption is the fraction of sound energy a solid
# wall of this room absorbs (0 passes everything, 1 blocks everything).
ROOM_DTYPE = np.dtype(
    [
        ("floor", "f4"),
        ("ceiling", "f4"),
        ("floor_tex", "i4"),
        ("ceiling_tex", "i4"),
        ("light", "f4"),
        ("absorption", "f4"),
        ("channel", "i4"),  # index into World.channels
    ]
)

# One facet per pose-less participant; the builder's default is 8.
MAX_CYLINDER_FACETS = 1024

# angle is the facing yaw in radians (0 = +x, counter-clockwise). Exhibits use width/height
# and ref (index into World.sources: an image texture name or a video source).
# Cylinders use facets, radius and speed (radians per second).
THING_DTYPE = np.dtype(
    [
        ("kind", "u1"),
        ("x", "f8"),
        ("y", "f8"),
        ("z", "f4"),
        ("angle", "f4"),
        ("width", "f4"),
        ("height", "f4"),
        ("facets", "i4"),
        ("radius", "f4"),
        ("speed", "f4"),
        ("ref", "i4"),
    ]
)


@dataclass(frozen=True)
class Channel:
    """A room's media channel: a multicast group and the first of its even/odd port pairs."""

    group: str
    port: int

    def is_valid(self) -> bool:
        try:
            address = ipaddress.IPv4Address(self.group)
        except ValueError:
            return False
        return address.is_multicast and 1024 <= self.port <= 65530 and self.port % 2 == 0


@dataclass(frozen=True)
class Texture:
    """A named image; `path` is relative to the world file (a PNG beside it)."""

    name: str
    path: str


@dataclass(frozen=True, eq=False)
class World:
    vertices: np.ndarray  # VERTEX_DTYPE
    walls: np.ndarray  # WALL_DTYPE
    rooms: np.ndarray  # ROOM_DTYPE
    things: np.ndarray  # THING_DTYPE
    room_names: tuple[str, ...]
    textures: tuple[Texture, ...] = ()
    channels: tuple[Channel, ...] = ()
    links: tuple[str, ...] = ()  # federation URLs
    sources: tuple[str, ...] = ()  # live video sources and exhibit media
    name: str = "world"
    version: int = 0
    # Attributes we do not understand, kept verbatim so round trips lose nothing:
    # prim path -> attribute name -> (type name, value).
    extras: Mapping[str, Mapping[str, tuple[str, object]]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name, dtype in (
            ("vertices", VERTEX_DTYPE),
            ("walls", WALL_DTYPE),
            ("rooms", ROOM_DTYPE),
            ("things", THING_DTYPE),
        ):
            array = getattr(self, name)
            if array.dtype != dtype:
                raise TypeError(f"World.{name} has dtype {array.dtype}, expected {dtype}")
        if len(self.room_names) != len(self.rooms):
            raise ValueError("World.room_names must name every room")

    @property
    def texture_names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.textures)

    def texture_index(self, name: str) -> int:
        return self.texture_names.index(name)

    def wall_points(self) -> tuple[np.ndarray, np.ndarray]:
        """The (n, 2) start and end points of every wall."""
        xy = np.column_stack([self.vertices["x"], self.vertices["y"]])
        return xy[self.walls["v0"]], xy[self.walls["v1"]]

    def with_changes(self, **changes: object) -> World:
        return replace(self, **changes)


def empty(dtype: np.dtype, count: int = 0) -> np.ndarray:
    """A table of `count` rows with every index column set to NO_INDEX."""
    table = np.zeros(count, dtype=dtype)
    for name in dtype.names:
        if dtype[name].kind == "i" and name not in ("v0", "v1", "facets"):
            table[name] = NO_INDEX
    return table
