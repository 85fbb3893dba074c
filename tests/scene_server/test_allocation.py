"""Room-to-group allocation: requests honoured when free and in range, unique across worlds,
shared channels stay shared, and the table survives a restart through SQLite."""

import ipaddress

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
        return
    allocator.allocate_worlds(hosted)
    network = policy.network
    for world_id, world in hosted:
        for channel in (*_channels(allocator, world_id, world), allocator.update_channel(world_id)):
            address = ipaddress.IPv4Address(channel.group)
            assert network.network_address < address < network.broadcast_address
