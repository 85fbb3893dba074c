"""Rooms to multicast groups: one allocation per distinct channel of each world, plus each
world's update group, unique across the server and stable across restarts.

A world's channels are requests. A request inside the configured range that nobody else holds
is honoured as written; any other gets the next free group in the range. Rooms that share a
channel in the world share its allocation, because allocations are keyed by the channel, not
the room.

A persisted allocation the configuration no longer allows (its group outside the range, or its
port not the one the policy gives its kind) is not served: hosting its world allocates it
anew, as if it were missing, and the store replaces the row. Any other persisted allocation is
kept as it is, so a restart with the same range changes nothing.

An allocation whose world no longer uses its key (a room moved to another channel, or removed)
is released, and its group goes back to the range. The allocations of a world that is not
served (its file gone) are kept, and keep their groups taken, for when it comes back.

A released group is in quarantine for `AllocationPolicy.quarantine` seconds: nobody is given it,
not even on request, so clients still on it (they hear of the edit by multicast, or repair it
later) never share it with a new room. When it was freed is persisted, so a restart keeps the
quarantine; a freed time ahead of the clock (it was set back) counts as now, which still waits
the whole quarantine from here on without stretching it by the clock's jump.
"""

from __future__ import annotations

import ipaddress
import math
import time
from collections.abc import Callable, Collection, Iterable, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime

from scene_server.store import Allocation
from worlds.model import NO_INDEX, Channel, World

UPDATES_KEY = "updates"
DEFAULT_NETWORK = ipaddress.IPv4Network("239.255.0.0/16")  # RFC 2365 local scope
DEFAULT_ROOM_PORT, DEFAULT_UPDATE_PORT = 50000, 49990


@dataclass(frozen=True)
class AllocationPolicy:
    network: ipaddress.IPv4Network = DEFAULT_NETWORK
    room_port: int = DEFAULT_ROOM_PORT
    update_port: int = DEFAULT_UPDATE_PORT
    quarantine: float = 0.0  # seconds a freed group is kept from reuse (the server's: config)

    @property
    def capacity(self) -> int:
        """How many groups the range hands out: all its addresses but network and broadcast."""
        return max(self.network.num_addresses - 2, 0)

    def holds(self, group: str) -> bool:
        address = ipaddress.IPv4Address(group)
        return self.network.network_address < address < self.network.broadcast_address


class AllocationError(Exception):
    """The configured range has no free group left, or too few for the worlds served."""


class QuarantineWait(AllocationError):
    """Too few groups are free now, but enough will be once `groups` (the soonest of those in
    quarantine) are out of it, at `until` (Unix time)."""

    def __init__(self, message: str, groups: tuple[str, ...], until: float) -> None:
        super().__init__(message)
        self.groups, self.until = groups, until


def channel_key(world: World, room: int) -> str:
    """What a room's allocation is keyed by: its requested channel, or the room itself."""
    index = int(world.rooms["channel"][room])
    if index == NO_INDEX or index >= len(world.channels):
        return f"room:{world.room_names[room]}"
    channel = world.channels[index]
    return f"channel:{channel.group}:{channel.port}"


def channel_keys(world: World) -> tuple[str, ...]:
    """The world's distinct room allocation keys, in room order: one group each."""
    return tuple(dict.fromkeys(channel_key(world, r) for r in range(len(world.rooms))))


def check_capacity(
    policy: AllocationPolicy, worlds: Iterable[tuple[str, World]], held_elsewhere: int = 0
) -> None:
    """Refuse, before anything is allocated, worlds that need more groups (one per distinct
    room channel, plus an update group each) than the range holds beside the
    `held_elsewhere` groups of worlds not served now: else the server runs out partway, or
    serves groups a wider range gave out before a restart."""
    needed = 0
    for world_id, world in worlds:
        own = 1 + len(channel_keys(world))
        needed += own
        if held_elsewhere + needed > policy.capacity:
            others = needed - own
            before = f" besides the {others} the worlds before it take" if others else ""
            raise AllocationError(
                f"world {world_id!r} has {len(world.rooms)} rooms on {own - 1} channels, which "
                f"need {own} multicast groups with its update group{before}, but the range "
                f"{policy.network} holds {policy.capacity}{_held_note(held_elsewhere)} "
                "(give a wider --mcast-range, or network in the file)"
            )


def _held_note(held: int) -> str:
    if not held:
        return ""
    return f", {held} of them kept for worlds not served now (their files are gone or did not load)"


def requested(key: str) -> Channel | None:
    if not key.startswith("channel:"):
        return None
    group, port = key.removeprefix("channel:").rsplit(":", 1)
    return Channel(group, int(port))


class Allocator:
    """The server's allocation table, in memory: extended as worlds are hosted or edited, and
    released as they stop using a key. `freed` holds when groups were last released (the
    store's), `clock` the time that quarantine is measured against."""

    def __init__(
        self,
        policy: AllocationPolicy,
        existing: Iterable[Allocation] = (),
        freed: Mapping[str, float] | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.policy = policy
        self.clock = clock
        self._served: dict[str, dict[str, Allocation]] = {}  # world -> key -> in force
        self._unfit: dict[str, dict[str, Allocation]] = {}  # persisted, but not allowed now
        # The one (world, key) holding each group of the range: a group carries one channel's
        # port run, whatever its base.
        self._holders: dict[str, tuple[str, str]] = {}
        self._freed: dict[str, float] = {}  # group -> when it was released (Unix time)
        for allocation in existing:
            if self._fits(allocation):
                self._remember(allocation)
                continue
            self._unfit.setdefault(allocation.world, {})[allocation.key] = allocation
            if policy.holds(allocation.group):  # kept for its key, with the policy's port
                self._holders[allocation.group] = (allocation.world, allocation.key)
        self._freed.update((g, at) for g, at in (freed or {}).items() if g not in self._holders)

    def _port_for(self, key: str, group: str) -> int:
        """The port an allocation of `key` on `group` gets: its request's, if it is the
        request granted, else the policy's for its kind."""
        request = requested(key)
        if request is not None and request.is_valid() and request.group == group:
            return request.port
        return self.policy.update_port if key == UPDATES_KEY else self.policy.room_port

    def _fits(self, allocation: Allocation) -> bool:
        return self.policy.holds(allocation.group) and allocation.port == self._port_for(
            allocation.key, allocation.group
        )

    def superseded(self, allocation: Allocation) -> Allocation | None:
        """The persisted allocation of the same key that `allocation` replaced, if any."""
        return self._unfit.get(allocation.world, {}).get(allocation.key)

    def _remember(self, allocation: Allocation) -> Allocation:
        self._served.setdefault(allocation.world, {})[allocation.key] = allocation
        self._holders[allocation.group] = (allocation.world, allocation.key)
        self._freed.pop(allocation.group, None)
        return allocation

    def lookup(self, world_id: str, key: str) -> Allocation | None:
        return self._served.get(world_id, {}).get(key)

    def allocate_world(self, world_id: str, world: World) -> list[Allocation]:
        return self.allocate_worlds([(world_id, world)])

    def allocate_worlds(self, worlds: Iterable[tuple[str, World]]) -> list[Allocation]:
        """Allocate whatever the worlds need that they do not have yet; returns the new ones."""
        fresh = self.plan(worlds)
        self.commit(fresh)
        return fresh

    def plan(self, worlds: Iterable[tuple[str, World]]) -> list[Allocation]:
        """The allocations the worlds need that they do not have yet, without making them;
        AllocationError, with nothing changed, if the range has too few free groups left
        (QuarantineWait if enough are in quarantine to be free later).
        Every grantable request is honoured before anything is allocated freely, so a free
        allocation never takes a group some world asks for. Groups the worlds are about to
        stop using are still taken: they are released only once the change is durable. Groups
        in quarantine are taken too, requested or not."""
        missing = [
            (world_id, key, requested(key))
            for world_id, world in worlds
            for key in (UPDATES_KEY, *channel_keys(world))
            if self.lookup(world_id, key) is None
        ]
        quarantined = self.quarantined()
        taken = set(self._holders) | quarantined.keys()
        chosen: dict[tuple[str, str], Allocation] = {}

        def take(world_id: str, key: str, group: str) -> None:
            chosen[world_id, key] = Allocation(world_id, key, group, self._port_for(key, group))
            taken.add(group)

        for world_id, key, _ in missing:  # a group in range keeps its key; only its port moves
            unfit = self._unfit.get(world_id, {}).get(key)
            if unfit is not None and self.policy.holds(unfit.group):
                take(world_id, key, unfit.group)
        for world_id, key, request in missing:
            if (world_id, key) not in chosen and self._grantable(request, taken):
                take(world_id, key, request.group)
        unplaced = [(w, k) for w, k, _ in missing if (w, k) not in chosen]
        free = self._free_groups(taken, len(unplaced), quarantined)
        for (world_id, key), group in zip(unplaced, free, strict=True):
            take(world_id, key, group)
        return list(chosen.values())

    def commit(self, fresh: Iterable[Allocation]) -> None:
        """Make planned allocations (persisted first: they are used once made)."""
        for allocation in fresh:
            self._remember(allocation)

    def unused(self, world_id: str, world: World) -> list[Allocation]:
        """The persisted allocations of `world_id` (as the store holds them) whose keys
        `world` no longer uses: a room moved to another channel, or removed."""
        used = {UPDATES_KEY, *channel_keys(world)}
        rows = {**self._unfit.get(world_id, {}), **self._served.get(world_id, {})}
        return [allocation for key, allocation in rows.items() if key not in used]

    def release(self, allocations: Iterable[Allocation], at: float | None = None) -> None:
        """Forget allocations (deleted from the store first, as freed `at`, now by default),
        so their groups are free once their quarantine is over."""
        at = self.clock() if at is None else at
        for allocation in allocations:
            world, key = allocation.world, allocation.key
            self._served.get(world, {}).pop(key, None)
            self._unfit.get(world, {}).pop(key, None)
            if self._holders.get(allocation.group) == (world, key):
                del self._holders[allocation.group]
                self._freed[allocation.group] = at

    def quarantined(self) -> dict[str, float]:
        """The groups of the range in quarantine now, with when each is free again."""
        now, span = self.clock(), self.policy.quarantine
        # A freed time ahead of the clock is brought back to it, once (else it would slide);
        # groups whose quarantine is over, or outside the range, are free and forgotten here.
        clamped = ((group, min(at, now)) for group, at in self._freed.items())
        self._freed = {g: at for g, at in clamped if at + span > now and self.policy.holds(g)}
        return {group: at + span for group, at in self._freed.items()}

    def held_apart_from(self, world_ids: Collection[str]) -> int:
        """How many groups of the range are held by worlds other than `world_ids`."""
        return sum(1 for world, _ in self._holders.values() if world not in world_ids)

    def _grantable(self, request: Channel | None, taken: set[str]) -> bool:
        if request is None or not request.is_valid():
            return False
        return self.policy.holds(request.group) and request.group not in taken

    def _free_groups(
        self, taken: set[str], count: int, quarantined: Mapping[str, float]
    ) -> list[str]:
        """The first `count` groups of the range not in `taken`, lowest first."""
        network = self.policy.network
        free = self.policy.capacity - sum(1 for group in taken if self.policy.holds(group))
        if count > free:
            message = (
                f"the multicast range {network} is full: {count} more groups needed, "
                f"only {free} of its {self.policy.capacity} left"
                f"{self._quarantine_note(quarantined)}"
            )
            if count > free + len(quarantined):
                raise AllocationError(message)
            soonest = sorted(quarantined, key=lambda g: (quarantined[g], g))[: count - free]
            raise QuarantineWait(message, tuple(soonest), quarantined[soonest[-1]])
        groups: list[str] = []
        address = int(network.network_address) + 1
        while len(groups) < count:
            group = str(ipaddress.IPv4Address(address))
            if group not in taken:
                groups.append(group)
            address += 1
        return groups

    def _quarantine_note(self, quarantined: Mapping[str, float]) -> str:
        if not quarantined:
            return ""
        first = min(quarantined.values())
        wait = math.ceil(max(first - self.clock(), 0.0))
        return (
            f" ({len(quarantined)} more are in quarantine for {self.policy.quarantine:g} s "
            f"after being freed; the first is free again in {wait} s, at {utc(first)})"
        )

    def room_channel(self, world_id: str, world: World, room: int) -> Channel:
        allocation = self._served[world_id][channel_key(world, room)]
        return Channel(allocation.group, allocation.port)

    def update_channel(self, world_id: str) -> Channel:
        allocation = self._served[world_id][UPDATES_KEY]
        return Channel(allocation.group, allocation.port)


def utc(at: float) -> str:
    """A Unix time as the operator reads it: ISO 8601 in UTC, rounded up to the second (a
    group named free at a time is free by then)."""
    return datetime.fromtimestamp(math.ceil(at), UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
