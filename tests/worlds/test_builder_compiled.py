"""The builder joins rooms into portals; the compiled world answers point and ray queries."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from worlds.builder import RoomSpec, build_world, spawn
from worlds.compiled import compile_world, mip_chain
from worlds.model import NO_INDEX


def grid_world(columns: int, rows: int, size: float = 3.0):
    rooms = [
        RoomSpec(f"r{i}_{j}", [(i * size, j * size), ((i + 1) * size, j * size),
                               ((i + 1) * size, (j + 1) * size), (i * size, (j + 1) * size)])
        for i in range(columns)
        for j in range(rows)
    ]  # fmt: skip
    return build_world(rooms, [spawn(size / 2, size / 2)])


def test_shared_edges_become_portals_facing_their_rooms():
    hall = RoomSpec("hall", [(0, 0), (4, 0), (4, 4), (0, 4)])
    closet = RoomSpec("closet", [(4, 1), (6, 1), (6, 3), (4, 3)])
    world = build_world([hall, closet])
    a, b = world.wall_points()
    portals = np.flatnonzero(world.walls["back"] != NO_INDEX)
    assert len(portals) == 1
    # The hall's east edge is split where the closet meets it: 3 pieces, one of them a portal.
    east = np.flatnonzero((a[:, 0] == 4) & (b[:, 0] == 4))
    assert len(east) == 3  # the hall side, split in three where the closet meets it
    # Every wall's front room lies on its right: probe a point just right of each midpoint.
    compiled = compile_world(world)
    direction = b - a
    right = np.column_stack([direction[:, 1], -direction[:, 0]])
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    probes = (a + b) / 2 + 0.01 * right
    for wall, (x, y) in enumerate(probes):
        assert compiled.room_at(x, y) == world.walls["front"][wall]


@settings(max_examples=50, deadline=None)
@given(
    st.integers(1, 8),
    st.integers(1, 8),
    st.floats(0.01, 0.99),
    st.floats(0.01, 0.99),
)
def test_room_at_matches_the_grid_cell(columns, rows, fx, fy):
    world = grid_world(columns, rows)
    compiled = compile_world(world)
    for i in range(columns):
        for j in range(rows):
            room = compiled.room_at((i + fx) * 3.0, (j + fy) * 3.0)
            assert world.room_names[room] == f"r{i}_{j}"
    assert compiled.room_at(-1.0, 1.0) == NO_INDEX
    assert compiled.room_at(columns * 3.0 + 1, 1.0) == NO_INDEX


@settings(max_examples=50, deadline=None)
@given(st.floats(0.1, 2.9), st.floats(0.1, 2.9), st.floats(-np.pi, np.pi))
def test_ray_hits_agree_with_brute_force(x, y, angle):
    compiled = compile_world(grid_world(6, 5))
    dx, dy = np.cos(angle), np.sin(angle)
    ids, distances = compiled.walls_along_ray(x, y, dx, dy, 40.0)
    # Brute force over every wall.
    ex, ey = compiled.x1 - compiled.x0, compiled.y1 - compiled.y0
    denom = dx * ey - dy * ex
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # near-parallel walls
        qx, qy = compiled.x0 - x, compiled.y0 - y
        t = (qx * ey - qy * ex) / denom
        u = (qx * dy - qy * dx) / denom
    hit = (denom != 0) & (u >= 0) & (u <= 1) & (t >= 0) & (t <= 40.0)
    expected = np.flatnonzero(hit)
    assert set(ids.tolist()) == set(expected.tolist())
    assert np.all(np.diff(distances) >= 0)
    np.testing.assert_allclose(np.sort(t[hit]), distances)


def test_adjacency_lists_each_portal_both_ways():
    world = grid_world(3, 2)
    compiled = compile_world(world)
    portal_count = int((world.walls["back"] != NO_INDEX).sum())
    assert len(compiled.adjacency_room) == 2 * portal_count
    for room in range(len(world.rooms)):
        neighbours, walls = compiled.neighbours(room)
        for other, wall in zip(neighbours, walls, strict=True):
            assert {world.walls["front"][wall], world.walls["back"][wall]} == {room, other}


def test_mip_chain_halves_to_one_texel():
    image = np.random.default_rng(1).integers(0, 255, (48, 100, 3), dtype=np.uint8)
    chain = mip_chain(image)
    assert chain[0].shape == (64, 128, 3)
    assert [level.shape[:2] for level in chain[1:]] == [
        (32, 64),
        (16, 32),
        (8, 16),
        (4, 8),
        (2, 4),
        (1, 2),
    ]
