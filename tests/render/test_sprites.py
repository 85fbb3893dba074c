"""Participant planes: where they appear, what hides them, cut-outs, backs, the cylinder.

Expected screen positions come from the pinhole model written out here (column of a point at
lateral offset l and depth d: W/2 - focal * l / d), not from the renderer's kernels.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from client.render.renderer import Camera, Renderer
from client.render.sprites import (
    Sprite,
    cylinder_facets,
    cylinder_sprites,
    default_bitmap,
    exhibit_sprites,
)
from worlds.builder import RoomSpec, build_world, cylinder, exhibit, spawn
from worlds.compiled import compile_world
from worlds.model import Texture

W, H = 320, 240
FOCAL = W / 2  # 90 degree field of view
HORIZON = H / 2
EYE = 1.6
HALL_CAMERA = Camera(2.0, 5.0, EYE, 0.0)
BLACK_FRAME = np.full((120, 160), 15, np.uint8)  # value 15 shows as luma 0


def hall(holes=(), rooms=()):
    main = RoomSpec("hall", [(0, 0), (20, 0), (20, 10), (0, 10)], holes, ceiling=3.0)
    return compile_world(build_world([main, *rooms], [spawn(2, 5)]))


def draw(compiled, sprites, camera: Camera = HALL_CAMERA) -> np.ndarray:
    frame = np.zeros((H, W, 3), np.uint8)
    Renderer(W, H).render(compiled, camera, sprites, out=frame)
    return frame


def black(frame: np.ndarray) -> np.ndarray:
    return (frame == 0).all(axis=2)


def facing_camera(x=10.0, y=5.0, frame=BLACK_FRAME, segmented=False, z=0.0) -> Sprite:
    return Sprite(x, y, z, 2.0, 1.5, math.pi, frame, segmented)


def expected_columns(lateral_left: float, lateral_right: float, depth: float) -> range:
    left = W / 2 - FOCAL * lateral_left / depth
    right = W / 2 - FOCAL * lateral_right / depth
    return range(math.ceil(left - 0.5), math.ceil(right - 0.5))


def expected_rows(z_top: float, z_bottom: float, depth: float) -> range:
    top = HORIZON - (z_top - EYE) * FOCAL / depth
    bottom = HORIZON - (z_bottom - EYE) * FOCAL / depth
    return range(math.ceil(top - 0.5), math.ceil(bottom - 0.5))


def test_plane_appears_where_its_pose_projects():
    mask = black(draw(hall(), [facing_camera()]))
    columns = np.flatnonzero(mask.any(axis=0))
    rows = np.flatnonzero(mask.any(axis=1))
    assert list(columns) == list(expected_columns(1.0, -1.0, 8.0))
    assert list(rows) == list(expected_rows(1.5, 0.0, 8.0))


def test_plane_moves_with_its_pose():
    mask = black(draw(hall(), [facing_camera(x=14.0, y=6.0)]))
    assert list(np.flatnonzero(mask.any(axis=0))) == list(expected_columns(2.0, 0.0, 12.0))


def test_plane_behind_a_pillar_is_hidden():
    pillar = [[(5, 4), (6, 4), (6, 6), (5, 6)]]
    assert not black(draw(hall(pillar), [facing_camera()])).any()


def test_pillar_hides_only_the_columns_it_covers():
    pillar = [[(5, 5.2), (6, 5.2), (6, 6), (5, 6)]]
    mask = black(draw(hall(pillar), [facing_camera()]))
    columns = set(np.flatnonzero(mask.any(axis=0)))
    sprite = set(expected_columns(1.0, -1.0, 8.0))
    # The silhouette runs from the near left corner (5, 6) to the far right one (6, 5.2).
    hidden = set(expected_columns(1.0 / 3.0, 0.2 / 4.0, 1.0)) & sprite
    assert hidden and columns == sprite - hidden


def test_plane_seen_through_a_window_portal_is_clipped_to_the_opening():
    """A thin room with a raised floor and lowered ceiling between the camera's hall and the
    sprite's room: only the rows inside both ends of the opening show the sprite."""
    main = RoomSpec("near", [(0, 0), (12, 0), (12, 10), (0, 10)], ceiling=3.0)
    window = RoomSpec("window", [(12, 0), (13, 0), (13, 10), (12, 10)], floor=1.0, ceiling=2.0)
    far = RoomSpec("far", [(13, 0), (20, 0), (20, 10), (13, 10)], ceiling=3.0)
    compiled = compile_world(build_world([main, window, far], [spawn(2, 5)]))
    sprite = Sprite(16.0, 5.0, 0.0, 2.0, 3.0, math.pi, BLACK_FRAME)
    mask = black(draw(compiled, [sprite]))
    near_top, near_bottom = expected_rows(2.0, 1.0, 10.0)[0], expected_rows(2.0, 1.0, 10.0)[-1]
    far_top, far_bottom = expected_rows(2.0, 1.0, 11.0)[0], expected_rows(2.0, 1.0, 11.0)[-1]
    rows = np.flatnonzero(mask[:, W // 2])
    assert list(rows) == list(range(max(near_top, far_top), min(near_bottom, far_bottom) + 1))


def test_segmented_value_zero_is_transparent_and_otherwise_white():
    frame = BLACK_FRAME.copy()
    frame[:, :80] = 0  # the left half of the picture
    cut = black(draw(hall(), [facing_camera(frame=frame, segmented=True)]))
    columns = list(expected_columns(1.0, -1.0, 8.0))
    half = len(columns) // 2
    assert set(np.flatnonzero(cut.any(axis=0))) == set(columns[half:])
    solid = draw(hall(), [facing_camera(frame=frame, segmented=False)])
    left = solid[expected_rows(1.5, 0.0, 8.0)[5], columns[2]]
    assert left[0] == left[1] == left[2] and left[0] > 150  # white, dimmed by distance


def test_lurker_shows_the_default_bitmap():
    compiled = hall()
    lurker = draw(compiled, [facing_camera(frame=None)])
    explicit = draw(compiled, [facing_camera(frame=default_bitmap(), segmented=True)])
    assert np.array_equal(lurker, explicit)
    assert not np.array_equal(lurker, draw(compiled, []))


def test_back_shows_the_default_bitmap_mirrored():
    compiled = hall()
    back = draw(compiled, [Sprite(10.0, 5.0, 0.0, 2.0, 1.5, 0.0, BLACK_FRAME, False)])
    bitmap = default_bitmap()
    mirrored = draw(compiled, [facing_camera(frame=bitmap[:, ::-1].copy(), segmented=True)])
    unmirrored = draw(compiled, [facing_camera(frame=bitmap, segmented=True)])
    area = black(draw(compiled, [facing_camera()])).sum()

    def differing(a, b):
        return (a != b).any(axis=2).sum()

    # The plane is met from its other end, so texel rounding may differ on a few pixels.
    assert differing(back, mirrored) <= 0.02 * area < differing(back, unmirrored)
    assert not black(back).any()  # the video is not shown from behind


def test_nearer_plane_covers_farther_one():
    white = np.ones((120, 160), np.uint8)
    mask = black(draw(hall(), [facing_camera(x=12.0, frame=white), facing_camera(x=10.0)]))
    assert mask.sum() > 0
    mask = black(draw(hall(), [facing_camera(x=12.0), facing_camera(x=10.0, frame=white)]))
    assert mask.sum() == 0


def test_cylinder_facets_close_a_regular_polygon_facing_out():
    world = build_world(
        [RoomSpec("hall", [(0, 0), (20, 0), (20, 10), (0, 10)])],
        [spawn(2, 5), cylinder(10, 5, facets=6, radius=1.5, speed=0.4)],
    )
    poses = cylinder_facets(world, 1, time=2.0)
    assert len(poses) == 6
    for i, pose in enumerate(poses):
        assert math.hypot(pose.x - 10, pose.y - 5) == pytest.approx(1.5)
        assert math.atan2(pose.y - 5, pose.x - 10) == pytest.approx(
            math.remainder(pose.yaw, 2 * math.pi)
        )
        assert pose.yaw == pytest.approx(0.8 + i * math.pi / 3)  # spin = speed * time
    sprites = cylinder_sprites(world, 1, 2.0, [BLACK_FRAME] * 6)
    for a, b in zip(sprites, sprites[1:] + sprites[:1], strict=True):
        # going round counter-clockwise, each facet's last column meets the next one's first
        assert np.allclose(a.edge_points()[1], b.edge_points()[0])


def test_participants_ride_the_cylinder_one_facet_each():
    world = build_world(
        [RoomSpec("hall", [(0, 0), (20, 0), (20, 10), (0, 10)])],
        [spawn(2, 5), cylinder(10, 5, facets=8, radius=1.0, speed=0.5)],
    )
    riders = cylinder_sprites(world, 1, 0.0, [BLACK_FRAME, None, BLACK_FRAME])
    assert len(riders) == 3
    assert riders[1].frame is None
    frame = draw(compile_world(world), riders, Camera(2.0, 5.0, EYE, 0.0))
    # facet 4 (yaw pi) faces the camera and carries no one: nothing black in the middle
    assert not black(frame)[:, W // 2 - 2 : W // 2 + 2].any()
    seen = draw(compile_world(world), riders, Camera(18.0, 5.0, EYE, math.pi))
    assert black(seen)[:, W // 2].any()  # facet 0 (yaw 0) faces this camera: a participant


def test_exhibit_is_a_plane_showing_its_image():
    """An exhibit thing 8 m ahead, facing the camera, 2 m wide and 1 m tall from 1 m up: its
    pure red image covers exactly the rectangle its pose projects to."""
    world = build_world(
        [RoomSpec("hall", [(0, 0), (20, 0), (20, 10), (0, 10)])],
        [spawn(2, 5), exhibit(10, 5, math.pi, "poster", width=2.0, height=1.0, z=1.0)],
        textures=[Texture("poster", "textures/poster.png")],
    )
    red = np.zeros((32, 32, 3), np.uint8)
    red[..., 0] = 255
    compiled = compile_world(world, {"poster": red})
    sprites = exhibit_sprites(world, np.zeros(len(world.things)))
    frame = draw(compiled, sprites)
    shown = (frame[..., 0] > 0) & (frame[..., 1] == 0) & (frame[..., 2] == 0)
    assert list(np.flatnonzero(shown.any(axis=0))) == list(expected_columns(1.0, -1.0, 8.0))
    assert list(np.flatnonzero(shown.any(axis=1))) == list(expected_rows(2.0, 1.0, 8.0))


def columns_meeting(camera: Camera, plane: Sprite) -> tuple[set[int], set[int]]:
    """Columns whose ray meets the plane in front of the eye, by the pinhole model, and the
    columns too close to call (the ray passes within a hair of a plane end or the near
    limit)."""
    (ax, ay), (bx, by) = plane.edge_points()
    fx, fy = math.cos(camera.yaw), math.sin(camera.yaw)
    hit, unsure = set(), set()
    for c in range(W):
        k = (W / 2 - c - 0.5) / FOCAL
        d = np.array([fx - k * fy, fy + k * fx])
        # camera + t d = a + u (b - a), solved as a 2x2 system
        t, u = np.linalg.solve(np.column_stack([d, [ax - bx, ay - by]]),
                               [ax - camera.x, ay - camera.y])  # fmt: skip
        if min(abs(u), abs(1 - u)) < 1e-6 or abs(t - 0.05) < 1e-3:
            unsure.add(c)
        elif t > 0.05 and 0 <= u < 1:
            hit.add(c)
    return hit, unsure


@settings(max_examples=60, deadline=None)
@given(cx=st.floats(1, 19), cy=st.floats(1, 9), yaw=st.floats(-math.pi, math.pi),
       px=st.floats(1, 19), py=st.floats(1, 9), width=st.floats(0.3, 3.0),
       turn=st.floats(-1.3, 1.3))  # fmt: skip
@example(cx=5.0, cy=5.0, yaw=0.0, px=5.5, py=5.8, width=3.0, turn=0.56)  # passes beside the eye
def test_plane_shows_in_exactly_the_columns_its_pose_meets(cx, cy, yaw, px, py, width, turn):
    """Anywhere in the view, half behind the eye or off screen: per-frame column culling
    must keep every column the plane's pose says it covers."""
    camera = Camera(cx, cy, EYE, yaw)
    assume(math.hypot(px - cx, py - cy) > 0.3)
    facing = math.atan2(cy - py, cx - px) + turn  # its front towards the eye
    plane = Sprite(px, py, 0.5, width, 2.0, facing, BLACK_FRAME)  # spans the eye's height
    ends = plane.edge_points()
    assume(all(0.1 < x < 19.9 and 0.1 < y < 9.9 for x, y in ends))
    shown = set(np.flatnonzero(black(draw(hall(), [plane], camera)).any(axis=0)))
    hit, unsure = columns_meeting(camera, plane)
    assert shown - unsure == hit - unsure
