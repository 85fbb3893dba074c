"""The building-like synthetic world: rooms behind solid walls, joined by doorway rooms."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from worlds.compiled import compile_world
from worlds.model import NO_INDEX
from worlds.synthetic import building_world
from worlds.validate import validate


@settings(max_examples=10, deadline=None)
@given(columns=st.integers(1, 5), rows=st.integers(1, 5), segments=st.integers(2, 12))
def test_building_is_valid_and_every_room_side_but_the_outside_has_a_door(columns, rows,
                                                                          segments):  # fmt: skip
    world = building_world(columns, rows, segments)
    assert validate(world) == []
    compiled = compile_world(world)
    cells = columns * rows
    doors = (columns - 1) * rows + columns * (rows - 1)
    assert len(world.rooms) == cells + doors
    for cell in range(cells):
        i, j = divmod(cell, rows)
        inner_sides = (i > 0) + (i < columns - 1) + (j > 0) + (j < rows - 1)
        neighbours, _ = compiled.neighbours(cell)
        assert len(neighbours) == inner_sides
        assert (np.asarray(neighbours) >= cells).all()  # only through doorway rooms
    for door in range(cells, cells + doors):
        neighbours, _ = compiled.neighbours(door)
        assert sorted(neighbours) == sorted(set(neighbours)) and len(neighbours) == 2
    # Solid walls outnumber doorways: each room side is `segments` solid walls.
    solid = world.walls["back"] == NO_INDEX
    assert solid.sum() == 4 * cells * segments + 2 * doors
