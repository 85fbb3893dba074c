"""Which chunks to send a client next: a pure function of its pose, the world and its cache.

The order follows Overte's entity-server rule applied to rooms: the room the viewer stands in
first, then the rooms it can see through portals, ranked by apparent size (r/d, bounding radius
over distance) with those inside the view cone ahead of those behind; the rooms it cannot see
come last, ranked the same way. That makes three groups: in view, around, hidden. For each in
turn go its geometry and coarse texture mips, then, level by level, the finer mips it needs
(by how far off each room is, at the renderer's texel density); after all three, the finer
mips nothing needs yet. Every texture's levels arrive coarse to fine, and the view in front of
the viewer, as the renderer will draw it, is complete before anything else.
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
TEXELS_PER_METRE = 32.0  # the worlds' texture density (as client.render.renderer draws it)
NOMINAL_WIDTH = 640  # pixels across the client's view (its default window)
WIDEST_HALF_FOV = math.radians(80.0)  # a planar projection cannot go much wider
# Room groups, in sending order: the viewer's room and the visible rooms in the view cone; the
# visible rooms outside it; the rooms out of sight.
IN_VIEW, AROUND, HIDDEN = range(3)
NO_LEVEL = 64  # coarser than any texture's coarsest level: no fine level is needed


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
    nearest: float  # metres from the viewer to the room's bounding box (0 inside it)
    holds_viewer: bool = False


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
    gap_x = np.maximum(np.maximum(bounds[:, 0] - pose.x, pose.x - bounds[:, 2]), 0.0)
    gap_y = np.maximum(np.maximum(bounds[:, 1] - pose.y, pose.y - bounds[:, 3]), 0.0)
    nearest = np.nan_to_num(np.hypot(gap_x, gap_y), nan=math.inf)
    ranks = [
        RoomRank(r, r in visible, bool(in_cone[r]), float(size[r]), float(nearest[r]), r == here)
        for r in range(len(size))
    ]
    return sorted(
        ranks, key=lambda k: (not k.holds_viewer, not k.visible, not k.in_cone, -k.apparent_size)
    )


def finest_level(distance: float, half_fov: float) -> int:
    """The finest mip level (0 is full size) the renderer samples on a surface `distance`
    metres away: one level coarser per doubling of level-0 texels per pixel from sqrt(2) on.
    The depth it divides by is at least distance * cos(half_fov), so this never undershoots."""
    half_fov = min(half_fov, WIDEST_HALF_FOV)
    focal = (NOMINAL_WIDTH / 2) / math.tan(half_fov)
    footprint = distance * math.cos(half_fov) * TEXELS_PER_METRE / focal
    if not math.isfinite(footprint):  # a room with no walls, nowhere: nothing fine is needed
        return NO_LEVEL
    level = 0
    while footprint >= math.sqrt(2):
        footprint /= 2
        level += 1
    return level


def schedule(
    pose: ViewPose, compiled: CompiledWorld, packed: PackedWorld, have: Iterable[str] = ()
) -> list[str]:
    """Chunk ids to send, in order, leaving out those in `have`."""
    ranks = rank_rooms(compiled, pose)
    plans = [
        _group_plan(packed, [k for k in ranks if _group(k) == group], pose.half_fov)
        for group in (IN_VIEW, AROUND, HIDDEN)
    ]
    order = [packed.meta, *(c for now, _ in plans for c in now), *(c for _, d in plans for c in d)]
    sent = set(have)
    result = []
    for chunk in order:
        if chunk not in sent:
            sent.add(chunk)
            result.append(chunk)
    return result


def _group(rank: RoomRank) -> int:
    if rank.holds_viewer or (rank.visible and rank.in_cone):
        return IN_VIEW
    return AROUND if rank.visible else HIDDEN


def _group_plan(
    packed: PackedWorld, ranks: list[RoomRank], half_fov: float
) -> tuple[list[str], list[str]]:
    """What a group of rooms needs to be seen (geometry, coarse mips and exhibits room by
    room, then tier by tier the finer mips each room's distance needs) and, tier by tier,
    the detail it cannot show yet."""
    now: list[str] = []
    needed: dict[int, list[str]] = {}
    later: dict[int, list[str]] = {}
    for rank in ranks:
        now.append(packed.rooms[rank.room])
        finest = finest_level(rank.nearest, half_fov)
        for texture in packed.room_textures[rank.room]:
            for chunk_id in packed.texture_levels[texture]:
                chunk = packed.chunks[chunk_id]
                side = max(chunk.width, chunk.height)
                if side <= COARSE_SIDE:
                    now.append(chunk_id)
                else:
                    tiers = needed if chunk.level >= finest else later
                    tiers.setdefault(side, []).append(chunk_id)
        now += packed.exhibits[rank.room]
    now += [c for side in sorted(needed) for c in needed[side]]
    return now, [c for side in sorted(later) for c in later[side]]
