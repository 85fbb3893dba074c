"""Room-to-group allocation: requests honoured when free and in range, unique across worlds,
shared channels stay shared, and the table survives a restart through SQLite."""

import ipaddress
from dataclasses import replace

import pytest
from hypothesis import given
from hypothesis import strategies as st

from scene_server.allocation import AllocationError, AllocationPolicy, Allocator, check_capacity
from scene_server.store import StateStore
from worlds.builder import RoomSpec, build_world
from worlds.model import Channel


def _world(name: str, channels: list[Channel | None]):
    rooms = [
        RoomSpec(f"r{i}", [(4 * i, 0), (4 * i + 4, 0), (4 * i + 4, 4), (4 * i, 4)], channel=c)
        for i, c in enumerate(channels)
    ]
    return build_world(rooms, name=name)


def _channels(allocator: Allocator, world_id: str, world) -> list[Channel]:
    return [allocator.room_channel(world_id, world, r) for r in range(len(world.rooms))]


def test_requests_are_honoured_when_free_and_in_range():
    shared = Channel("239.255.7.7", 50010)
    world = _world(
        "a", [shared, shared, Channel("224.2.0.9", 50000), Channel("239.255.7.8", 50000)]
    )
    allocator = Allocator(AllocationPolicy())
    allocator.allocate_world("a", world)
    got = _channels(allocator, "a", world)
    assert got[0] == got[1] == shared  # rooms sharing a channel keep sharing it
    assert got[3] == Channel("239.255.7.8", 50000)
    outside = ipaddress.IPv4Address(got[2].group)
    assert outside in ipaddress.IPv4Network("239.255.0.0/16")  # out-of-range request replaced
    updates = allocator.update_channel("a")
    groups = [c.group for c in got[1:]] + [updates.group]
    assert len(set(groups)) == len(groups)


def test_allocations_are_unique_across_worlds_and_stable_across_restarts(tmp_path):
    # Two worlds built alike request the same groups; the second is moved elsewhere.
    first, second = _world("a", [None, None, None]), _world("b", [None, None, None])
    store = StateStore(tmp_path / "state.sqlite")
    allocator = Allocator(AllocationPolicy(), store.allocations())
    for world_id, world in (("a", first), ("b", second)):
        store.save_allocations(allocator.allocate_world(world_id, world))
    before = {w: _channels(allocator, w, x) for w, x in (("a", first), ("b", second))}
    assert before["a"] == list(first.channels)
    every = before["a"] + before["b"] + [allocator.update_channel(w) for w in "ab"]
    assert len({c.group for c in every}) == len(every)
    store.close()

    # After a restart, hosting the worlds in the other order changes nothing.
    store = StateStore(tmp_path / "state.sqlite")
    allocator = Allocator(AllocationPolicy(), store.allocations())
    for world_id, world in (("b", second), ("a", first)):
        assert allocator.allocate_world(world_id, world) == []
    assert {w: _channels(allocator, w, x) for w, x in (("a", first), ("b", second))} == before


def test_a_narrow_range_is_respected():
    network = ipaddress.IPv4Network("239.255.42.0/29")
    allocator = Allocator(AllocationPolicy(network=network))
    world = _world("a", [None, None, None])
    allocator.allocate_world("a", world)
    for channel in _channels(allocator, "a", world):
        assert ipaddress.IPv4Address(channel.group) in network


# Rooms asking for a group of 239.255.42.0/28 (network and broadcast addresses of the narrower
# ranges among them), or for none.
requests = st.lists(
    st.none() | st.integers(0, 15).map(lambda k: Channel(f"239.255.42.{k}", 50000)),
    min_size=1,
    max_size=8,
)


@given(st.integers(28, 32), st.lists(requests, min_size=1, max_size=3))
def test_the_capacity_check_refuses_exactly_what_allocation_cannot_serve(prefix, worlds):
    policy = AllocationPolicy(network=ipaddress.IPv4Network(f"239.255.42.0/{prefix}"))
    hosted = [(f"w{i}", _world(f"w{i}", channels)) for i, channels in enumerate(worlds)]
    allocator = Allocator(policy)
    try:
        check_capacity(policy, hosted)
    except AllocationError:
        with pytest.raises(AllocationError):
            allocator.allocate_worlds(hosted)
        assert all(allocator.lookup(w, "updates") is None for w, _ in hosted)  # all or none
        return
    allocator.allocate_worlds(hosted)
    network = policy.network
    for world_id, world in hosted:
        for channel in (*_channels(allocator, world_id, world), allocator.update_channel(world_id)):
            address = ipaddress.IPv4Address(channel.group)
            assert network.network_address < address < network.broadcast_address


def test_allocations_the_configuration_no_longer_allows_are_replaced(tmp_path):
    # Allocated from a /22, then served from the /24 at its start, whose policy gives update
    # groups another port. The rooms ask for a group inside both, one inside the /22 only, and
    # one outside both (so it got a free group, at the start of the /22).
    inside, wide_only = "channel:239.255.8.9:50000", "channel:239.255.10.10:50000"
    world = _world("a", [Channel("239.255.8.9", 50000), Channel("239.255.10.10", 50000),
                         Channel("239.255.1.1", 50010)])  # fmt: skip
    store = StateStore(tmp_path / "state.sqlite")
    wide = AllocationPolicy(ipaddress.IPv4Network("239.255.8.0/22"))
    store.save_allocations(Allocator(wide, store.allocations()).allocate_world("a", world))
    before = {a.key: a for a in store.allocations()}

    narrow = AllocationPolicy(ipaddress.IPv4Network("239.255.8.0/24"), update_port=49000)
    allocator = Allocator(narrow, store.allocations())
    fresh = allocator.allocate_world("a", world)
    store.save_allocations(fresh)
    after = {a.key: a for a in store.allocations()}
    assert after.keys() == before.keys()  # rows replaced, not added
    assert {a.key for a in fresh} == {"updates", wide_only}
    for allocation in fresh:
        assert allocator.superseded(allocation) == before[allocation.key]
    # In range with the old policy's port: the group stays, the port follows the policy.
    assert after["updates"] == replace(before["updates"], port=49000)
    # Outside the range: a free group in it, with the policy's room port (not its request).
    assert narrow.holds(after[wide_only].group) and after[wide_only].port == narrow.room_port
    for key in before.keys() - {"updates", wide_only}:
        assert after[key] == before[key] and allocator.superseded(after[key]) is None
    assert after[inside].group == "239.255.8.9"
    groups = [a.group for a in after.values()]
    assert len(groups) == len(set(groups))

    # Served again as configured now, nothing moves.
    again = Allocator(narrow, store.allocations())
    assert again.allocate_world("a", world) == []
    assert _channels(again, "a", world) == _channels(allocator, "a", world)
