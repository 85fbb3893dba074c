"""The scheduler alone: a pure function of pose, world and cache.

The gallery (see conftest) is drawn so that visibility is known by construction: from the
spawn (9, 2) facing north, hub, east and north are in sight; bend, hidden_a and hidden_b are
not, though hidden_b looks bigger (r/d) than north.
"""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from client.render.kernels import mip_level
from client.render.renderer import TEXELS_PER_METRE
from scene_server.schedule import COARSE_SIDE, ViewPose, schedule, visible_rooms
from worlds.builder import RoomSpec, WallOverride, build_world
from worlds.chunks import ROOM, TEXTURE_MIP, WORLD, PackedWorld, pack_world
from worlds.compiled import CompiledWorld, compile_world
from worlds.model import World

VISIBLE = {"hub", "east", "north"}
HIDDEN = {"bend", "hidden_a", "hidden_b"}
SPAWN = ViewPose(9.0, 2.0, 0.0, 1.0)


def _noise_textured(world: World, seed: int, side: int = 64) -> tuple[CompiledWorld, PackedWorld]:
    """The world compiled with random square textures, and packed into chunks."""
    rng = np.random.default_rng(seed)
    images = {n: rng.integers(0, 256, (side, side, 3), np.uint8) for n in world.texture_names}
    compiled = compile_world(world, images)
    return compiled, pack_world(compiled)


def _derivable(packed: PackedWorld, order: list[str]) -> list[str]:
    """Mip levels that arrive after a finer level of their texture: a client builds those
    from the finer one itself."""
    finest: dict[int, int] = {}
    late = []
    for chunk in (packed.chunks[c] for c in order):
        if chunk.kind != TEXTURE_MIP:
            continue
        if chunk.level > finest.get(chunk.texture, 99):
            late.append(chunk.id)
        finest[chunk.texture] = min(chunk.level, finest.get(chunk.texture, 99))
    return late


def _needed(packed: PackedWorld, texture: int, level: int) -> list[str]:
    """What a client needs to draw `texture` at `level` and coarser: the coarse previews, and
    that level (it reduces the others from it)."""
    return [c for c in packed.texture_levels[texture]
            if packed.chunks[c].level == level
            or max(packed.chunks[c].width, packed.chunks[c].height) <= COARSE_SIDE]  # fmt: skip


def _rooms_in_order(packed, world, order):
    return [world.room_names[packed.chunks[c].room] for c in order if packed.chunks[c].kind == ROOM]


def test_spawn_room_then_visible_rooms_then_hidden_ones(gallery):
    compiled = compile_world(gallery)
    packed = pack_world(compiled)
    order = schedule(SPAWN, compiled, packed)
    assert packed.chunks[order[0]].kind == WORLD
    rooms = _rooms_in_order(packed, gallery, order)
    assert rooms[0] == "hub"
    assert set(rooms[:3]) == VISIBLE
    assert set(rooms[3:]) == HIDDEN
    assert sorted(order) == sorted(packed.chunks)  # everything, once


def test_visibility_follows_line_of_sight(gallery):
    compiled = compile_world(gallery)
    names = {gallery.room_names[r] for r in visible_rooms(compiled, SPAWN.x, SPAWN.y)}
    assert names == VISIBLE
    # Standing in the bend, the corridor, the bend and both big rooms are in sight.
    names = {gallery.room_names[r] for r in visible_rooms(compiled, 10.0, 17.5)}
    assert {"bend", "hidden_a", "hidden_b", "north"} <= names
    assert "east" not in names


def test_rooms_in_the_view_cone_come_before_those_behind():
    # Three equal rooms in a row; from the middle one, facing +x, east is ahead, west behind.
    rooms = [RoomSpec(n, [(x, 0), (x + 4, 0), (x + 4, 4), (x, 4)]) for n, x in
             (("west", 0), ("middle", 4), ("east", 8))]  # fmt: skip
    world = build_world(rooms)
    compiled = compile_world(world)
    packed = pack_world(compiled)
    for facing, expected in ((1.0, ["middle", "east", "west"]), (-1.0, ["middle", "west", "east"])):
        order = schedule(ViewPose(6.0, 2.0, facing, 0.0), compiled, packed)
        assert _rooms_in_order(packed, world, order) == expected


def test_coarse_mips_of_the_visible_rooms_before_any_fine_mip(gallery):
    compiled = compile_world(gallery)
    packed = pack_world(compiled)
    order = schedule(SPAWN, compiled, packed)
    sides = [
        max(packed.chunks[c].width, packed.chunks[c].height)
        for c in order
        if packed.chunks[c].kind == TEXTURE_MIP
    ]
    first_fine = next(i for i, side in enumerate(sides) if side > COARSE_SIDE)
    assert all(side <= COARSE_SIDE for side in sides[:first_fine])
    # Per texture, levels arrive coarse to fine; those arriving after a finer one (derivable
    # from it) come last of all, after every level that is not.
    late = _derivable(packed, order)
    assert late, "the gallery's textures are seen near, so some levels are derivable"
    assert order[len(order) - len(late) :] == late
    for levels in packed.texture_levels:
        positions = [order.index(c) for c in levels if c not in late]
        assert positions == sorted(positions)


@settings(max_examples=40, deadline=None)
@given(st.data())
def test_never_sends_what_the_client_has(gallery, data):
    compiled = compile_world(gallery)
    packed = pack_world(compiled)
    ids = sorted(packed.chunks)
    have = set(data.draw(st.lists(st.sampled_from(ids), unique=True)))
    x = data.draw(st.floats(0.5, 9.5))
    y = data.draw(st.floats(0.5, 9.5))
    angle = data.draw(st.floats(0, 2 * math.pi))
    pose = ViewPose(x, y, math.cos(angle), math.sin(angle))
    full = schedule(pose, compiled, packed)
    partial = schedule(pose, compiled, packed, have)
    assert partial == [c for c in full if c not in have]
    assert schedule(pose, compiled, packed, have) == partial  # pure: same inputs, same list


def test_pose_outside_every_room_still_gets_the_whole_world(gallery):
    compiled = compile_world(gallery)
    packed = pack_world(compiled)
    order = schedule(ViewPose(-50.0, -50.0), compiled, packed)
    assert sorted(order) == sorted(packed.chunks)
    assert np.isfinite(compiled.room_bounds).all()


def test_the_detail_the_view_needs_comes_before_detail_it_cannot_show():
    # A corridor 52 m long from the viewer's room to a far room with textures of its own.
    far = {"wall_tex": "far_wall", "floor_tex": "far_floor", "ceiling_tex": "far_ceiling"}
    world = build_world([
        RoomSpec("near", [(0, 0), (8, 0), (8, 8), (0, 8)]),
        RoomSpec("hall", [(8, 3), (60, 3), (60, 5), (8, 5)]),
        RoomSpec("far", [(60, 0), (70, 0), (70, 8), (60, 8)], **far),
    ])  # fmt: skip
    compiled, packed = _noise_textured(world, seed=4, side=256)
    order = schedule(ViewPose(4.0, 4.0, 1.0, 0.0, math.radians(45)), compiled, packed)
    # What the renderer (client.render) samples: level-0 texels per pixel = depth * density /
    # focal length, one level per doubling from sqrt(2). The far room is 56 m off.
    focal = (640 / 2) / math.tan(math.radians(45))
    far_level = mip_level(0, 9, 56.0 * TEXELS_PER_METRE / focal)
    assert far_level == 2
    far_textures = {world.texture_index(n) for n in far.values()}
    late = set(_derivable(packed, order))
    needed, detail = [], []
    for cid in order:
        chunk = packed.chunks[cid]
        if chunk.kind == TEXTURE_MIP and cid not in late:
            too_fine = chunk.texture in far_textures and chunk.level < far_level
            (detail if too_fine else needed).append(order.index(cid))
    assert len(detail) == 2 * len(far_textures)  # levels 0 and 1 of each far texture
    assert max(needed) < min(detail)
    # The far floor and ceiling (56 m) want level 2: level 3, between it and the previews, is
    # skipped, and comes after everything that is not derivable.
    for name in ("far_floor", "far_ceiling"):
        levels = packed.texture_levels[world.texture_index(name)]
        skipped = next(c for c in levels if packed.chunks[c].level == far_level + 1)
        assert max(packed.chunks[skipped].width, packed.chunks[skipped].height) > COARSE_SIDE
        assert skipped in late


def test_the_view_ahead_is_complete_before_the_rooms_behind_begin():
    # Three rooms in a row, each with textures of its own; from the middle, facing +x.
    rooms = [RoomSpec(n, [(x, 0), (x + 4, 0), (x + 4, 4), (x, 4)], wall_tex=f"{n}_wall",
                      floor_tex=f"{n}_floor", ceiling_tex=f"{n}_ceiling")
             for n, x in (("west", 0), ("middle", 4), ("east", 8))]  # fmt: skip
    world = build_world(rooms)
    compiled, packed = _noise_textured(world, seed=5)
    order = schedule(ViewPose(6.0, 2.0, 1.0, 0.0), compiled, packed)
    west, east = world.room_names.index("west"), world.room_names.index("east")
    # East is 2 m off, so its textures show at full size; none of west's comes first.
    ahead = [order.index(c) for t in packed.room_textures[east] for c in _needed(packed, t, 0)]
    assert max(ahead) < order.index(packed.rooms[west])


def test_detail_behind_the_viewer_waits_for_the_view_ahead():
    # From the middle of "here" facing +x: "ahead" through the portal; the wall at the
    # viewer's back has a texture of its own, seen only after turning round.
    rooms = [RoomSpec("here", [(4, 0), (8, 0), (8, 4), (4, 4)]),
             RoomSpec("ahead", [(8, 0), (12, 0), (12, 4), (8, 4)], wall_tex="ahead_wall",
                      floor_tex="ahead_floor", ceiling_tex="ahead_ceiling")]  # fmt: skip
    world = build_world(rooms, overrides=[WallOverride((4.0, 2.0), texture="behind")])
    compiled, packed = _noise_textured(world, seed=7)
    order = schedule(ViewPose(6.0, 2.0, 1.0, 0.0), compiled, packed)
    ahead = world.room_names.index("ahead")
    view = [order.index(c) for t in packed.room_textures[ahead] for c in _needed(packed, t, 0)]
    behind = [order.index(c) for c in packed.texture_levels[world.texture_index("behind")]
              if max(packed.chunks[c].width, packed.chunks[c].height) > COARSE_SIDE]  # fmt: skip
    assert behind and max(view) < min(behind)
