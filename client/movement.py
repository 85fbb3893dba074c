"""Walking: walls block, portals pass when their opening is big enough, floors are followed.

Doom's rules, in metres: a body is `BODY_HEIGHT` tall and `BODY_RADIUS` wide, may climb a
step of `MAX_STEP` and needs the opening between the higher floor and the lower ceiling to
fit it. A blocked move slides along whichever axis is free. Walking through a LINK wall
reports the link, so the session can hop to the other server's world.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from worlds.compiled import CompiledWorld
from worlds.model import NO_INDEX, WallFlag

BODY_HEIGHT = 1.75
BODY_RADIUS = 0.25
MAX_STEP = 0.75
EYE_HEIGHT = 1.6


@dataclass(frozen=True)
class Step:
    x: float
    y: float
    room: int
    link: str | None = None  # set when the step crossed a LINK wall
    blocked: bool = False


def passable(compiled: CompiledWorld, wall: int, from_room: int) -> bool:
    """Can a body go through `wall` coming from `from_room`?"""
    flags = int(compiled.flags[wall])
    back = int(compiled.back[wall])
    if back == NO_INDEX or flags & WallFlag.IMPASSABLE:
        return False
    front = int(compiled.front[wall])
    to_room = back if from_room == front else front
    rooms = compiled.world.rooms
    from_floor, to_floor = float(rooms["floor"][from_room]), float(rooms["floor"][to_room])
    ceiling = min(float(rooms["ceiling"][from_room]), float(rooms["ceiling"][to_room]))
    return to_floor - from_floor <= MAX_STEP and ceiling - max(from_floor, to_floor) >= BODY_HEIGHT


def _link_of(compiled: CompiledWorld, wall: int) -> str | None:
    world = compiled.world
    if compiled.flags[wall] & WallFlag.LINK and world.walls["link"][wall] != NO_INDEX:
        return world.links[int(world.walls["link"][wall])]
    return None


def _try(compiled: CompiledWorld, x: float, y: float, dx: float, dy: float) -> Step | None:
    """The step to (x + dx, y + dy) if nothing blocks it (keeping BODY_RADIUS clear)."""
    length = math.hypot(dx, dy)
    if length == 0:
        return Step(x, y, compiled.room_at(x, y))
    reach_x, reach_y = dx * (1 + BODY_RADIUS / length), dy * (1 + BODY_RADIUS / length)
    room = compiled.room_at(x, y)
    for wall in compiled.walls_between(x, y, x + reach_x, y + reach_y).tolist():
        link = _link_of(compiled, wall)
        if link is not None:
            return Step(x, y, room, link=link)
        if room == NO_INDEX or not passable(compiled, wall, room):
            return None
        front, back = int(compiled.front[wall]), int(compiled.back[wall])
        room = back if room == front else front
    nx, ny = x + dx, y + dy
    landed = compiled.room_at(nx, ny)
    if landed == NO_INDEX or not all(_clear(compiled, landed, nx, ny, *p) for p in _PROBES):
        return None
    return Step(nx, ny, landed)


# The body's extent around where it lands: a wall nearer than BODY_RADIUS on either axis
# blocks, so approaching a wall at a slant stops as far from it as walking straight at it.
_PROBES = ((BODY_RADIUS, 0.0), (-BODY_RADIUS, 0.0), (0.0, BODY_RADIUS), (0.0, -BODY_RADIUS))


def _clear(compiled: CompiledWorld, room: int, x: float, y: float, dx: float, dy: float) -> bool:
    """Can a body in `room` at (x, y) reach out by (dx, dy) through passable walls only?"""
    for wall in compiled.walls_between(x, y, x + dx, y + dy).tolist():
        if room == NO_INDEX or not passable(compiled, wall, room):
            return False
        front, back = int(compiled.front[wall]), int(compiled.back[wall])
        room = back if room == front else front
    return True


def walk(compiled: CompiledWorld, x: float, y: float, dx: float, dy: float) -> Step:
    """Move by (dx, dy) as far as the walls allow, sliding along a blocking wall."""
    for candidate in ((dx, dy), (dx, 0.0), (0.0, dy)):
        if candidate == (0.0, 0.0):
            continue
        step = _try(compiled, x, y, *candidate)
        if step is not None:
            return step if candidate == (dx, dy) else Step(step.x, step.y, step.room, blocked=True)
    return Step(x, y, compiled.room_at(x, y), blocked=True)


def eye_z(compiled: CompiledWorld, room: int) -> float:
    """Eye height above the floor of `room` (the floor follows the room walked into)."""
    floor = float(compiled.world.rooms["floor"][room]) if room != NO_INDEX else 0.0
    return floor + EYE_HEIGHT
