"""Which rooms' multicast groups to be in: the current room plus those in reach through portals.

A room is in reach when a portal chain leads to it and every portal on the way lies within the
visibility radius of the user (Spline's locales: your room plus its neighbours, cut by
distance). Two radii give hysteresis: a group is joined inside the inner radius and left only
outside the outer one, so standing in a doorway does not flap between join and leave. Because
the next room's portal is inside the inner radius well before it is crossed, its group is
joined ahead of arrival and its people are already there when you walk in.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np

from worlds.compiled import CompiledWorld
from worlds.model import NO_INDEX


@dataclass(frozen=True)
class Reach:
    inner: float = 12.0
    outer: float = 16.0


def room_distances(compiled: CompiledWorld, x: float, y: float, limit: float) -> dict[int, float]:
    """Rooms reachable through portals within `limit` metres of (x, y), with the distance to
    the farthest portal on the nearest chain (0 for the room the user stands in)."""
    start = compiled.room_at(x, y)
    if start == NO_INDEX:
        return {}
    best = {start: 0.0}
    queue = [(0.0, start)]
    while queue:
        distance, room = heapq.heappop(queue)
        if distance > best.get(room, np.inf):
            continue
        neighbours, walls = compiled.neighbours(room)
        for neighbour, wall in zip(neighbours.tolist(), walls.tolist(), strict=True):
            through = max(distance, _distance_to_wall(compiled, wall, x, y))
            if through <= limit and through < best.get(neighbour, np.inf):
                best[neighbour] = through
                heapq.heappush(queue, (through, neighbour))
    return best


def _distance_to_wall(compiled: CompiledWorld, wall: int, x: float, y: float) -> float:
    ax, ay = compiled.x0[wall], compiled.y0[wall]
    dx, dy = compiled.x1[wall] - ax, compiled.y1[wall] - ay
    length_sq = dx * dx + dy * dy
    t = 0.0 if length_sq == 0 else min(1.0, max(0.0, ((x - ax) * dx + (y - ay) * dy) / length_sq))
    return float(np.hypot(x - (ax + t * dx), y - (ay + t * dy)))


def wanted_rooms(
    compiled: CompiledWorld, x: float, y: float, current: frozenset[int], reach: Reach
) -> frozenset[int]:
    """The rooms to be joined now, given those joined already (`current`)."""
    distances = room_distances(compiled, x, y, reach.outer)
    keep = {room for room in current if room in distances}
    join = {room for room, distance in distances.items() if distance <= reach.inner}
    return frozenset(keep | join)
