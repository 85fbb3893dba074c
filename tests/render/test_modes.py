"""Render modes and features: painter's reference vs front to back, interlacing, window
video, distance and light shading, mip selection, texture offsets, floor and ceiling mapping,
and no allocation per frame."""

from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest

from client.render.renderer import Camera, Renderer, render
from client.render.sprites import Sprite
from worlds.builder import RoomSpec, build_world, spawn
from worlds.compiled import compile_world

W, H = 200, 150


def frames(compiled, camera, sprites=(), **options) -> np.ndarray:
    out = np.zeros((H, W, 3), np.uint8)
    Renderer(W, H).render(compiled, camera, sprites, out=out, **options)
    return out


def some_sprites(camera: Camera) -> list[Sprite]:
    """Planes ahead of the camera, facing it, some segmented."""
    frame = (np.arange(120 * 160).reshape(120, 160) % 16).astype(np.uint8)
    sprites = []
    for i, distance in enumerate((1.5, 3.0, 6.0)):
        yaw = camera.yaw + 0.3 * (i - 1)
        x, y = camera.x + distance * math.cos(yaw), camera.y + distance * math.sin(yaw)
        sprites.append(Sprite(x, y, camera.z - 1.6, 1.0, 1.5, yaw + math.pi, frame, i % 2 == 0))
    return sprites


@pytest.mark.parametrize("name", ["stepped", "star", "lattice", "fine_lattice", "building"])
def test_painter_reference_draws_the_same_image(builder_worlds, cameras, name):
    compiled = builder_worlds[name]
    for camera in cameras(compiled, 15, seed=7):
        sprites = some_sprites(camera)
        front_to_back = frames(compiled, camera, sprites)
        painter = frames(compiled, camera, sprites, painter=True)
        assert np.array_equal(front_to_back, painter), camera


def test_painter_reference_agrees_on_freedoom(freedoom, cameras):
    compiled = freedoom("MAP01")
    for camera in cameras(compiled, 15, seed=3, eye_height=41 / 32):
        front_to_back = frames(compiled, camera)
        painter = frames(compiled, camera, painter=True)
        assert np.array_equal(front_to_back, painter), camera


def test_two_threads_draw_the_same_image_and_depth(builder_worlds, cameras):
    compiled = builder_worlds["star"]
    one, two = Renderer(W, H), Renderer(W, H, threads=2)
    for camera in cameras(compiled, 5, seed=11):
        sprites = some_sprites(camera)
        a, b = np.zeros((H, W, 3), np.uint8), np.zeros((H, W, 3), np.uint8)
        depth = one.render(compiled, camera, sprites, out=a).copy()
        assert np.array_equal(two.render(compiled, camera, sprites, out=b), depth)
        assert np.array_equal(a, b)


def test_interlaced_fields_make_the_full_frame(builder_worlds):
    compiled = builder_worlds["stepped"]
    camera = Camera(2.0, 2.0, 1.6, 0.7)
    renderer = Renderer(W, H)
    out = np.zeros((H, W, 3), np.uint8)
    renderer.render(compiled, camera, out=out, interlace_phase=0)
    full = frames(compiled, camera)
    assert np.array_equal(out[0::2], full[0::2])
    assert not out[1::2].any()  # odd rows untouched by the even field
    renderer.render(compiled, camera, out=out, interlace_phase=1)
    assert np.array_equal(out, full)


def test_window_wall_shows_its_live_source(window_world):
    camera = Camera(1.0, 3.0, 1.6, 0.0)  # facing the window wall at x = 6
    plain = frames(window_world, camera)
    live = np.full((120, 160), 15, np.uint8)  # black video
    shown = frames(window_world, camera, sources={"camera:lobby": live})
    centre = shown[H // 2, W // 2]
    assert (centre == 0).all() and not (plain[H // 2, W // 2] == 0).all()
    gradient = np.tile(np.arange(16, dtype=np.uint8).repeat(10), (120, 1))  # 0..15, left to right
    striped = frames(window_world, camera, sources={"camera:lobby": gradient})
    row = striped[H // 2, :, 0].astype(int)
    # Column 0 of the source is at the wall's left as seen from the room: luma falls rightwards.
    assert row[W // 4] > row[W // 2] > row[3 * W // 4]


def test_farther_walls_are_darker_and_use_coarser_mips():
    room = RoomSpec("long", [(0, 0), (60, 0), (60, 4), (0, 4)], light=1.0, ceiling=3.0)
    compiled = compile_world(build_world([room], [spawn(1, 2)]))
    near = frames(compiled, Camera(58.0, 2.0, 1.6, 0.0))
    far = frames(compiled, Camera(2.0, 2.0, 1.6, 0.0))
    centre = (slice(H // 2 - 2, H // 2 + 2), slice(W // 2 - 2, W // 2 + 2))
    assert far[centre].mean() < 0.6 * near[centre].mean()
    # At 58 m the 64-texel checker (8-texel squares) is far below a pixel: the coarse mip
    # is a flat average, where level 0 would alias into stripes.
    far_wall = far[H // 2 - 1 : H // 2 + 1, W // 2 - 3 : W // 2 + 3].astype(int)
    assert np.ptp(far_wall, axis=(0, 1)).max() <= 2


def test_rendering_allocates_nothing_per_frame(builder_worlds):
    compiled = builder_worlds["stepped"]
    camera = Camera(2.0, 2.0, 1.6, 0.7)
    renderer = Renderer(W, H)
    out = np.zeros((H, W, 3), np.uint8)
    sprites = some_sprites(camera)
    renderer.render(compiled, camera, sprites, out=out)
    tracemalloc.start()
    try:
        before = tracemalloc.take_snapshot()
        for _ in range(5):
            renderer.render(compiled, camera, sprites, out=out)
        grown = tracemalloc.take_snapshot().compare_to(before, "filename")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert sum(stat.size_diff for stat in grown) < 4096
    assert peak < W * H  # nothing frame-sized, not even transiently


def test_render_function_draws_into_the_callers_frame(builder_worlds):
    """The issue's interface: render(compiled_world, camera, sprites, out=frame) -> depth."""
    compiled = builder_worlds["stepped"]
    camera = Camera(2.0, 2.0, 1.6, 0.7)
    frame = np.zeros((H, W, 3), np.uint8)
    depth = render(compiled, camera, some_sprites(camera), out=frame)
    reference = Renderer(W, H)
    expected = np.zeros_like(frame)
    expected_depth = reference.render(compiled, camera, some_sprites(camera), out=expected)
    assert np.array_equal(frame, expected) and np.array_equal(depth, expected_depth)
    assert depth.shape == (W,) and np.isfinite(depth).all()  # a closed hall
    with pytest.raises(ValueError, match="out"):
        render(compiled, camera)


def test_bad_output_buffer_and_video_frames_are_refused(builder_worlds, window_world):
    renderer = Renderer(W, H)
    with pytest.raises(ValueError, match="uint8"):
        renderer.render(builder_worlds["stepped"], Camera(2, 2, 1.6, 0), out=np.zeros((H, W, 3)))
    for bad in (np.zeros((4, 4, 3), np.uint8), np.zeros((0, 160), np.uint8)):
        with pytest.raises(ValueError, match="video frames"):
            renderer.render(builder_worlds["stepped"], Camera(2, 2, 1.6, 0),
                            [Sprite(4, 2, 0, 1, 1, 0, bad)],
                            out=np.zeros((H, W, 3), np.uint8))  # fmt: skip
        with pytest.raises(ValueError, match="video frames"):
            renderer.render(window_world, Camera(1, 3, 1.6, 0), sources={"camera:lobby": bad},
                            out=np.zeros((H, W, 3), np.uint8))  # fmt: skip


def test_outside_the_world_draws_black(builder_worlds):
    out = frames(builder_worlds["stepped"], Camera(-5.0, -5.0, 1.6, 0.0))
    assert not out.any()


def coded_texture() -> np.ndarray:
    """64x64 texels whose red channel names the texel column and green the texel row."""
    rows, columns = np.mgrid[:64, :64]
    return np.stack([columns * 4, rows * 4, np.zeros_like(rows)], axis=-1).astype(np.uint8)


def offset_wall_frames(xoff: float, yoff: float) -> tuple[np.ndarray, np.ndarray]:
    """The far wall of a box seen square-on from 2.5 m, plain and with the given offsets on
    its front side."""
    room = RoomSpec("box", [(0, 0), (5, 0), (5, 8), (0, 8)], light=1.0, ceiling=3.0)
    world = build_world([room], [spawn(2.5, 2.0)])
    a, b = world.wall_points()
    far = int(np.argmin(np.hypot(*((a + b) / 2 - (5.0, 4.0)).T)))  # the wall x = 5
    camera = Camera(2.5, 4.0, 1.5, 0.0)
    plain = frames(compile_world(world, {"wall": coded_texture()}), camera)
    world.walls["front_xoff"][far] = xoff
    world.walls["front_yoff"][far] = yoff
    return plain, frames(compile_world(world, {"wall": coded_texture()}), camera)


def matching(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.mean(a == b))


@pytest.mark.parametrize("axis", ["x", "y"])
def test_texture_offsets_slide_the_wall_texture(axis):
    """Doom's convention: an offset of d metres shows, at each pixel, the texel the plain wall
    shows d metres further right (x) or further down (y). Square-on at 2.5 m with a 90 degree
    view, a metre is W / 2 / 2.5 = 40 pixels, so 0.375 m (12 texels) is 15 pixels."""
    shift = 15
    xoff, yoff = (0.375, 0.0) if axis == "x" else (0.0, 0.375)
    plain, offset = offset_wall_frames(xoff, yoff)
    wall_rows = slice(H // 2 - 25, H // 2 + 25)  # the wall, 1.5 m above and below the eye
    if axis == "x":
        red_plain, red_offset = plain[wall_rows, :, 0], offset[wall_rows, :, 0]
        assert matching(red_offset[:, :-shift], red_plain[:, shift:]) > 0.97
        assert matching(red_offset, red_plain) < 0.2
    else:
        green_plain, green_offset = plain[wall_rows, :, 1], offset[wall_rows, :, 1]
        assert matching(green_offset[:-shift], green_plain[shift:]) > 0.97
        assert matching(green_offset, green_plain) < 0.2


def test_room_light_level_scales_the_whole_view():
    def view(light: float) -> np.ndarray:
        room = RoomSpec("room", [(0, 0), (8, 0), (8, 6), (0, 6)], light=light)
        return frames(compile_world(build_world([room], [spawn(1, 3)])), Camera(1, 3, 1.6, 0.3))

    bright, dim = view(1.0).astype(float), view(0.5).astype(float)
    # Shading has 32 levels, so half the light is half the brightness to within a level.
    assert abs(dim.sum() / bright.sum() - 0.5) < 1.0 / 31
    assert (dim <= bright).all()


def test_far_floor_rows_use_coarser_mips():
    """Looking down a long room: a floor row 46 to 64 m away sees the floor's 64-texel
    checker (8-texel squares) at over 11 texels a pixel, where the nearest mip is a flat
    average; near rows still show the checker. Each row is one distance, so one shade."""
    room = RoomSpec("hall", [(0, 0), (80, 0), (80, 40), (0, 40)], light=1.0, ceiling=3.0)
    out = frames(compile_world(build_world([room], [spawn(1, 20)])), Camera(1.0, 20.0, 1.6, 0.0))
    columns = slice(W // 2 - 5, W // 2 + 5)
    # Row y shows the floor at 1.6 * focal / (y + 0.5 - H / 2) metres (focal = W / 2).
    far_rows = [y for y in range(H // 2, H) if 45 < 1.6 * W / 2 / (y + 0.5 - H / 2) < 65]
    near_rows = range(H - 20, H)
    for y in near_rows:
        assert np.ptp(out[y, columns].astype(int), axis=0).max() > 20
    for y in far_rows:
        assert np.ptp(out[y, columns].astype(int), axis=0).max() <= 2
    assert far_rows


def circular_error(a: np.ndarray, b: np.ndarray, period: int) -> np.ndarray:
    d = np.abs(a - b) % period
    return np.minimum(d, period - d)


@pytest.mark.parametrize(("floor", "ceiling"), [(0.0, 3.0), (0.7, 2.9)])
def test_floor_and_ceiling_pixels_show_the_texel_their_ray_meets(floor, ceiling):
    """Flats are laid on the world grid, one texel per 1/32 m. A pixel's ray through the pinhole
    meets the floor (or ceiling) at a world point; decoding the coded texture (with a white
    texture's image to undo the shading) must give that point's texel."""
    room = RoomSpec("hall", [(0, 0), (20, 0), (20, 20), (0, 20)], floor=floor, ceiling=ceiling,
                    light=1.0, floor_tex="flat", ceiling_tex="flat")  # fmt: skip
    world = build_world([room], [spawn(10, 10)])
    camera = Camera(9.3, 10.6, floor + 1.6, 0.4)
    coded = frames(compile_world(world, {"flat": coded_texture()}), camera).astype(float)
    white = frames(compile_world(world, {"flat": np.full((64, 64, 3), 255, np.uint8)}), camera)
    focal = W / 2
    columns = np.arange(W // 4, 3 * W // 4)
    k = (W / 2 - (columns + 0.5)) / focal
    forward = np.array([math.cos(camera.yaw), math.sin(camera.yaw)])
    left = np.array([-forward[1], forward[0]])
    for rows, height in ((np.arange(H - 10, H), floor), (np.arange(10), ceiling)):
        depth = (camera.z - height) * focal / (rows + 0.5 - H / 2)  # perpendicular metres
        x = camera.x + depth[:, None] * (forward[0] + k[None, :] * left[0])
        y = camera.y + depth[:, None] * (forward[1] + k[None, :] * left[1])
        scale = 255 / white[rows][:, columns].astype(float) / 4  # undo shading, then R = 4u
        u = coded[rows][:, columns, 0] * scale[..., 0]
        v = coded[rows][:, columns, 1] * scale[..., 1]
        error = np.maximum(circular_error(u, np.floor(x * 32) % 64, 64),
                           circular_error(v, np.floor(y * 32) % 64, 64))  # fmt: skip
        assert np.mean(error <= 0.6) > 0.95 and error.max() <= 1.6, (height, error.max())
