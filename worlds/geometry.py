"""The real 3D geometry of a 2.5D world: wall quads, floor and ceiling triangles, per room.

A room's mesh is what someone standing in it sees: the middle of its solid walls and, through
each portal, the lower part (where the neighbour's floor is higher) and the upper part (where
the neighbour's ceiling is lower). Each part belongs to the room it faces, so a portal's two
sides land in the two rooms' meshes. Floors and ceilings are the room's polygon (holes
included) triangulated by earcut. The USD store writes these meshes for usdview and Blender;
exporters can check their triangle counts against `triangle_counts`.
"""

from __future__ import annotations

from dataclasses import dataclass

import mapbox_earcut
import numpy as np
import shapely

from worlds.model import World


@dataclass(frozen=True, eq=False)
class RoomMesh:
    # (q, 4, 3) corners, counter-clockwise seen from the room (outward normal faces it).
    wall_quads: np.ndarray
    floor: np.ndarray  # (t, 3, 3) triangles, counter-clockwise seen from above
    ceiling: np.ndarray  # (t, 3, 3) triangles, counter-clockwise seen from below

    @property
    def triangle_count(self) -> int:
        return 2 * len(self.wall_quads) + len(self.floor) + len(self.ceiling)


def room_polygons(world: World) -> list[shapely.Polygon | shapely.MultiPolygon]:
    """Each room's floor plan, from the walls on either side of it (holes are inner loops)."""
    start, end = world.wall_points()
    sides = np.concatenate([world.walls["front"], world.walls["back"]])
    wall = np.concatenate([np.arange(len(world.walls))] * 2)
    order = np.argsort(sides, kind="stable")
    bounds = np.searchsorted(sides[order], np.arange(len(world.rooms) + 1))
    polygons = []
    for room in range(len(world.rooms)):
        mine = np.unique(wall[order[bounds[room] : bounds[room + 1]]])
        lines = shapely.linestrings(np.stack([start[mine], end[mine]], axis=1))
        area = shapely.build_area(shapely.unary_union(lines)) if len(mine) else None
        valid = isinstance(area, shapely.Polygon | shapely.MultiPolygon)
        polygons.append(area if valid else shapely.Polygon())
    return polygons


def triangulate(area: shapely.Polygon | shapely.MultiPolygon) -> np.ndarray:
    """(t, 3, 2) triangles covering `area`, counter-clockwise."""
    parts = [area] if isinstance(area, shapely.Polygon) else list(area.geoms)
    triangles = [_triangulate_polygon(shapely.orient_polygons(p)) for p in parts if not p.is_empty]
    return np.concatenate(triangles) if triangles else np.zeros((0, 3, 2))


def _triangulate_polygon(polygon: shapely.Polygon) -> np.ndarray:
    rings = [np.asarray(polygon.exterior.coords)[:-1]]
    rings += [np.asarray(ring.coords)[:-1] for ring in polygon.interiors]
    points = np.concatenate(rings)
    ends = np.cumsum([len(ring) for ring in rings]).astype(np.uint32)
    indices = mapbox_earcut.triangulate_float64(points, ends).reshape(-1, 3)
    triangles = points[indices]
    # earcut does not promise a winding; make every triangle counter-clockwise.
    (ax, ay), (bx, by), (cx, cy) = triangles[:, 0].T, triangles[:, 1].T, triangles[:, 2].T
    clockwise = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax) < 0
    triangles[clockwise] = triangles[clockwise][:, ::-1]
    return triangles


# The wall parts, named as the texture columns they show.
PARTS = ("front_middle", "front_lower", "front_upper", "back_lower", "back_upper")


@dataclass(frozen=True, eq=False)
class WallParts:
    """Every visible wall part, row-aligned: the room it faces, the wall it is part of, which
    part it is (an index into PARTS), the side texture it shows (an index into
    World.textures, or -1) and its (4, 3) corners."""

    owner: np.ndarray
    wall: np.ndarray
    part: np.ndarray
    texture: np.ndarray
    quads: np.ndarray


def wall_parts(world: World) -> WallParts:
    """Solid walls' middles, then portals' front lower, front upper, back lower, back upper
    parts; a part of no height is left out."""
    walls, rooms = world.walls, world.rooms
    start, end = world.wall_points()
    front, back = walls["front"], walls["back"]
    valid_front = (front >= 0) & (front < len(rooms))
    portal = valid_front & (back >= 0) & (back < len(rooms))
    floor, ceiling = rooms["floor"].astype(float), rooms["ceiling"].astype(float)
    ff, fc = floor[front], ceiling[front]
    bf, bc = floor[np.where(portal, back, 0)], ceiling[np.where(portal, back, 0)]
    solid = valid_front & ~portal
    # (mask, facing room, bottom, top, seen from the front side?, texture column)
    parts = [
        (solid, front, ff, fc, True),
        (portal, front, ff, np.minimum(bf, fc), True),
        (portal, front, np.maximum(bc, ff), fc, True),
        (portal, back, bf, np.minimum(ff, bc), False),
        (portal, back, np.maximum(fc, bf), bc, False),
    ]
    owners, ids, kinds, textures, quads = [], [], [], [], []
    for kind, (mask, room, bottom, top, from_front) in enumerate(parts):
        keep = mask & (top > bottom)
        a, b = (start[keep], end[keep]) if from_front else (end[keep], start[keep])
        lo, hi = bottom[keep, None], top[keep, None]
        quads.append(
            np.stack(
                [np.hstack([a, lo]), np.hstack([b, lo]), np.hstack([b, hi]), np.hstack([a, hi])],
                axis=1,
            )
        )
        owners.append(room[keep])
        ids.append(np.flatnonzero(keep))
        kinds.append(np.full(len(ids[-1]), kind))
        textures.append(walls[PARTS[kind]][keep])
    return WallParts(*(np.concatenate(c) for c in (owners, ids, kinds, textures, quads)))


def room_meshes(world: World) -> tuple[RoomMesh, ...]:
    parts = wall_parts(world)
    owners, quads = parts.owner, parts.quads
    order = np.argsort(owners, kind="stable")
    bounds = np.searchsorted(owners[order], np.arange(len(world.rooms) + 1))
    meshes = []
    for room, polygon in enumerate(room_polygons(world)):
        flat = triangulate(polygon)
        floor_z, ceiling_z = world.rooms["floor"][room], world.rooms["ceiling"][room]
        floor = np.concatenate([flat, np.full((*flat.shape[:2], 1), floor_z)], axis=2)
        ceiling = np.concatenate([flat, np.full((*flat.shape[:2], 1), ceiling_z)], axis=2)
        meshes.append(
            RoomMesh(quads[order[bounds[room] : bounds[room + 1]]], floor, ceiling[:, ::-1])
        )
    return tuple(meshes)


def triangle_counts(world: World) -> np.ndarray:
    """Triangles per room (a wall quad counts two), the figure exporters are checked against."""
    return np.array([mesh.triangle_count for mesh in room_meshes(world)], dtype=np.int64)
