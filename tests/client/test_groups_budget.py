"""Group membership with hysteresis and pre-join, and the decode budget's ranking."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from client.net.budget import Candidates, choose_decoded
from client.net.groups import Reach, wanted_rooms
from worlds.builder import RoomSpec, build_world
from worlds.compiled import compile_world

ROOM = 4.0


def corridor(count: int = 10):
    """Rooms in a row along x, each ROOM metres long, joined end to end by portals."""
    rooms = [
        RoomSpec(f"r{i}", [(i * ROOM, 0), ((i + 1) * ROOM, 0), ((i + 1) * ROOM, 3), (i * ROOM, 3)])
        for i in range(count)
    ]
    return compile_world(build_world(rooms))


def expected_rooms(x: float, radius: float, count: int = 10) -> set[int]:
    """Room k > here is in reach when its entry portal, at x = k*ROOM, is within radius
    (portals in a straight corridor: the farthest on the chain is the last one)."""
    here = int(x // ROOM)
    ahead = {k for k in range(here + 1, count) if k * ROOM - x <= radius}
    behind = {k for k in range(0, here) if x - (k + 1) * ROOM <= radius}
    return {here} | ahead | behind


@settings(max_examples=40, deadline=None)
@given(st.floats(0.1, 39.9))
def test_joined_rooms_are_those_whose_portals_lie_within_the_inner_radius(x):
    compiled = corridor()
    wanted = wanted_rooms(compiled, x, 1.5, frozenset(), Reach(inner=6.0, outer=9.0))
    assert wanted == expected_rooms(x, 6.0)


def test_walking_to_and_fro_at_the_edge_does_not_flap():
    compiled = corridor()
    reach = Reach(inner=6.0, outer=9.0)
    joined: frozenset[int] = frozenset()
    changes = 0
    # Room 3's portal (x = 12) is exactly at the inner radius from x = 6.
    for x in np.concatenate([np.linspace(5.0, 7.0, 40), np.linspace(7.0, 5.0, 40)] * 3):
        now = wanted_rooms(compiled, float(x), 1.5, joined, reach)
        changes += len(now ^ joined)
        joined = now
    # Rooms 0..3 join once; walking back to x = 5 keeps room 3 (its portal is 7 m < outer).
    assert changes == 4
    assert joined == frozenset({0, 1, 2, 3})


def test_the_next_room_is_joined_before_its_portal_is_crossed():
    compiled = corridor()
    reach = Reach(inner=3.0, outer=5.0)
    joined: frozenset[int] = frozenset()
    for x in np.linspace(0.5, 3.99, 50):  # walk towards room 1's portal at x = 4
        joined = wanted_rooms(compiled, float(x), 1.5, joined, reach)
    assert 1 in joined
    assert compiled.room_at(3.99, 1.5) == 0  # still on this side of it


def people(positions, facings, first_seen=None):
    n = len(positions)
    xy = np.array(positions, float)
    f = np.array(facings, float)
    return Candidates(
        np.arange(100, 100 + n), xy[:, 0], xy[:, 1], f[:, 0], f[:, 1],
        np.zeros(n) if first_seen is None else np.array(first_seen, float), np.full(n, 0.5),
    )  # fmt: skip


def test_everyone_inside_the_radius_is_kept_even_behind_the_user():
    crowd = people([(3, 0), (-3, 0), (0, 20)], [(-1, 0), (1, 0), (0, -1)])
    chosen = choose_decoded(crowd, 0, 0, radius=10, budget=None)
    assert set(chosen) == {100, 101}


def test_the_budget_goes_to_the_nearest_then_the_facing_then_the_oldest():
    crowd = people(
        [(2, 0), (6, 0), (0, 6), (0, -6), (9, 0)],
        [(-1, 0), (-1, 0), (1, 0), (0, 1), (-1, 0)],  # 102 faces away, 103 faces us
        first_seen=[5, 5, 1, 2, 0],
    )
    # 101, 102 and 103 are equally far; 101 and 103 face us, 103 has been known longer.
    assert list(choose_decoded(crowd, 0, 0, radius=10, budget=3)) == [100, 103, 101]
    crowd_same_facing = people([(0, 6), (6, 0)], [(0, -1), (-1, 0)], first_seen=[9, 1])
    assert list(choose_decoded(crowd_same_facing, 0, 0, radius=10, budget=1)) == [101]
