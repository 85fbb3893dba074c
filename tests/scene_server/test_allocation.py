"""Room-to-group allocation: requests honoured when free and in range, unique across worlds,
shared channels stay shared, and the table survives a restart through SQLite."""

import ipaddress
import tempfile
from dataclasses import replace
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scene_server.allocation import (
    UPDATES_KEY,
    AllocationError,
    AllocationPolicy,
    Allocator,
    channel_keys,
    check_capacity,
)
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


# A world's rooms as requests: a group of the /28 above on one of two ports, or the builder's
# default (outside it, so a free group). Same group on two ports is two keys asking for one.
room_requests = st.lists(
    st.none()
    | st.builds(
        lambda k, port: Channel(f"239.255.42.{k}", port),
        st.integers(0, 15),
        st.sampled_from([50000, 50010]),
    ),
    min_size=1,
    max_size=6,
)


def _keys(world) -> set[str]:
    return {UPDATES_KEY, *channel_keys(world)}


@settings(deadline=None)  # each step commits to SQLite, whose fsyncs a busy disk delays
@given(st.lists(st.tuples(st.integers(0, 2), room_requests), min_size=1, max_size=25))
def test_freed_groups_are_reusable_and_never_held_twice(edits):
    """Each step makes world i the given one, as the server does: plan, persist and commit
    what it newly needs, then free what it no longer uses. A step fits exactly when the groups
    in use plus its new keys fit the range, so freed groups really come back; no group is ever
    held by two keys; and the store, reopened, holds exactly the table in memory."""
    policy = AllocationPolicy(network=ipaddress.IPv4Network("239.255.42.0/28"))
    with tempfile.TemporaryDirectory() as folder:
        store = StateStore(Path(folder) / "state.sqlite")
        allocator = Allocator(policy)
        current: dict[str, object] = {}
        for index, channels in edits:
            world_id, world = f"w{index}", _world(f"w{index}", channels)
            in_use = sum(len(_keys(w)) for w in current.values())
            before = _keys(current[world_id]) if world_id in current else set()
            fits = in_use + len(_keys(world) - before) <= policy.capacity
            try:
                fresh = allocator.plan([(world_id, world)])
            except AllocationError:
                assert not fits
                continue
            assert fits
            store.save_allocations(fresh)
            allocator.commit(fresh)
            unused = allocator.unused(world_id, world)
            assert {a.key for a in unused} == before - _keys(world)
            store.free_allocations(unused)
            allocator.release(unused)
            current[world_id] = world
            held = _held(allocator, current)
            groups = [a.group for a in held]
            assert len(groups) == len(set(groups)) and all(map(policy.holds, groups))
            assert allocator.unused(world_id, world) == []
            assert all(allocator.lookup(world_id, a.key) is None for a in unused)
        assert sorted(store.allocations(), key=_row) == sorted(_held(allocator, current), key=_row)
        again = Allocator(policy, store.allocations())
        assert _held(again, current) == _held(allocator, current)
        store.close()


def _held(allocator: Allocator, worlds: dict) -> list:
    return [allocator.lookup(w, k) for w, world in worlds.items() for k in sorted(_keys(world))]


def _row(allocation) -> tuple[str, str]:
    return allocation.world, allocation.key


def test_an_edit_needs_its_new_groups_before_it_frees_the_old_ones():
    # A /29 holds 6 groups: a world of five rooms on their own channels and its update group.
    policy = AllocationPolicy(network=ipaddress.IPv4Network("239.255.42.0/29"))
    first = _world("a", [Channel(f"239.255.42.{k}", 50000) for k in range(1, 6)])
    allocator = Allocator(policy)
    allocator.allocate_world("a", first)
    moved = _world("a", [Channel("239.255.42.1", 50000)] * 4 + [None])  # room 4 moves away
    with pytest.raises(AllocationError, match="is full"):
        allocator.plan([("a", moved)])  # its group is still in use until the edit is durable
    shared = _world("a", [Channel("239.255.42.1", 50000)] * 5)  # every room on room 0's
    assert allocator.plan([("a", shared)]) == []
    allocator.release(allocator.unused("a", shared))
    freed = allocator.allocate_world("a", moved)  # now room 4's new channel has a group
    assert [a.group for a in freed] == ["239.255.42.2"]  # the lowest of those freed


@given(st.integers(28, 32), st.lists(requests, min_size=1, max_size=3), requests, requests)
def test_the_capacity_check_counts_the_groups_of_worlds_not_served(prefix, worlds, gone, then):
    """As at a restart: a world whose file is gone keeps its rows, and the first hosted world
    was edited since its rows were made. The check refuses exactly when allocating the hosted
    worlds, once the edited one's unused rows are freed, runs out."""
    policy = AllocationPolicy(network=ipaddress.IPv4Network(f"239.255.42.0/{prefix}"))
    hosted = [(f"w{i}", _world(f"w{i}", channels)) for i, channels in enumerate(worlds)]
    earlier = [("gone", _world("gone", gone)), ("w0", _world("w0", then))]
    try:
        rows = Allocator(policy).allocate_worlds(earlier)
    except AllocationError:
        return  # the earlier worlds never fitted this range together
    allocator = Allocator(policy, rows)
    held = allocator.held_apart_from({w for w, _ in hosted})
    assert held == len(_keys(earlier[0][1]))
    for world_id, world in hosted:
        allocator.release(allocator.unused(world_id, world))
    try:
        check_capacity(policy, hosted, held)
    except AllocationError as error:
        assert f"{held} of them kept for worlds not served now" in str(error)
        with pytest.raises(AllocationError):
            allocator.allocate_worlds(hosted)
        return
    allocator.allocate_worlds(hosted)
    kept = [r for r in rows if r.world == "gone"]
    assert [allocator.lookup("gone", r.key) for r in kept] == kept
