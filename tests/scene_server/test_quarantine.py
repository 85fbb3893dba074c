"""Freed groups in quarantine: the allocator never hands one out, requested or not, before its
time; the store keeps when each was freed, so a restart keeps the quarantine; and refusals say
that groups are in quarantine and when the first is free again."""

import ipaddress
import tempfile
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scene_server.allocation import (
    UPDATES_KEY,
    AllocationError,
    AllocationPolicy,
    Allocator,
    QuarantineWait,
    channel_keys,
    utc,
)
from scene_server.store import Allocation, StateStore
from worlds.builder import RoomSpec, build_world
from worlds.model import Channel

NETWORK = "239.255.43.0/28"  # 14 groups; no other allocator test uses it
QUARANTINE = 60.0


class Clock:
    """The time the allocator reads, moved by the test."""

    def __init__(self, now: float) -> None:
        self.now = now

    def __call__(self) -> float:
        return self.now


def _world(name: str, channels: list[Channel | None]):
    rooms = [
        RoomSpec(f"r{i}", [(4 * i, 0), (4 * i + 4, 0), (4 * i + 4, 4), (4 * i, 4)], channel=c)
        for i, c in enumerate(channels)
    ]
    return build_world(rooms, name=name)


def _keys(world) -> set[str]:
    return {UPDATES_KEY, *channel_keys(world)}


# A room asks for a group of the /28 (network and broadcast addresses among them), or for none
# (the builder's default, outside it: a free group).
room_requests = st.lists(
    st.none() | st.integers(0, 15).map(lambda k: Channel(f"239.255.43.{k}", 50000)),
    min_size=1,
    max_size=5,
)
steps = st.lists(
    st.tuples(st.integers(0, 2), room_requests, st.integers(0, 70)), min_size=1, max_size=25
)


@settings(deadline=None)  # each step commits to SQLite, whose fsyncs a busy disk delays
@given(steps)
def test_a_quarantined_group_is_never_handed_out_before_its_time(edits):
    """Each step lets some seconds pass, then makes world i the given one as the server does
    (plan, persist, commit, free what it no longer uses). No group is ever held by two keys;
    none is given out within the quarantine after it was freed; a step fits exactly when its
    new keys fit beside the groups in use and those in quarantine; and the store, reopened
    (a restart), keeps the quarantine and plans the same as the allocator it was saved by."""
    policy = AllocationPolicy(network=ipaddress.IPv4Network(NETWORK), quarantine=QUARANTINE)
    clock = Clock(1_000_000.0)
    freed_at: dict[str, float] = {}  # the test's own record of every release
    with tempfile.TemporaryDirectory() as folder:
        store = StateStore(Path(folder) / "state.sqlite")
        allocator = Allocator(policy, clock=clock)
        current: dict[str, object] = {}
        for index, channels, seconds in edits:
            clock.now += seconds
            world_id, world = f"w{index}", _world(f"w{index}", channels)
            held = {allocator.lookup(w, k).group for w, x in current.items() for k in _keys(x)}
            waiting = {g for g, at in freed_at.items() if clock.now < at + QUARANTINE} - held
            before = _keys(current[world_id]) if world_id in current else set()
            new_keys = len(_keys(world) - before)
            fits = len(held) + len(waiting) + new_keys <= policy.capacity
            try:
                fresh = allocator.plan([(world_id, world)])
            except AllocationError as error:
                assert not fits
                assert ("in quarantine" in str(error)) == bool(waiting), str(error)
                continue
            assert fits
            assert not {a.group for a in fresh} & waiting
            store.save_allocations(fresh)
            allocator.commit(fresh)
            unused = allocator.unused(world_id, world)
            store.free_allocations(unused, clock.now)
            allocator.release(unused)
            freed_at.update((a.group, clock.now) for a in unused)
            current[world_id] = world
            groups = [allocator.lookup(w, k).group for w, x in current.items() for k in _keys(x)]
            assert len(groups) == len(set(groups)) and all(map(policy.holds, groups))
        again = Allocator(policy, store.allocations(), store.freed(), clock)
        assert again.quarantined() == allocator.quarantined()
        for index in range(3):  # the next step planned alike after the restart
            probe = [(f"w{index}", _world(f"w{index}", [None] * 3))]
            assert _plan_or_error(again, probe) == _plan_or_error(allocator, probe)
        store.close()


def _plan_or_error(allocator: Allocator, worlds) -> list[Allocation] | str:
    try:
        return allocator.plan(worlds)
    except AllocationError as error:
        return str(error)


def test_a_requested_quarantined_group_is_not_granted_until_its_time():
    policy = AllocationPolicy(network=ipaddress.IPv4Network(NETWORK), quarantine=QUARANTINE)
    clock = Clock(5000.0)
    allocator = Allocator(policy, clock=clock)
    wanted = Channel("239.255.43.9", 50000)
    first = _world("a", [wanted])
    allocator.allocate_world("a", first)
    moved = _world("a", [None])
    allocator.allocate_world("a", moved)
    allocator.release(allocator.unused("a", moved))
    back = _world("b", [wanted])
    clock.now += QUARANTINE - 1
    (room,) = [a for a in allocator.plan([("b", back)]) if a.key != UPDATES_KEY]
    assert room.group != wanted.group  # asked for, but in quarantine: a free group instead
    clock.now += 1
    (room,) = [a for a in allocator.plan([("b", back)]) if a.key != UPDATES_KEY]
    assert room.group == wanted.group


def test_when_only_quarantined_groups_are_left_the_refusal_says_when_one_is_free(tmp_path):
    # A /29 holds 6 groups: five rooms on their own channels and the update group.
    policy = AllocationPolicy(ipaddress.IPv4Network("239.255.43.0/29"), quarantine=QUARANTINE)
    clock = Clock(1_800_000_000.5)
    store = StateStore(tmp_path / "state.sqlite")
    allocator = Allocator(policy, clock=clock)
    five = _world("a", [Channel(f"239.255.43.{k}", 50000) for k in range(1, 6)])
    store.save_allocations(allocator.allocate_world("a", five))
    shared = _world("a", [Channel("239.255.43.1", 50000)] * 5)  # rooms 1..4 give theirs up
    unused = allocator.unused("a", shared)
    store.free_allocations(unused, clock.now)
    allocator.release(unused, clock.now)
    clock.now += 10
    apart = _world("a", [Channel("239.255.43.1", 50000)] * 4 + [None])  # room 4 moves away
    with pytest.raises(QuarantineWait) as refused:
        allocator.plan([("a", apart)])
    # One group is needed: the soonest free of the four, lowest first among equals.
    assert (refused.value.groups, refused.value.until) == (("239.255.43.2",), 1_800_000_060.5)
    message = str(refused.value)
    assert "only 0 of its 6 left" in message and "4 more are in quarantine for 60 s" in message
    assert f"free again in 50 s, at {utc(1_800_000_060.5)}" in message
    assert utc(1_800_000_060.5) == "2027-01-15T08:01:01Z"  # rounded up, never too early
    store.close()

    # Restarted, the quarantine is the same, measured from when the groups were freed.
    store = StateStore(tmp_path / "state.sqlite")
    again = Allocator(policy, store.allocations(), store.freed(), clock)
    with pytest.raises(AllocationError, match="free again in 50 s"):
        again.plan([("a", apart)])
    clock.now += 50.0
    (fresh,) = again.plan([("a", apart)])
    assert fresh.group == "239.255.43.2"  # the lowest of those freed, as without quarantine
    store.close()


def test_a_need_the_quarantine_cannot_meet_is_no_wait():
    """Waiting helps only if enough groups come out of quarantine: a need beyond the range's
    free and quarantined groups together is the plain refusal."""
    policy = AllocationPolicy(ipaddress.IPv4Network("239.255.43.0/29"), quarantine=QUARANTINE)
    clock = Clock(1000.0)
    allocator = Allocator(policy, clock=clock)
    two = _world("a", [None, None])  # three groups with the update group's
    allocator.allocate_world("a", two)
    one = _world("a", [Channel(f"239.255.43.{k}", 50000) for k in (4, 4)])
    allocator.allocate_world("a", one)
    allocator.release(allocator.unused("a", one))  # groups 2 and 3 freed; 1 and 4 held
    clock.now += 30
    needs = {rooms: _world("b", [None] * rooms) for rooms in (1, 3, 4)}
    with pytest.raises(QuarantineWait) as waiting:  # two free (5, 6), two more waited for
        allocator.plan([("b", needs[3])])
    assert waiting.value.groups == ("239.255.43.2", "239.255.43.3")
    assert waiting.value.until == 1000.0 + QUARANTINE
    with pytest.raises(AllocationError) as refused:
        allocator.plan([("b", needs[4])])
    assert not isinstance(refused.value, QuarantineWait), refused.value
    assert len(allocator.plan([("b", needs[1])])) == 2


def test_a_freed_time_ahead_of_the_clock_counts_as_now(tmp_path):
    """The clock was set back after the groups were freed: they wait the quarantine from now,
    not until the old clock's time comes round again."""
    policy = AllocationPolicy(ipaddress.IPv4Network("239.255.43.0/30"), quarantine=QUARANTINE)
    store = StateStore(tmp_path / "state.sqlite")
    row = Allocation("a", "room:r0", "239.255.43.1", 50000)
    store.save_allocations([row])
    store.free_allocations([row], at=2_000_000.0)
    clock = Clock(1_000_000.0)  # a day and more earlier
    allocator = Allocator(policy, store.allocations(), store.freed(), clock)
    assert allocator.quarantined() == {"239.255.43.1": 1_000_000.0 + QUARANTINE}
    clock.now += QUARANTINE
    assert allocator.quarantined() == {}
    store.close()


def test_the_store_notes_a_freed_group_once_no_row_holds_it(tmp_path):
    store = StateStore(tmp_path / "state.sqlite")
    kept = Allocation("a", "room:r0", "239.255.43.1", 50000)
    gone = Allocation("a", "room:r1", "239.255.43.2", 50000)
    store.save_allocations([kept, gone])
    replaced = Allocation("a", "room:r0", "239.255.43.3", 50000)  # not the row in the store
    store.free_allocations([gone, replaced], at=7.0)
    assert store.freed() == {"239.255.43.2": 7.0}
    assert store.allocations() == [kept]
    store.save_allocations([Allocation("b", "room:r0", "239.255.43.2", 50000)])
    assert store.freed() == {}  # held again, so no longer freed
    store.close()
