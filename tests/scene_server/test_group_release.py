"""`cuvr-scene-server --list-groups` and `--release-groups WORLD` on real state files: the
groups held per world, a gone world's released (into quarantine) so a new world can have them,
a served world's refused in one line, and a running server or a locked file never corrupted."""

from __future__ import annotations

import re
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import aiohttp

from protocol import scene
from scene_server.library import single_usdc
from scene_server.store import StateStore
from tests.scene_server.conftest import closets, gallery_world
from tests.scene_server.test_hostile_start import assert_one_line, start
from tests.scene_server.test_server_operations import OWNER, _put
from tests.scene_server.test_server_process import _post, manifest_and_journal, run
from tools.demo import free_port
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


def _rows(state: Path, world: str) -> dict[str, list[tuple]]:
    db = sqlite3.connect(state)
    try:
        return {
            table: db.execute(f"SELECT * FROM {table} WHERE world=?", (world,)).fetchall()
            for table in ("edits", "snapshots", "allocations")
        }
    finally:
        db.close()


def test_a_released_worlds_journal_is_archived_and_its_id_can_be_uploaded_again(
    gallery_dir, tmp_path, server_process
):
    state, port = tmp_path / "state.sqlite", free_port()
    config = tmp_path / "server.toml"
    config.write_text(
        f'worlds_dir = "{gallery_dir}"\nstate_path = "{state}"\nlisten = "127.0.0.1:{port}"\n'
        f'network = "{RANGE}"\nmcast_quarantine = 0.0\ncompact_every = 2\n'
        f'tokens = [{{ token = "{OWNER}", role = "owner" }}]\n'
    )
    serve = [sys.executable, "-m", "tools.server_cli", "--config", str(config)]
    save_world(gallery_world("twin"), gallery_dir / "twin.usda")
    server = server_process.command(serve, port)

    async def edit_twin():
        async with aiohttp.ClientSession() as session:
            for k in range(3):  # a snapshot after the second
                ops = [scene.SetHeights(0, 0.0, 3.0 + k / 10)]
                assert (await _post(session, server.url, "twin", ops, token=OWNER))[0] == 200

    run(edit_twin())
    server.kill(signal.SIGTERM)
    for part in gallery_dir.glob("twin.*"):
        part.unlink()
    history = _rows(state, "twin")
    snapshots = sorted((tmp_path / "state-snapshots").glob("twin-*"))
    assert len(history["edits"]) == 3 and len(history["snapshots"]) == 1 and snapshots
    contents = {path.name: path.read_bytes() for path in snapshots}
    upload = single_usdc(gallery_world("twin").with_changes(name="a new twin"))

    async def put_twin(url: str):
        async with aiohttp.ClientSession() as session:
            return await _put(session, url, "twin", upload)

    # Refused while the old world's journal is there, naming it and the command to run.
    server = server_process.command(serve, port)
    status, body = run(put_twin(server.url))
    server.kill(signal.SIGTERM)
    assert status == 409, body
    for words in ("to version 3", str(state), "twin-2.usdc", "--release-groups twin"):
        assert words in body["error"], body
    assert _rows(state, "twin") == history

    # An archive that cannot be written (here a file where its folder goes) changes nothing.
    (tmp_path / "state-archive").write_text("in the way")
    blocked = start("--config", config, "--release-groups", "twin")
    assert_one_line(blocked, "could not archive world 'twin'", "nothing was released or deleted")
    assert _rows(state, "twin") == history and all(path.exists() for path in snapshots)
    (tmp_path / "state-archive").unlink()

    released = start("--config", config, "--release-groups", "twin")
    assert released.returncode == 0, released.stderr
    (named,) = re.findall(r"archived its journal \(3 edits\) and 2 snapshot files into (\S+);",
                          released.stdout)  # fmt: skip
    archive = Path(named)
    assert archive.parent == tmp_path / "state-archive" and archive.name.startswith("twin-")
    assert _rows(archive / "journal.sqlite", "twin") == history  # every row, byte for byte
    assert {p.name: p.read_bytes() for p in archive.glob("twin-*")} == contents
    assert not any(path.exists() for path in snapshots)
    assert _rows(state, "twin") == {"edits": [], "snapshots": [], "allocations": []}

    server = server_process.command(serve, port)
    status, created = run(put_twin(server.url))
    assert status == 201 and created["world"] == "twin" and created["version"] == 0, created
    manifest, journal = manifest_and_journal(server.url, "twin")
    server.kill(signal.SIGTERM)
    assert journal == [] and manifest.version == 0
    again = start("--config", config, "--release-groups", "twin")
    assert_one_line(again, "'twin' is served")
