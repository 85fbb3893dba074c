"""Build a `World` from room outlines: the way samples, tests and importers author worlds.

Rooms are polygons. Edges that two rooms share become portals; every other edge becomes a
solid wall facing its room. A vertex of one room lying on another room's edge splits that
edge, so rooms of different widths can meet (a corridor opening into a hall).
"""

from __future__ import annotations

import ipaddress
import itertools
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from worlds.model import (
    NO_INDEX,
    ROOM_DTYPE,
    THING_DTYPE,
    VERTEX_DTYPE,
    WALL_DTYPE,
    Channel,
    Texture,
    ThingKind,
    WallFlag,
    World,
    empty,
)

Point = tuple[float, float]

# Coordinates are snapped to this grid (metres) so that rooms authored separately share
# vertices exactly.
SNAP = 1e-6


@dataclass(frozen=True)
class RoomSpec:
    name: str
    outline: Sequence[Point]
    holes: Sequence[Sequence[Point]] = ()
    floor: float = 0.0
    ceiling: float = 3.0
    floor_tex: str | None = "floor"
    ceiling_tex: str | None = "ceiling"
    wall_tex: str | None = "wall"
    light: float = 0.8
    absorption: float = 0.6
    channel: Channel | None = None


@dataclass(frozen=True)
class WallOverride:
    """Flags or media for the wall whose midpoint is nearest `near` (within `tolerance`)."""

    near: Point
    flags: WallFlag = WallFlag.NONE
    source: str | None = None  # window walls: the live video source
    link: str | None = None  # federation walls: the URL of the room on another server
    texture: str | None = None  # replaces the middle texture of the facing side(s)
    tolerance: float = 0.25


@dataclass(frozen=True)
class ThingSpec:
    kind: ThingKind
    x: float
    y: float
    angle: float = 0.0
    z: float = 0.0
    width: float = 0.0
    height: float = 0.0
    facets: int = 0
    radius: float = 0.0
    speed: float = 0.0
    ref: str | None = None


def spawn(x: float, y: float, angle: float = 0.0) -> ThingSpec:
    return ThingSpec(ThingKind.SPAWN, x, y, angle)


def exhibit(
    x: float,
    y: float,
    angle: float,
    ref: str,
    width: float = 1.0,
    height: float = 1.0,
    z: float = 1.0,
) -> ThingSpec:
    return ThingSpec(ThingKind.EXHIBIT, x, y, angle, z=z, width=width, height=height, ref=ref)


def cylinder(
    x: float, y: float, facets: int = 8, radius: float = 1.0, speed: float = 0.3
) -> ThingSpec:
    return ThingSpec(ThingKind.CYLINDER, x, y, facets=facets, radius=radius, speed=speed, z=0.0)


class _Table:
    """An append-only string (or channel) table, frozen into a World tuple at the end."""

    def __init__(self, initial: Iterable = ()) -> None:
        self._positions: dict[object, int] = {}
        for value in initial:
            self.index(value)

    def index(self, value: object | None) -> int:
        if value is None:
            return NO_INDEX
        return self._positions.setdefault(value, len(self._positions))

    def values(self) -> tuple:
        return tuple(self._positions)


@dataclass
class _Tables:
    textures: _Table = field(default_factory=_Table)
    channels: _Table = field(default_factory=_Table)
    links: _Table = field(default_factory=_Table)
    sources: _Table = field(default_factory=_Table)


def signed_area(points: Sequence[Point]) -> float:
    xy = np.asarray(points, dtype=float)
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _oriented(loop: Sequence[Point], clockwise: bool) -> list[Point]:
    points = list(loop)
    if (signed_area(points) < 0) != clockwise:
        points.reverse()
    return points


def _snap(p: Point) -> tuple[int, int]:
    return (round(p[0] / SNAP), round(p[1] / SNAP))


def _room_edges(rooms: Sequence[RoomSpec]) -> list[tuple[int, tuple[int, int], tuple[int, int]]]:
    """Directed edges (room, a, b) with every room on the right of a -> b."""
    edges = []
    for room_id, room in enumerate(rooms):
        loops = [_oriented(room.outline, clockwise=True)]
        loops += [_oriented(hole, clockwise=False) for hole in room.holes]
        for loop in loops:
            keys = [_snap(p) for p in loop]
            for a, b in zip(keys, keys[1:] + keys[:1], strict=True):
                if a != b:
                    edges.append((room_id, a, b))
    return edges


def _split_at_vertices(edges, vertices: np.ndarray) -> list:
    """Split each edge at every vertex lying strictly inside it (T-junctions)."""
    by_x = np.argsort(vertices[:, 0], kind="stable")
    sorted_x = vertices[by_x, 0]
    result = []
    for room_id, a, b in edges:
        lo, hi = np.searchsorted(sorted_x, [min(a[0], b[0]) - 2, max(a[0], b[0]) + 2])
        candidates = vertices[by_x[lo:hi]]
        pa, d = np.array(a, float), np.array(b, float) - np.array(a, float)
        rel = candidates - pa
        t = rel @ d / float(d @ d)
        off_line = np.abs(rel[:, 0] * d[1] - rel[:, 1] * d[0]) / np.hypot(*d)
        inside = (t > 1e-9) & (t < 1 - 1e-9) & (off_line < 1.5)  # within 1.5 snap units
        order = np.argsort(t[inside])
        splits = [tuple(int(c) for c in p) for p in candidates[inside][order]]
        chain = [a, *splits, b]
        result += [(room_id, p, q) for p, q in itertools.pairwise(chain)]
    return result


def build_world(
    rooms: Sequence[RoomSpec],
    things: Iterable[ThingSpec] = (),
    overrides: Iterable[WallOverride] = (),
    textures: Sequence[Texture] = (),
    name: str = "world",
    base_group: str = "239.255.1.0",
    base_port: int = 50000,
) -> World:
    """Assemble rooms into a World, joining shared edges into portals."""
    tables = _Tables(textures=_Table(t.name for t in textures))
    edges = _room_edges(rooms)
    vertex_keys = sorted({key for _, a, b in edges for key in (a, b)})
    edges = _split_at_vertices(edges, np.array(vertex_keys, dtype=float))
    vertex_index = {key: i for i, key in enumerate(vertex_keys)}

    vertices = np.zeros(len(vertex_keys), dtype=VERTEX_DTYPE)
    vertices["x"] = [k[0] * SNAP for k in vertex_keys]
    vertices["y"] = [k[1] * SNAP for k in vertex_keys]

    walls = _walls_from_edges(edges, rooms, vertex_index, tables)
    _apply_overrides(walls, vertices, overrides, tables)
    room_table = _room_table(rooms, tables, base_group, base_port)
    thing_table = _thing_table(list(things), tables)

    declared = {t.name: t for t in textures}
    texture_refs = tuple(
        declared.get(n, Texture(n, f"textures/{n}.png")) for n in tables.textures.values()
    )
    return World(
        vertices=vertices,
        walls=walls,
        rooms=room_table,
        things=thing_table,
        room_names=tuple(r.name for r in rooms),
        textures=texture_refs,
        channels=tables.channels.values(),
        links=tables.links.values(),
        sources=tables.sources.values(),
        name=name,
    )


def _walls_from_edges(edges, rooms, vertex_index, tables: _Tables) -> np.ndarray:
    by_direction = {(a, b): room_id for room_id, a, b in edges}
    walls = []
    for (a, b), room_id in by_direction.items():
        back = by_direction.get((b, a))
        if back is not None and (b, a) < (a, b):
            continue  # the portal was emitted from its other direction
        walls.append(
            (vertex_index[a], vertex_index[b], room_id, NO_INDEX if back is None else back)
        )
    table = empty(WALL_DTYPE, len(walls))
    for row, (v0, v1, front, back) in zip(table, walls, strict=True):
        row["v0"], row["v1"], row["front"], row["back"] = v0, v1, front, back
        front_tex = tables.textures.index(rooms[front].wall_tex)
        if back == NO_INDEX:
            row["front_middle"] = front_tex
            continue
        back_tex = tables.textures.index(rooms[back].wall_tex)
        row["front_upper"] = row["front_lower"] = front_tex
        row["back_upper"] = row["back_lower"] = back_tex
    return table


def _apply_overrides(walls, vertices, overrides: Iterable[WallOverride], tables: _Tables) -> None:
    mid_x = (vertices["x"][walls["v0"]] + vertices["x"][walls["v1"]]) / 2
    mid_y = (vertices["y"][walls["v0"]] + vertices["y"][walls["v1"]]) / 2
    for override in overrides:
        distance = np.hypot(mid_x - override.near[0], mid_y - override.near[1])
        i = int(np.argmin(distance))
        if distance[i] > override.tolerance:
            raise ValueError(f"no wall midpoint within {override.tolerance} m of {override.near}")
        walls["flags"][i] |= int(override.flags)
        walls["source"][i] = tables.sources.index(override.source)
        walls["link"][i] = tables.links.index(override.link)
        if override.texture is not None:
            texture = tables.textures.index(override.texture)
            walls["front_middle"][i] = texture
            if walls["back"][i] != NO_INDEX:
                walls["back_middle"][i] = texture


def _room_table(rooms, tables: _Tables, base_group: str, base_port: int) -> np.ndarray:
    table = empty(ROOM_DTYPE, len(rooms))
    first_group = int(ipaddress.IPv4Address(base_group)) + 1
    for i, room in enumerate(rooms):
        channel = room.channel or Channel(str(ipaddress.IPv4Address(first_group + i)), base_port)
        row = table[i]
        row["floor"], row["ceiling"] = room.floor, room.ceiling
        row["floor_tex"] = tables.textures.index(room.floor_tex)
        row["ceiling_tex"] = tables.textures.index(room.ceiling_tex)
        row["light"], row["absorption"] = room.light, room.absorption
        row["channel"] = tables.channels.index(channel)
    return table


def _thing_table(things: list[ThingSpec], tables: _Tables) -> np.ndarray:
    table = empty(THING_DTYPE, len(things))
    for row, thing in zip(table, things, strict=True):
        for column in ("kind", "x", "y", "z", "angle", "width", "height", "facets", "radius"):
            row[column] = getattr(thing, column)
        row["speed"] = thing.speed
        row["ref"] = tables.sources.index(thing.ref)
    return table
