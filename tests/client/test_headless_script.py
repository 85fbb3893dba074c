"""Headless walk scripts: a goto's patience is fixed when it starts (regression: a long walk
used to give up half way, because its budget shrank with the distance left)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from hypothesis import given, settings
from hypothesis import strategies as st

from client.headless import ARRIVED_M, STUCK_S, ScriptRunner, parse_script
from client.session import Motion


@dataclass(frozen=True)
class _Config:
    walk_speed: float = 2.0


@dataclass
class _Walker:
    """What the runner drives: a position, a heading and the motion asked for; it walks
    straight at the configured speed, as the session does in an open room."""

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    motion: Motion = field(default_factory=Motion)
    config: _Config = field(default_factory=_Config)

    def tick(self, dt: float) -> None:
        step = self.motion.forward * self.config.walk_speed * dt
        self.x += math.cos(self.yaw) * step
        self.y += math.sin(self.yaw) * step


@settings(max_examples=25, deadline=None)
@given(distance=st.floats(5.0, 120.0), angle=st.floats(-math.pi, math.pi))
def test_a_long_goto_walks_all_the_way(distance: float, angle: float) -> None:
    target = (distance * math.cos(angle), distance * math.sin(angle))
    runner = ScriptRunner(parse_script({"steps": [{"goto": list(target)}]}))
    walker, now, dt = _Walker(), 0.0, 0.05
    while not runner.done and now < 3 * distance:
        runner.advance(walker, now)
        walker.tick(dt)
        now += dt
    assert runner.done
    assert math.dist((walker.x, walker.y), target) < ARRIVED_M + 1e-6
    # Full speed until the last half metre, then slowing: at least the straight-line time.
    assert now >= (distance - 0.5) / walker.config.walk_speed


def test_a_blocked_goto_gives_up_after_its_budget() -> None:
    runner = ScriptRunner(parse_script({"steps": [{"goto": [40.0, 0.0]}]}))
    walker, now = _Walker(), 0.0
    while not runner.done and now < 100:
        runner.advance(walker, now)  # the walker never moves: a wall is in the way
        now += 0.1
    expected = max(40.0 / walker.config.walk_speed + STUCK_S, 4 * STUCK_S)
    assert runner.done and expected <= now <= expected + 0.2
