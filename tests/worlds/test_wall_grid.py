"""The wall grid (blockmap) lists, per cell, exactly the walls whose segment touches it, walked
along each wall rather than scanned over its bounding box, and stays bounded in size for a
world that spans the whole legal coordinate range."""

from __future__ import annotations

import math
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from worlds import samples
from worlds.builder import RoomSpec, build_world, spawn
from worlds.compiled import MAX_GRID_CELLS, MAX_GRID_STEPS, Blockmap, build_blockmap, compile_world
from worlds.model import NO_INDEX, World
from worlds.usd_store import load_world
from worlds.validate import SAFE_COORDINATE, has_errors, validate

FREEDOOM2 = Path("/usr/share/games/doom/freedoom2.wad")
EDGE = SAFE_COORDINATE


def _columns(world: World) -> tuple[np.ndarray, ...]:
    a, b = world.wall_points()
    return tuple(np.ascontiguousarray(c) for c in (a[:, 0], a[:, 1], b[:, 0], b[:, 1]))


def _cells_of_wall(grid: Blockmap, wall: int) -> set[tuple[int, int]]:
    cells = np.repeat(np.arange(grid.nx * grid.ny), np.diff(grid.cell_start))
    listed = cells[grid.cell_walls == wall]
    return {(int(c % grid.nx), int(c // grid.nx)) for c in listed}


def _square(grid: Blockmap, cx: int, cy: int) -> shapely.Polygon:
    x, y = grid.origin_x + cx * grid.cell, grid.origin_y + cy * grid.cell
    return shapely.box(x, y, x + grid.cell, y + grid.cell)


coordinate = st.one_of(
    st.floats(-60.0, 60.0, allow_nan=False), st.integers(-60, 60).map(float)
)  # whole metres put endpoints and axis-parallel walls on round numbers
segment = st.tuples(coordinate, coordinate, coordinate, coordinate)


@settings(max_examples=300, deadline=None)
@given(
    st.lists(segment, min_size=1, max_size=6),
    st.one_of(st.none(), st.floats(0.3, 20.0)),
)
def test_a_wall_is_listed_in_every_cell_it_passes_through_and_no_farther(segments, cell):
    x0, y0, x1, y1 = (np.array(c, float) for c in zip(*segments, strict=True))
    grid = build_blockmap(x0, y0, x1, y1, cell)
    for wall, (ax, ay, bx, by) in enumerate(segments):
        listed = _cells_of_wall(grid, wall)
        steps = int(math.hypot(bx - ax, by - ay) / grid.cell * 64) + 2
        t = np.linspace(0.0, 1.0, steps)
        sx = ((ax + t * (bx - ax) - grid.origin_x) // grid.cell).astype(int)
        sy = ((ay + t * (by - ay) - grid.origin_y) // grid.cell).astype(int)
        assert set(zip(sx.tolist(), sy.tolist(), strict=True)) <= listed
        line = shapely.LineString([(ax, ay), (bx, by)]) if (ax, ay) != (bx, by) else None
        point = shapely.Point(ax, ay)
        for cx, cy in listed:
            # Closed squares the segment touches; a millionth of a cell covers rounding.
            assert _square(grid, cx, cy).distance(line or point) <= 1e-6 * grid.cell


def _real_worlds() -> dict[str, World]:
    worlds = {name: load_world(samples.path(name)) for name in samples.list_samples()}
    if FREEDOOM2.is_file():
        from worlds.doom import import_map
        from worlds.wad import read_wad

        wad = read_wad(FREEDOOM2)
        worlds.update({name: import_map(wad, name).world for name in ("MAP01", "MAP12")})
    return worlds


@pytest.mark.parametrize("name", ["dungeon", "mall", "museum", "office", "MAP01", "MAP12"])
def test_real_worlds_list_exactly_the_cells_their_walls_touch(name):
    worlds = _real_worlds()
    if name not in worlds:
        pytest.skip(f"{FREEDOOM2} not installed (Debian package freedoom)")
    x0, y0, x1, y1 = _columns(worlds[name])
    grid = build_blockmap(x0, y0, x1, y1)
    cells = np.repeat(np.arange(grid.nx * grid.ny), np.diff(grid.cell_start))
    listed = set(zip(cells.tolist(), grid.cell_walls.tolist(), strict=True))
    expected = set()
    for wall in range(len(x0)):
        ends = [(x0[wall], y0[wall]), (x1[wall], y1[wall])]
        shape = shapely.LineString(ends) if ends[0] != ends[1] else shapely.Point(ends[0])
        lo_x, lo_y, hi_x, hi_y = shape.bounds
        for cx in range(
            int((lo_x - grid.origin_x) // grid.cell), int((hi_x - grid.origin_x) // grid.cell) + 1
        ):
            for cy in range(
                int((lo_y - grid.origin_y) // grid.cell),
                int((hi_y - grid.origin_y) // grid.cell) + 1,
            ):
                if _square(grid, cx, cy).intersects(shape):
                    expected.add((cy * grid.nx + cx, wall))
    assert listed == expected
    # Within a cell, walls in index order, as the kernels have always read them.
    for c in range(grid.nx * grid.ny):
        run = grid.cell_walls[grid.cell_start[c] : grid.cell_start[c + 1]]
        assert (np.diff(run) > 0).all()


def _diagonal_world() -> World:
    """One room: a triangle whose long side runs corner to corner of the legal range."""
    room = RoomSpec("wedge", [(-EDGE, -EDGE), (EDGE, EDGE), (-EDGE, EDGE)])
    return build_world([room], [spawn(-EDGE / 2, EDGE / 2)])


def test_a_world_spanning_the_legal_range_compiles_in_a_bounded_grid():
    world = _diagonal_world()
    assert not has_errors(validate(world))
    tracemalloc.start()
    began = time.perf_counter()
    compiled = compile_world(world)
    seconds = time.perf_counter() - began
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    grid = compiled.blockmap
    assert grid.nx * grid.ny <= MAX_GRID_CELLS + grid.nx + grid.ny + 1
    # The bounding-box scan took 8.8 s and 2.1 GB here; the walk lists a few thousand cells.
    assert peak < 128 * 2**20, f"compiling took {peak / 2**20:.0f} MiB"
    assert seconds < 5.0
    # The grid still answers: a ray across the room meets the diagonal, a point is placed.
    ids, dist = compiled.walls_along_ray(-EDGE / 2, EDGE / 2, 1.0, -1.0)
    diagonal = int(np.flatnonzero((compiled.x0 != compiled.x1) & (compiled.y0 != compiled.y1))[0])
    assert diagonal in ids.tolist()
    assert dist[ids.tolist().index(diagonal)] == pytest.approx(EDGE / 2 * math.sqrt(2))
    assert compiled.room_at(-EDGE / 2, EDGE / 2) == 0
    assert compiled.room_at(EDGE / 2, -EDGE / 2) == NO_INDEX


def test_many_walls_of_the_longest_legal_length_grow_the_cells():
    # Parallel diagonals a metre apart: together they would walk far more than the cap.
    count = 3000
    offset = np.arange(count, dtype=float)
    x0, y0 = -EDGE + offset, np.full(count, -EDGE)
    x1, y1 = np.full(count, EDGE), EDGE - offset
    grid = build_blockmap(x0, y0, x1, y1)
    walked = np.maximum(np.abs(x1 - x0), np.abs(y1 - y0)).sum() / grid.cell
    assert walked <= MAX_GRID_STEPS
    # Each step of a wall's major axis lists at most three cells (the minor axis may cross
    # one line in it, or touch two at a corner), plus its two end cells.
    assert len(grid.cell_walls) <= 3 * (walked + 2 * count)
    assert set(np.unique(grid.cell_walls).tolist()) == set(range(count))
