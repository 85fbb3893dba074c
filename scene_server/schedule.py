"""Which chunks to send a client next: a pure function of its pose, the world and its cache.

The order follows Overte's entity-server rule applied to rooms: the room the viewer stands in
first, then the rooms it can see through portals, ranked by apparent size (r/d, bounding radius
over distance) with those inside the view cone ahead of those behind; the rooms it cannot see
come last, ranked the same way. That makes three groups: in view (the rooms one ray per column
of the view reaches, as a raycaster casts them), around and hidden. First goes the view: its
rooms' geometry, coarse texture mips and exhibits, then, for each texture its rays meet, the
level the renderer samples at the depth they meet it (its texel density over the view's focal
length). Then the rooms around, coarse and at the level their distance needs facing any way;
then the rest of the view's rooms' detail likewise (turning round); then the hidden rooms;
then detail nothing needs yet.

A client builds a texture's coarser levels from the finest it holds (they are its 2x2
reductions), so past the coarse previews a texture needs only its finest wanted level: the
levels between are skipped, and any level coarser than one already sent goes at the very end,
after everything the client cannot derive. So the levels a client cannot derive arrive
coarse to fine, and the frame in front of the viewer is complete before anything else.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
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
VIEW_RAYS = NOMINAL_WIDTH  # one ray per column of the view, as the renderer casts them
WIDEST_HALF_FOV = math.radians(80.0)  # a planar projection cannot go much wider
YAW_MARGIN = math.radians(3.0)  # over half the stream's yaw step (a 64th of a turn)
# Room groups, in sending order: the rooms the view's columns see (the viewer's among them); the
# other visible rooms; the rooms out of sight.
IN_VIEW, AROUND, HIDDEN = range(3)
Depth = Callable[["RoomRank", int], float]  # metres ahead a room's texture is seen at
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
    in_view: bool = False  # seen along the view's own columns (the frame will show it)


def visible_rooms(
    compiled: CompiledWorld, x: float, y: float, angles: np.ndarray | None = None
) -> set[int]:
    """Rooms a viewer at (x, y) sees through open portals along rays at `angles` (radians),
    by default VISIBILITY_RAYS all around."""
    world = compiled.world
    start = compiled.room_at(x, y)
    if start == NO_INDEX:
        return set()
    seen = {start}
    rooms = world.rooms
    if angles is None:
        angles = np.linspace(0.0, 2 * math.pi, VISIBILITY_RAYS, endpoint=False)
    for angle in angles:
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


def view_angles(facing: float, half_fov: float, columns: int) -> np.ndarray:
    """The directions of `columns` evenly spaced columns of a planar view (as a raycaster
    casts them), `half_fov` either side of `facing` (radians)."""
    across = (np.arange(columns) + 0.5) / columns * 2 - 1
    return facing + np.arctan(across * math.tan(min(half_fov, WIDEST_HALF_FOV)))


def rank_rooms(compiled: CompiledWorld, pose: ViewPose, in_view: frozenset[int]) -> list[RoomRank]:
    """Every room, most urgent first; `in_view` are the rooms the view's columns see."""
    visible = visible_rooms(compiled, pose.x, pose.y)
    facing = math.atan2(pose.facing_y, pose.facing_x)
    here = compiled.room_at(pose.x, pose.y)
    bounds = compiled.room_bounds
    centre_x = (bounds[:, 0] + bounds[:, 2]) / 2
    centre_y = (bounds[:, 1] + bounds[:, 3]) / 2
    radius = np.hypot(bounds[:, 2] - bounds[:, 0], bounds[:, 3] - bounds[:, 1]) / 2
    dx, dy = centre_x - pose.x, centre_y - pose.y
    distance = np.maximum(np.hypot(dx, dy), MIN_DISTANCE)
    size = np.nan_to_num(radius / distance, nan=0.0, posinf=0.0)  # wall-less rooms: no size
    off_axis = np.abs((np.arctan2(dy, dx) - facing + math.pi) % (2 * math.pi) - math.pi)
    in_cone = off_axis <= pose.half_fov + np.arctan(radius / distance)
    gap_x = np.maximum(np.maximum(bounds[:, 0] - pose.x, pose.x - bounds[:, 2]), 0.0)
    gap_y = np.maximum(np.maximum(bounds[:, 1] - pose.y, pose.y - bounds[:, 3]), 0.0)
    nearest = np.nan_to_num(np.hypot(gap_x, gap_y), nan=math.inf)
    ranks = [
        RoomRank(r, r in visible, bool(in_cone[r]), float(size[r]), float(nearest[r]),
                 r == here, r in in_view)
        for r in range(len(size))
    ]  # fmt: skip
    return sorted(ranks, key=lambda k: (not k.holds_viewer, not k.in_view, not k.visible,
                                        not k.in_cone, -k.apparent_size))  # fmt: skip


def finest_level(depth: float, half_fov: float) -> int:
    """The finest mip level (0 is full size) the renderer samples on a surface `depth`
    metres ahead: one level coarser per doubling of level-0 texels per pixel from sqrt(2) on."""
    half_fov = min(half_fov, WIDEST_HALF_FOV)
    focal = (NOMINAL_WIDTH / 2) / math.tan(half_fov)
    footprint = depth * TEXELS_PER_METRE / focal
    if not math.isfinite(footprint):  # a room with no walls, nowhere: nothing fine is needed
        return NO_LEVEL
    level = 0
    while footprint >= math.sqrt(2):
        footprint /= 2
        level += 1
    return level


@dataclass(frozen=True)
class ViewSurvey:
    """What the view's columns see: the rooms their rays cross through open portals and, by
    texture, the nearest depth it is seen at."""

    rooms: frozenset[int]
    depths: dict[int, float]


def survey_view(compiled: CompiledWorld, pose: ViewPose) -> ViewSurvey:
    """Walk one ray per column (a little wider than the view, for the stream's quantised
    yaw) through open portals to the first solid wall, noting the wall parts each meets
    (the facing side's middle, and its upper and lower where the heights step) and the
    floors and ceilings of the rooms it crosses."""
    here = compiled.room_at(pose.x, pose.y)
    if here == NO_INDEX:
        return ViewSurvey(frozenset(), {})
    walls, rooms = compiled.world.walls, compiled.world.rooms
    depths: dict[int, float] = {}

    def see(texture: int, depth: float) -> None:
        if texture != NO_INDEX and depth < depths.get(texture, math.inf):
            depths[texture] = depth

    def enter(room: int, depth: float) -> None:
        see(int(rooms["floor_tex"][room]), depth)
        see(int(rooms["ceiling_tex"][room]), depth)

    enter(here, 0.0)
    seen = {here}
    facing = math.atan2(pose.facing_y, pose.facing_x)
    for angle in view_angles(facing, pose.half_fov + YAW_MARGIN, VIEW_RAYS):
        slant = math.cos(angle - facing)  # depth is distance along the view axis
        room = here
        hits, distances = compiled.walls_along_ray(pose.x, pose.y, math.cos(angle), math.sin(angle))
        for wall, distance in zip(hits.tolist(), distances.tolist(), strict=True):
            side = "front" if compiled.front[wall] == room else "back"
            other = int(compiled.back[wall] if side == "front" else compiled.front[wall])
            depth = distance * slant
            see(int(walls[f"{side}_middle"][wall]), depth)
            if other == NO_INDEX:
                break
            if rooms["ceiling"][other] < rooms["ceiling"][room]:
                see(int(walls[f"{side}_upper"][wall]), depth)
            if rooms["floor"][other] > rooms["floor"][room]:
                see(int(walls[f"{side}_lower"][wall]), depth)
            opening = min(rooms["ceiling"][other], rooms["ceiling"][room]) - max(
                rooms["floor"][other], rooms["floor"][room]
            )
            if opening <= 0:
                break
            seen.add(other)
            enter(other, depth)
            room = other
    return ViewSurvey(frozenset(seen), depths)


def schedule(
    pose: ViewPose, compiled: CompiledWorld, packed: PackedWorld, have: Iterable[str] = ()
) -> list[str]:
    """Chunk ids to send, in order, leaving out those in `have`."""
    survey = survey_view(compiled, pose)
    ranks = rank_rooms(compiled, pose, survey.rooms)
    depth_bound = math.cos(min(pose.half_fov, WIDEST_HALF_FOV))

    def seen(rank: RoomRank, texture: int) -> float:
        return survey.depths.get(texture, math.inf)

    def anywhere(rank: RoomRank, texture: int) -> float:
        return rank.nearest * depth_bound  # how deep the room can be, facing any way

    def plan(group: int, *depths: Depth) -> list[list[str]]:
        rooms = [k for k in ranks if _group(k) == group]
        return _group_plan(packed, rooms, depths, pose.half_fov)

    # The view; what is around it (turning round); then what is out of sight; then detail.
    view, around = plan(IN_VIEW, seen, anywhere), plan(AROUND, anywhere)
    hidden = plan(HIDDEN, anywhere)
    phases = ([packed.meta], view[0], around[0], view[1], hidden[0], view[2], around[1], hidden[1])
    # Derivable levels go last by this order alone, not by `have`: a client's order is the
    # full order less what it holds, so clients at one pose share one order.
    sent: set[str] = set()
    finest: dict[int, int] = {}
    result, derivable = [], []
    for chunk_id in (c for phase in phases for c in phase):
        if chunk_id in sent:
            continue
        sent.add(chunk_id)
        chunk = packed.chunks[chunk_id]
        if chunk.texture != NO_INDEX and chunk.level > finest.get(chunk.texture, NO_LEVEL):
            derivable.append(chunk_id)
            continue
        if chunk.texture != NO_INDEX:
            finest[chunk.texture] = chunk.level
        result.append(chunk_id)
    held = set(have)
    return [c for c in result + derivable if c not in held]


def _group(rank: RoomRank) -> int:
    if rank.in_view:
        return IN_VIEW
    return AROUND if rank.visible else HIDDEN


def _group_plan(
    packed: PackedWorld, ranks: list[RoomRank], depths: tuple[Depth, ...], half_fov: float
) -> list[list[str]]:
    """Phases for a group of rooms: geometry, coarse mips and exhibits room by room, then, tier
    by tier (by size), the finest level of each texture the first of `depths` needs; then
    likewise the level each next depth needs; last, tier by tier, every other level."""
    now: list[str] = []
    tiers: list[dict[int, list[str]]] = [{} for _ in range(len(depths) + 1)]
    for rank in ranks:
        now.append(packed.rooms[rank.room])
        for texture in packed.room_textures[rank.room]:
            levels = packed.texture_levels[texture]  # coarse to fine
            coarsest = packed.chunks[levels[0]].level if levels else 0
            wanted = [
                min(finest_level(depth(rank, texture), half_fov), coarsest) for depth in depths
            ]
            for chunk_id in levels:
                chunk = packed.chunks[chunk_id]
                side = max(chunk.width, chunk.height)
                if side <= COARSE_SIDE:
                    now.append(chunk_id)
                    continue
                phase = next((i for i, w in enumerate(wanted) if chunk.level == w), len(depths))
                tiers[phase].setdefault(side, []).append(chunk_id)
        now += packed.exhibits[rank.room]
    phases = [[c for side in sorted(tier) for c in tier[side]] for tier in tiers]
    return [now + phases[0], *phases[1:]]
