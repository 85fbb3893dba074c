"""Which chunks to send a client next: a pure function of its pose, the world and its cache.

The order follows Overte's entity-server rule applied to rooms: the room the viewer stands in
first, then the rooms it can see through portals, ranked by apparent size (r/d, bounding radius
over distance) with those inside the view cone ahead of those behind; the rooms it cannot see
come last, ranked the same way. Within each group geometry and coarse texture mips go first,
finer mips after, level by level, so a whole coarse view arrives before any detail.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from worlds.chunks import PackedWorld
from worlds.compiled import CompiledWorld
from worlds.model import NO_INDEX

# Texture levels at most this many texels on their long side travel with the room geometry.
COARSE_SIDE = 16
VISIBILITY_RAYS = 360
MIN_DISTANCE = 0.5  # metres: closer rooms all count as this close


@dataclass(frozen=True)
class ViewPose:
    """Where a viewer stands and faces (the facing need not be unit length)."""

    x: float
    y: float
    facing_x: float = 1.0
    facing_y: float = 0.0
    half_fov: float = math.radians(45.0)


@dataclass(frozen=True)
class RoomRank:
    room: int
    visible: bool
    in_cone: bool
    apparent_size: float  # r/d


def visible_rooms(compiled: CompiledWorld, x: float, y: float) -> set[int]:
    """Rooms a viewer at (x, y) sees through open portals, sampling rays all around."""
    world = compiled.world
    start = compiled.room_at(x, y)
    if start == NO_INDEX:
        return set()
    seen = {start}
    rooms = world.rooms
    for angle in np.linspace(0.0, 2 * math.pi, VISIBILITY_RAYS, endpoint=False):
        walls, _ = compiled.walls_along_ray(x, y, math.cos(angle), math.sin(angle))
        for wall in walls:
            front, back = int(compiled.front[wall]), int(compiled.back[wall])
            if back == NO_INDEX:
                break
            opening = min(rooms["ceiling"][front], rooms["ceiling"][back]) - max(
                rooms["floor"][front], rooms["floor"][back]
            )
            if opening <= 0:
                break
            seen.update((front, back))
    return seen


def rank_rooms(compiled: CompiledWorld, pose: ViewPose) -> list[RoomRank]:
    """Every room, most urgent first."""
    visible = visible_rooms(compiled, pose.x, pose.y)
    here = compiled.room_at(pose.x, pose.y)
    bounds = compiled.room_bounds
    centre_x = (bounds[:, 0] + bounds[:, 2]) / 2
    centre_y = (bounds[:, 1] + bounds[:, 3]) / 2
    radius = np.hypot(bounds[:, 2] - bounds[:, 0], bounds[:, 3] - bounds[:, 1]) / 2
    dx, dy = centre_x - pose.x, centre_y - pose.y
    distance = np.maximum(np.hypot(dx, dy), MIN_DISTANCE)
    size = np.nan_to_num(radius / distance, nan=0.0, posinf=0.0)  # wall-less rooms: no size
    facing = math.atan2(pose.facing_y, pose.facing_x)
    off_axis = np.abs((np.arctan2(dy, dx) - facing + math.pi) % (2 * math.pi) - math.pi)
    in_cone = off_axis <= pose.half_fov + np.arctan(radius / distance)
    ranks = [RoomRank(r, r in visible, bool(in_cone[r]), float(size[r])) for r in range(len(size))]
    return sorted(
        ranks, key=lambda k: (k.room != here, not k.visible, not k.in_cone, -k.apparent_size)
    )


def schedule(
    pose: ViewPose, compiled: CompiledWorld, packed: PackedWorld, have: Iterable[str] = ()
) -> list[str]:
    """Chunk ids to send, in order, leaving out those in `have`."""
    ranks = rank_rooms(compiled, pose)
    order = [packed.meta]
    for visible in (True, False):
        rooms = [k.room for k in ranks if k.visible == visible]
        order += _group_order(packed, rooms)
    sent = set(have)
    result = []
    for chunk in order:
        if chunk not in sent:
            sent.add(chunk)
            result.append(chunk)
    return result


def _group_order(packed: PackedWorld, rooms: list[int]) -> list[str]:
    """Geometry, coarse mips and exhibits room by room, then finer mips tier by tier."""
    order: list[str] = []
    tiers: dict[int, list[str]] = {}
    for room in rooms:
        order.append(packed.rooms[room])
        for texture in packed.room_textures[room]:
            for chunk_id in packed.texture_levels[texture]:
                chunk = packed.chunks[chunk_id]
                side = max(chunk.width, chunk.height)
                if side <= COARSE_SIDE:
                    order.append(chunk_id)
                else:
                    tiers.setdefault(side, []).append(chunk_id)
        order += packed.exhibits[room]
    for side in sorted(tiers):
        order += tiers[side]
    return order
