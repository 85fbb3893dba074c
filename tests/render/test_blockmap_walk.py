"""The front-to-back walk's two ways of finding the wall a ray leaves a room through: scanning
the room's walls, and (for rooms with many walls) a grid DDA over the blockmap. Both must
name the same wall at the same depth, for every step of a walk through the world."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from client.render import kernels
from client.render.renderer import CELL_HITS, cell_scratch
from client.render.scene import SceneTables, scene_tables
from worlds.compiled import CompiledWorld
from worlds.model import NO_INDEX

MAX_STEPS = 64


def at_an_end(u: float) -> bool:
    return min(abs(u), abs(1.0 - u)) < 1e-6


def walk_both(tables, room: int, x: float, y: float, yaw: float, cell_hits: int) -> None:
    """Walk the ray room by room, checking the DDA against the scan at each step. A cell
    holding more than `cell_hits` walls on the ray's line is tested in place, uncached."""
    geo, blockmap = tables.geo, tables.blockmap
    dx, dy = math.cos(yaw), math.sin(yaw)
    front, back = geo[5], geo[6]
    t_enter, previous = 0.0, -1
    cells = cell_scratch(1, cell_hits)  # kept over the walk, as the renderer keeps a column's
    kernels.forget_cells(0, cells)
    for _ in range(MAX_STEPS):
        scan = kernels.nearest_wall_of_room(room, t_enter, previous, x, y, dx, dy, geo)
        dda = kernels.blockmap_next_wall(0, room, t_enter, previous, x, y, dx, dy, geo, blockmap,
                                         cells)  # fmt: skip
        assert dda[1] == scan[1], (room, t_enter, scan, dda)
        if dda[0] != scan[0]:  # only a tie where both walls end at the point the ray meets
            assert at_an_end(scan[2]) and at_an_end(dda[2]), (room, scan, dda)
        wall, t, _, denom = scan
        if wall < 0:
            return
        far = back[wall] if denom < 0 else front[wall]
        if far == NO_INDEX:
            return
        room, t_enter, previous = int(far), t, wall


@pytest.fixture(scope="module")
def big_rooms(freedoom, builder_worlds) -> dict[str, tuple[CompiledWorld, SceneTables]]:
    """MAP12 (rooms of up to ~200 walls) and a lattice whose rooms have 40 walls each."""
    worlds = {"MAP12": freedoom("MAP12"), "fine_lattice": builder_worlds["fine_lattice"]}
    tables = {name: (w, scene_tables(w)) for name, w in worlds.items()}
    # Over the limit, these rooms take the DDA in the renderer's walk too.
    assert (np.diff(tables["fine_lattice"][1].geo[11]) > kernels.ROOM_SCAN_LIMIT).all()
    return tables


@pytest.mark.parametrize("cell_hits", [CELL_HITS, 1])
@pytest.mark.parametrize("name", ["MAP12", "fine_lattice"])
@settings(max_examples=100, deadline=None)
@given(data=st.data())
def test_blockmap_walk_finds_the_room_scans_wall(big_rooms, cameras, name, cell_hits, data):
    compiled, tables = big_rooms[name]
    camera = cameras(compiled, 1, data.draw(st.integers(0, 2**31), label="seed"))[0]
    yaw = data.draw(st.floats(-math.pi, math.pi), label="yaw")
    walk_both(tables, compiled.room_at(camera.x, camera.y), camera.x, camera.y, yaw, cell_hits)
