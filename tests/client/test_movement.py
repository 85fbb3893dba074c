"""Walking as a person expects: walls block, portals pass when their opening fits a body, small
steps are climbed and the eye follows the floor, blocked moves slide, LINK walls report the
link. The world is built here, its heights chosen either side of the limits in movement."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from client.movement import BODY_HEIGHT, BODY_RADIUS, EYE_HEIGHT, MAX_STEP, eye_z, walk
from worlds.builder import RoomSpec, WallOverride, build_world
from worlds.compiled import compile_world
from worlds.model import WallFlag

LINK = "http://127.0.0.1:9/worlds/elsewhere"


def _square(x: float, y: float) -> list[tuple[float, float]]:
    return [(x, y), (x + 4, y), (x + 4, y + 4), (x, y + 4)]


# start (0..4, 0..4); east: a climbable step, then a ledge too high from the step; north: a
# room whose ceiling leaves too small an opening; south: a portal marked impassable; the west
# wall of start leads to another server.
ROOMS = [
    RoomSpec("start", _square(0, 0)),
    RoomSpec("step", _square(4, 0), floor=MAX_STEP - 0.05, ceiling=3.5),
    RoomSpec("ledge", _square(8, 0), floor=2 * MAX_STEP + 0.1, ceiling=5.0),
    RoomSpec("low", _square(0, 4), ceiling=BODY_HEIGHT - 0.1),
    RoomSpec("barred", _square(0, -4)),
]
OVERRIDES = [WallOverride((2, 0), WallFlag.IMPASSABLE), WallOverride((0, 2), WallFlag.LINK,
                                                                     link=LINK)]  # fmt: skip
WORLD = compile_world(build_world(ROOMS, overrides=OVERRIDES))
NAMES = WORLD.world.room_names


STEPS = 60


def _walk_far(x: float, y: float, dx: float, dy: float, steps: int = STEPS):
    """Walk in small steps, as the session does frame by frame."""
    for _ in range(steps):
        step = walk(WORLD, x, y, dx / steps, dy / steps)
        x, y = step.x, step.y
    return step


def test_a_small_step_is_climbed_and_the_eye_follows_the_floor() -> None:
    step = _walk_far(2, 2, 4, 0)
    assert NAMES[step.room] == "step" and step.x == pytest.approx(6)
    assert eye_z(WORLD, step.room) == pytest.approx(ROOMS[1].floor + EYE_HEIGHT)


def test_a_rise_above_the_step_limit_blocks_at_the_wall() -> None:
    step = _walk_far(5, 2, 6, 0)
    assert NAMES[step.room] == "step" and step.blocked
    # It stops short of the wall by the body's radius, give or take the last small step.
    assert 8 - BODY_RADIUS - 6 / STEPS <= step.x <= 8 - BODY_RADIUS + 1e-9


@pytest.mark.parametrize("dy", [3.0, -3.0], ids=["low-opening", "impassable"])
def test_a_portal_without_room_for_a_body_blocks(dy: float) -> None:
    step = _walk_far(2, 2, 0, dy)
    assert NAMES[step.room] == "start"
    assert BODY_RADIUS - 1e-9 <= min(step.y, 4 - step.y) <= BODY_RADIUS + 3 / STEPS


def test_a_blocked_diagonal_slides_along_the_wall() -> None:
    step = _walk_far(1, 1, 2, -2)  # into the impassable south wall, heading east too
    assert NAMES[step.room] == "start" and step.blocked
    assert step.x == pytest.approx(3) and BODY_RADIUS - 1e-9 <= step.y <= BODY_RADIUS + 2 / STEPS


def test_walking_into_a_link_wall_reports_the_link() -> None:
    step = walk(WORLD, 0.5, 2, -1, 0)
    assert step.link == LINK and (step.x, step.y) == (0.5, 2)


@settings(max_examples=200, deadline=None)
@given(x=st.floats(0.3, 3.7), y=st.floats(0.3, 3.7), length=st.floats(0.01, 3.0),
       heading=st.floats(-math.pi, math.pi))  # fmt: skip
def test_nobody_ends_up_in_a_room_they_cannot_enter(x, y, length, heading) -> None:
    dx, dy = length * math.cos(heading), length * math.sin(heading)
    step = _walk_far(x, y, dx, dy, steps=max(1, math.ceil(length / 0.1)))
    if step.link is not None:
        return
    assert NAMES[step.room] in ("start", "step")
    assert WORLD.room_at(step.x, step.y) == step.room
    if NAMES[step.room] == "start":
        assert step.x >= BODY_RADIUS - 1e-9
        assert BODY_RADIUS - 1e-9 <= step.y <= 4 - BODY_RADIUS + 1e-9
