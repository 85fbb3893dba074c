"""The operator's view of the multicast groups in a state file: who holds which, which are in
quarantine, and releasing those of a world that is gone for good (its journal and snapshots
archived, so that its id can be used again).

Meant for a state file no server is running on. Against a running one SQLite serialises the
writes (a release waits for the server's transaction, up to the store's lock timeout, then
fails with nothing changed), so the file is never corrupted; the running server keeps treating
released groups as held until it restarts, so nothing it serves is handed out twice.
"""

from __future__ import annotations

import re
import shutil
import sqlite3
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from scene_server.allocation import Allocator
from scene_server.config import ConfigError, ServerConfig
from scene_server.library import world_files, world_id_for
from scene_server.store import Allocation, StateStore

ARCHIVED_JOURNAL = "journal.sqlite"  # in an archive folder: the world's rows, as a state file


class ReleaseRefused(Exception):
    """The named world may not be released (it is served, or has nothing to release), or
    its history could not be archived (then nothing changed)."""


@dataclass(frozen=True)
class Release:
    allocations: tuple[Allocation, ...]  # freed, now in quarantine
    archive: Path | None  # the folder its journal and snapshots went to, if it had any
    edits: int  # journal entries archived
    snapshots: tuple[str, ...]  # snapshot file names archived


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


def release_world(config: ServerConfig, world_id: str) -> Release:
    """Delete every allocation of `world_id`, a world not in the worlds directory; its groups
    go into quarantine from now, like any freed group. Its journal and snapshots, if any, move
    into a new archive folder first (deleted from the state file only once copied), so the id
    can be used by a new world and nothing is lost. Returns what was released and archived."""
    if world_id in configured_worlds(config):
        raise ReleaseRefused(
            f"world {world_id!r} is served from {config.worlds_dir} (its file is there); "
            "its groups stay, remove its file first"
        )
    store = open_existing(config)
    try:
        held = tuple(a for a in store.allocations() if a.world == world_id)
        snapshots = snapshot_files(config, store, world_id)
        history = bool(store.last_seq(world_id) or store.snapshot(world_id) or snapshots)
        if not held and not history:
            holders = sorted({a.world for a in store.allocations()})
            raise ReleaseRefused(
                f"world {world_id!r} holds no groups and has no journal in {config.state_path} "
                f"(worlds holding groups: {', '.join(holders) or 'none'})"
            )
        archive, edits = None, 0
        if history:
            archive = archive_folder(config, world_id)
            edits = _archive(store, world_id, snapshots, archive)
        store.forget_world(world_id, held, time.time())
    finally:
        store.close()
    for path in snapshots:  # copied into the archive, and no row names them now
        path.unlink(missing_ok=True)
    return Release(held, archive, edits, tuple(p.name for p in snapshots))


def snapshot_files(config: ServerConfig, store: StateStore, world_id: str) -> list[Path]:
    """`world_id`'s snapshot files: every version's in the snapshot folder (with its rooms
    layer), and the one the state file names wherever it is."""
    name = re.compile(re.escape(world_id) + r"-\d+(\.rooms)?\.usd[ac]?")
    folder = config.snapshot_dir
    found = sorted(p for p in folder.iterdir() if name.fullmatch(p.name)) if folder.is_dir() else []
    named = store.snapshot(world_id)
    if named is not None and named[1].is_file() and named[1] not in found:
        found.append(named[1])
    return found


def archive_folder(config: ServerConfig, world_id: str) -> Path:
    """A new folder beside the state file for `world_id`'s history, named by the time now."""
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    return config.state_path.parent / f"{config.state_path.stem}-archive" / f"{world_id}-{stamp}"


def _archive(store: StateStore, world_id: str, snapshots: list[Path], archive: Path) -> int:
    """Copy the world's rows and snapshot files into `archive`; on failure nothing in the
    state file has changed yet, and the error says so."""
    try:
        archive.mkdir(parents=True)
        edits = store.copy_world(world_id, archive / ARCHIVED_JOURNAL)
        for path in snapshots:
            shutil.copy2(path, archive / path.name)
    except (OSError, sqlite3.Error) as error:
        raise ReleaseRefused(
            f"could not archive world {world_id!r} into {archive}: {error}; nothing was "
            "released or deleted (fix that, remove the folder, and run it again)"
        ) from None
    return edits
