"""The operator's view of the multicast groups in a state file: who holds which, which are in
quarantine, and releasing those of a world that is gone for good.

Meant for a state file no server is running on. Against a running one SQLite serialises the
writes (a release waits for the server's transaction, up to the store's lock timeout, then
fails with nothing changed), so the file is never corrupted; the running server keeps treating
released groups as held until it restarts, so nothing it serves is handed out twice.
"""

from __future__ import annotations

from dataclasses import dataclass

from scene_server.allocation import Allocator
from scene_server.config import ConfigError, ServerConfig
from scene_server.library import world_files, world_id_for
from scene_server.store import Allocation, StateStore


class ReleaseRefused(Exception):
    """The named world's groups may not be released (it is served, or holds none)."""


@dataclass(frozen=True)
class WorldGroups:
    world: str
    served: bool  # a file of this world is in the worlds directory, so a start serves it
    allocations: tuple[Allocation, ...]


@dataclass(frozen=True)
class GroupTable:
    worlds: tuple[WorldGroups, ...]  # by world id
    quarantined: tuple[tuple[str, float], ...]  # (group, when it is free again), soonest first


def configured_worlds(config: ServerConfig) -> set[str]:
    """The ids a server started with `config` would host (by file name; nothing is loaded)."""
    return {world_id_for(path) for path in world_files(config.worlds_dir)}


def open_existing(config: ServerConfig) -> StateStore:
    """The state file, which must exist: opening a missing one would create an empty one."""
    if not config.state_path.is_file():
        raise ConfigError(f"state file {config.state_path} does not exist (give --state)")
    return StateStore(config.state_path)


def group_table(config: ServerConfig) -> GroupTable:
    store = open_existing(config)
    try:
        allocator = Allocator(config.allocation_policy, (), store.freed())
        rows = store.allocations()
    finally:
        store.close()
    served = configured_worlds(config)
    by_world: dict[str, list[Allocation]] = {}
    for row in rows:
        by_world.setdefault(row.world, []).append(row)
    worlds = tuple(
        WorldGroups(world, world in served, tuple(sorted(held, key=lambda a: a.key)))
        for world, held in sorted(by_world.items())
    )
    waiting = sorted(allocator.quarantined().items(), key=lambda item: (item[1], item[0]))
    return GroupTable(worlds, tuple(waiting))


def release_world(config: ServerConfig, world_id: str) -> list[Allocation]:
    """Delete every allocation of `world_id`, a world not in the worlds directory; its groups
    go into quarantine from now, like any freed group. Returns what was released."""
    if world_id in configured_worlds(config):
        raise ReleaseRefused(
            f"world {world_id!r} is served from {config.worlds_dir} (its file is there); "
            "its groups stay, remove its file first"
        )
    store = open_existing(config)
    try:
        held = [a for a in store.allocations() if a.world == world_id]
        if not held:
            holders = sorted({a.world for a in store.allocations()})
            raise ReleaseRefused(
                f"world {world_id!r} holds no groups in {config.state_path} "
                f"(worlds holding groups: {', '.join(holders) or 'none'})"
            )
        store.free_allocations(held)
    finally:
        store.close()
    return held
