"""`cuvr-scene-server --list-groups` and `--release-groups WORLD` on real state files: the
groups held per world, a gone world's released (into quarantine) so a new world can have them,
a served world's refused in one line, and a running server or a locked file never corrupted."""

from __future__ import annotations

import signal
import sqlite3
import subprocess
from pathlib import Path

import aiohttp

from scene_server.store import StateStore
from tests.scene_server.conftest import closets, gallery_world
from tests.scene_server.test_hostile_start import assert_one_line, start
from tests.scene_server.test_server_process import _post, run
from worlds.usd_store import save_world

RANGE = "239.255.253.0/28"  # 14 groups: the gallery's seven and a twin's; this file's only


def _held(state: Path) -> dict[str, set[tuple[str, int, str]]]:
    store = StateStore(state)
    try:
        rows = store.allocations()
    finally:
        store.close()
    held: dict[str, set[tuple[str, int, str]]] = {}
    for a in rows:
        held.setdefault(a.world, set()).add((a.group, a.port, a.key))
    return held


def _freed(state: Path) -> set[str]:
    store = StateStore(state)
    try:
        return set(store.freed())
    finally:
        store.close()


def _cli(worlds: Path, state: Path, *flags: str) -> subprocess.CompletedProcess:
    return start("--worlds", worlds, "--state", state, "--mcast-range", RANGE, *flags)


def _listed(out: str) -> dict[str, set[tuple[str, int, str]]]:
    """The group lines of --list-groups, by the world line above them."""
    listed: dict[str, set[tuple[str, int, str]]] = {}
    world = ""
    for line in out.splitlines():
        if line.startswith("world "):
            world = line.split()[1]
            listed[world] = set()
        elif line.startswith("  ") and world:
            address, key = line.split()
            group, port = address.rsplit(":", 1)
            listed[world].add((group, int(port), key))
        else:
            world = ""
    return listed


def _serve_twins(gallery_dir: Path, tmp_path: Path, server_process) -> tuple[Path, Path]:
    """Serve the gallery and its twin once, then take the twin's file away for good."""
    state = tmp_path / "state.sqlite"
    save_world(gallery_world("twin"), gallery_dir / "twin.usda")
    server_process(gallery_dir, "--mcast-range", RANGE, state=state).kill(signal.SIGTERM)
    for part in gallery_dir.glob("twin.*"):
        part.unlink()
    return gallery_dir, state


def test_a_gone_worlds_groups_are_listed_released_and_reused(gallery_dir, tmp_path, server_process):
    worlds, state = _serve_twins(gallery_dir, tmp_path, server_process)
    before = _held(state)
    listing = _cli(worlds, state, "--list-groups")
    assert listing.returncode == 0, listing.stderr
    assert _listed(listing.stdout) == before and set(before) == {"gallery", "twin"}
    assert "world gallery (served: its file is in the worlds directory): 7 groups" in listing.stdout
    assert "world twin (not served): 7 groups" in listing.stdout
    assert "quarantine: 0 groups" in listing.stdout

    assert_one_line(_cli(worlds, state, "--release-groups", "gallery"), "'gallery' is served")
    assert_one_line(_cli(worlds, state, "--release-groups", "nobody"),
                    "'nobody' holds no groups", "gallery, twin")  # fmt: skip
    missing = start("--worlds", worlds, "--state", tmp_path / "none.sqlite", "--list-groups")
    assert_one_line(missing, "none.sqlite does not exist")
    assert not (tmp_path / "none.sqlite").exists()
    assert _held(state) == before  # nothing refused changed anything

    released = _cli(worlds, state, "--release-groups", "twin")
    assert released.returncode == 0, released.stderr
    assert "released 7 groups of world 'twin'; they are in quarantine for 60 s" in released.stdout
    assert _held(state) == {"gallery": before["gallery"]}
    twin_groups = {group for group, _, _ in before["twin"]}
    assert _freed(state) == twin_groups
    again = _cli(worlds, state, "--list-groups")
    assert _listed(again.stdout) == {"gallery": before["gallery"]}
    assert "quarantine: 7 groups" in again.stdout

    # A new world fits the range only with the twin's groups: in a quarantine longer than a
    # start waits they are not free yet; without one they are, and it gets them.
    save_world(gallery_world("other"), worlds / "other.usda")
    flags = ("--worlds", worlds, "--state", state, "--listen", "127.0.0.1:0")
    waiting = start(*flags, "--mcast-range", RANGE, "--mcast-quarantine", "3600")
    assert_one_line(waiting, f"{RANGE} is full", "7 more are in quarantine for 3600 s")
    server = server_process(worlds, "--mcast-range", RANGE, "--mcast-quarantine", "0", state=state)
    server.kill(signal.SIGTERM)
    held = _held(state)
    assert held["gallery"] == before["gallery"]
    assert {group for group, _, _ in held["other"]} == twin_groups and _freed(state) == set()


def test_a_release_beside_a_running_server_or_a_lock_corrupts_nothing(
    gallery_dir, tmp_path, server_process
):
    worlds, state = _serve_twins(gallery_dir, tmp_path, server_process)
    before = _held(state)
    server = server_process(worlds, "--mcast-range", RANGE, state=state)

    # Another writer holds the file: the release waits for it, then gives up, changing nothing.
    blocker = sqlite3.connect(state, isolation_level=None)
    blocker.execute("BEGIN EXCLUSIVE")
    try:
        locked = _cli(worlds, state, "--release-groups", "twin")
    finally:
        blocker.execute("ROLLBACK")
        blocker.close()
    assert_one_line(locked, "database is locked", "running server perhaps")
    assert _held(state) == before

    released = _cli(worlds, state, "--release-groups", "twin")
    assert released.returncode == 0, released.stderr
    # The running server still counts the twin's groups as held until it restarts: a new
    # room finds the range full rather than a group it may still think in use.
    room = len(gallery_world().rooms)

    async def add_room():
        async with aiohttp.ClientSession() as session:
            return await _post(session, server.url, "gallery", closets(room, 1))

    status, body = run(add_room())
    assert status == 409 and f"{RANGE} is full" in body["error"], body
    server.kill(signal.SIGTERM)
    check = sqlite3.connect(state)
    assert check.execute("PRAGMA integrity_check").fetchone() == ("ok",)
    check.close()
    assert _held(state) == {"gallery": before["gallery"]}
