"""Groups given back: a real `cuvr-scene-server` frees the allocation of a channel key its world
stops using (a room moved to another channel, or removed), once, and only after the edit is
journaled, so a crash never frees a group a room still uses."""

from __future__ import annotations

import asyncio
import functools
import ipaddress
import json
import random
import signal
import sqlite3
import time
from pathlib import Path

import aiohttp
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from protocol import scene
from protocol.edit_batch import decode_batch, encode_batch
from scene_server.allocation import UPDATES_KEY, channel_key, channel_keys
from scene_server.edits import apply_operations
from scene_server.library import single_usdc
from scene_server.server import SIGNING_KEY_SETTING
from scene_server.store import Allocation, JournalEntry, StateStore
from tests.scene_server.conftest import ServerProcess, closets, gallery_world
from tests.scene_server.test_server_operations import OWNER, _put
from tests.scene_server.test_server_process import (
    _manifest,
    _mcast_range,
    _post,
    manifest_and_journal,
    run,
)
from worlds.usd_store import save_world


def _rows(state: Path, world: str) -> dict[str, Allocation]:
    """The allocation rows of `world` in the state file, by key."""
    store = StateStore(state)
    try:
        return {a.key: a for a in store.allocations() if a.world == world}
    finally:
        store.close()


def _in_force(manifest: scene.Manifest) -> set[tuple[str, int]]:
    channels = [room.channel for room in manifest.rooms] + [manifest.update_group]
    return {(c.group, c.port) for c in channels}


def assert_allocated_exactly(rows: dict[str, Allocation], manifest: scene.Manifest) -> None:
    """Every channel in force has its row, and no other row is left."""
    groups = [(a.group, a.port) for a in rows.values()]
    assert set(groups) == _in_force(manifest) and len(groups) == len(set(groups)), rows


def _freed(server: ServerProcess) -> list[tuple[str, str, str, int]]:
    lines = (json.loads(line) for line in server.log.read_text().splitlines())
    return [(e["world"], e["key"], e["group"], e["port"]) for e in lines
            if e["event"] == "channel freed"]  # fmt: skip


def _request_key(world, room: int) -> tuple[str, tuple[str, int]]:
    """A room's allocation key and the group and port it asks for."""
    channel = world.channels[int(world.rooms["channel"][room])]
    return channel_key(world, room), (channel.group, channel.port)


def _channels(manifest: scene.Manifest) -> dict[str, tuple[str, int]]:
    return {room.name: (room.channel.group, room.channel.port) for room in manifest.rooms}


def test_a_moved_or_removed_room_frees_its_group_once_for_others_to_take(
    gallery_dir, gallery, server_process, tmp_path
):
    network = ipaddress.IPv4Network("239.255.1.0/24")  # the gallery's requests lie inside it
    # Freed groups handed out again at once (no quarantine: test_quarantine has that).
    flags = ("--mcast-range", str(network), "--mcast-quarantine", "0")
    state = tmp_path / "state.sqlite"
    north, hidden_a = gallery.room_names.index("north"), gallery.room_names.index("hidden_a")
    (moved_key, moved), (removed_key, removed) = (
        _request_key(gallery, r) for r in (north, hidden_a)
    )
    target = str(network[200])  # nothing asks for it
    closet = len(gallery.rooms) - 1  # the room after the gallery's, once hidden_a is gone
    server = server_process(gallery_dir, *flags, state=state)

    async def edit():
        async with aiohttp.ClientSession() as session:
            post = functools.partial(_post, session, server.url, "gallery")
            replies = [
                await post([scene.SetChannel(north, target, 50000)]),
                await post([scene.RemoveRoom(hidden_a)]),
                # A new room asking for the group north gave back gets it.
                await post([*closets(closet, 1), scene.SetChannel(closet, *moved)]),
            ]
            return replies, await _manifest(session, server.url, "gallery")

    replies, manifest = run(edit())
    assert [status for status, _ in replies] == [200, 200, 200], replies
    channels = _channels(manifest)
    assert channels["north"] == (target, 50000) and "hidden_a" not in channels
    assert channels[f"closet{closet}"] == moved
    server.kill(signal.SIGTERM)
    assert _freed(server) == [("gallery", moved_key, *moved), ("gallery", removed_key, *removed)]
    assert_allocated_exactly(_rows(state, "gallery"), manifest)

    # Restarted beside a new world asking for the gallery's own groups: the removed room's
    # is free, so its twin gets it; the moved room's is the closet's now. Nothing is freed
    # twice, and the gallery keeps every channel it had.
    save_world(gallery.with_changes(name="copy"), gallery_dir / "copy.usda")
    again = server_process(gallery_dir, *flags, state=state)

    async def fetch():
        async with aiohttp.ClientSession() as session:
            return [await _manifest(session, again.url, w) for w in ("gallery", "copy")]

    kept, copy = run(fetch())
    again.kill(signal.SIGTERM)
    assert _channels(kept) == channels and kept.update_group == manifest.update_group
    twin = _channels(copy)
    assert twin["hidden_a"] == removed and twin["north"] != moved
    assert _freed(again) == []
    assert_allocated_exactly(_rows(state, "gallery"), kept)
    assert_allocated_exactly(_rows(state, "copy"), copy)


def test_a_crash_between_the_journal_and_the_free_leaves_a_row_the_restart_frees(
    gallery_dir, gallery, server_process, tmp_path
):
    flags = _mcast_range()
    state = tmp_path / "state.sqlite"
    server_process(gallery_dir, *flags, state=state).kill(signal.SIGTERM)
    # What a crash right after the journal's commit leaves: the edit journaled as the server
    # signs it, every allocation row as it was.
    north = gallery.room_names.index("north")
    old_key, _ = _request_key(gallery, north)
    batch = encode_batch([scene.SetChannel(north, "239.254.0.1", 50000)])
    before = _rows(state, "gallery")
    store = StateStore(state)
    signer = Ed25519PrivateKey.from_private_bytes(store.setting(SIGNING_KEY_SETTING))
    signed = scene.encode_update(scene.SceneUpdate("gallery", 1, 1, decode_batch(batch)), signer)
    store.append_edit(JournalEntry("gallery", 1, batch, signed), time.time())
    store.close()

    restarted = server_process(gallery_dir, *flags, state=state)

    async def fetch():
        async with aiohttp.ClientSession() as session:
            return await _manifest(session, restarted.url, "gallery")

    manifest = run(fetch())
    restarted.kill(signal.SIGTERM)
    old = before[old_key]
    assert manifest.version == 1
    assert _freed(restarted) == [("gallery", old_key, old.group, old.port)]
    after = _rows(state, "gallery")
    assert_allocated_exactly(after, manifest)
    assert all(after[key] == row for key, row in before.items() if key != old_key)
    north_now = manifest.rooms[north].channel
    assert ipaddress.IPv4Address(north_now.group) in ipaddress.IPv4Network(flags[1])


def test_kill_9_among_acknowledged_moves_frees_nothing_in_use(
    gallery_dir, gallery, server_process, tmp_path
):
    flags = _mcast_range()
    network = ipaddress.IPv4Network(flags[1])
    state = tmp_path / "state.sqlite"
    server = server_process(gallery_dir, *flags, state=state)
    # Rooms hop among a few groups, so they come to share channels and part again, and
    # sometimes ask for one outside the range (a free group).
    choices = [str(network[100 + k]) for k in range(4)] + ["239.254.0.1"]
    rng = random.Random(6)
    moves = [scene.SetChannel(rng.randrange(len(gallery.rooms)), rng.choice(choices), 50000)
             for _ in range(150)]  # fmt: skip
    acknowledged: list[int] = []

    async def burst():
        async with aiohttp.ClientSession() as session:

            async def one(op: scene.SetChannel) -> None:
                try:
                    status, body = await _post(session, server.url, "gallery", [op])
                except (aiohttp.ClientError, json.JSONDecodeError):
                    return
                if status == 200:
                    acknowledged.append(body["seq"])

            tasks = [asyncio.create_task(one(op)) for op in moves]
            while len(acknowledged) < 15:
                await asyncio.sleep(0.002)
            server.kill(signal.SIGKILL)
            await asyncio.gather(*tasks)

    run(burst())
    before = _rows(state, "gallery")
    restarted = server_process(gallery_dir, *flags, state=state)
    manifest, batches = manifest_and_journal(restarted.url, "gallery")
    restarted.kill(signal.SIGTERM)
    world = gallery
    for ops in batches:
        world = apply_operations(world, ops)
    used = {UPDATES_KEY, *channel_keys(world)}
    assert manifest.version >= max(acknowledged)
    after = _rows(state, "gallery")
    assert set(after) == used
    assert_allocated_exactly(after, manifest)
    # What was allocated and is still used kept its group; only what is unused was freed.
    assert all(after[k] == row for k, row in before.items() if k in used)
    unused = sorted((a.world, a.key, a.group, a.port) for k, a in before.items() if k not in used)
    assert sorted(_freed(restarted)) == unused


def _deletes_fail(state: Path, failing: bool) -> None:
    """Make every delete of an allocation row fail for real, as a full disk would (or not)."""
    db = sqlite3.connect(state, isolation_level=None)
    try:
        db.execute("DROP TRIGGER IF EXISTS disk_full")
        if failing:
            db.execute(
                "CREATE TRIGGER disk_full BEFORE DELETE ON allocations "
                "BEGIN SELECT RAISE(ABORT, 'database or disk is full'); END"
            )
    finally:
        db.close()


def _events(server: ServerProcess, event: str) -> list[dict]:
    lines = (json.loads(line) for line in server.log.read_text().splitlines())
    return [e for e in lines if e["event"] == event]


def test_a_free_that_fails_after_the_journal_accepts_the_edit_and_frees_later(
    gallery_dir, gallery, server_process, tmp_path
):
    """The edit is durable once journaled, so a delete that fails after it must not turn it
    into a 500: it is accepted and broadcast, the failure is one line saying what to do, and
    the group stays held until the world's next edit (or the next start) frees it."""
    flags = _mcast_range()
    network = ipaddress.IPv4Network(flags[1])
    state = tmp_path / "state.sqlite"
    north, east = gallery.room_names.index("north"), gallery.room_names.index("east")
    server = server_process(gallery_dir, *flags, state=state)
    before = _rows(state, "gallery")
    _deletes_fail(state, True)

    async def edit(target, ops):
        async with aiohttp.ClientSession() as session:
            status, body = await _post(session, target.url, "gallery", ops)
            return status, body, await _manifest(session, target.url, "gallery")

    moved = scene.SetChannel(north, str(network[300]), 50000)
    status, body, manifest = run(edit(server, [moved]))
    assert (status, body["seq"]) == (200, 1), body
    assert manifest.version == 1 and _channels(manifest)["north"] == (moved.group, 50000)
    _, journal = manifest_and_journal(server.url, "gallery")
    assert journal == [(moved,)]
    north_key, _ = _request_key(gallery, north)
    (failed,) = _events(server, "channel free failed")
    old = before[north_key]
    assert failed["level"] == "error" and failed["groups"] == [f"{old.group}:{old.port}"]
    assert "database or disk is full" in failed["error"] and "next start" in failed["action"]
    assert _events(server, "request failed") == [] and _freed(server) == []
    assert _rows(state, "gallery")[north_key] == old  # still held, not lost

    # The next edit of the world retries the free, and it goes through now.
    _deletes_fail(state, False)
    status, _, manifest = run(edit(server, [scene.SetHeights(east, 0.0, 3.5)]))
    assert status == 200 and _freed(server) == [("gallery", north_key, old.group, old.port)]
    assert_allocated_exactly(_rows(state, "gallery"), manifest)

    # Failing again, and the server stopped before any edit retried: the start frees it.
    _deletes_fail(state, True)
    east_key, _ = _request_key(gallery, east)
    status, _, _ = run(edit(server, [scene.SetChannel(east, str(network[301]), 50000)]))
    assert status == 200 and len(_events(server, "channel free failed")) == 2
    server.kill(signal.SIGTERM)
    _deletes_fail(state, False)
    restarted = server_process(gallery_dir, *flags, state=state)
    manifest, _ = manifest_and_journal(restarted.url, "gallery")
    restarted.kill(signal.SIGTERM)
    gone = before[east_key]
    assert manifest.version == 3
    assert _freed(restarted) == [("gallery", east_key, gone.group, gone.port)]
    assert_allocated_exactly(_rows(state, "gallery"), manifest)


def test_an_edit_whose_new_group_cannot_be_saved_is_not_journaled(
    gallery_dir, gallery, server_process, tmp_path
):
    """The journal entry and the allocation it needs commit together: when the allocation
    cannot be written the edit is refused whole (not journaled without its group, which left
    the journal a version ahead of the server and refused every edit after it)."""
    flags = _mcast_range()
    state = tmp_path / "state.sqlite"
    server = server_process(gallery_dir, *flags, state=state)
    db = sqlite3.connect(state, isolation_level=None)
    db.execute(
        "CREATE TRIGGER disk_full BEFORE INSERT ON allocations "
        "BEGIN SELECT RAISE(ABORT, 'database or disk is full'); END"
    )
    moved = [scene.SetChannel(gallery.room_names.index("north"), "239.254.0.1", 50000)]

    async def edit():
        async with aiohttp.ClientSession() as session:
            return await _post(session, server.url, "gallery", moved)

    status, _ = run(edit())
    assert status == 500
    _, journal = manifest_and_journal(server.url, "gallery")
    assert journal == []
    db.execute("DROP TRIGGER disk_full")
    db.close()
    status, body = run(edit())
    assert (status, body["seq"]) == (200, 1), body
    manifest, journal = manifest_and_journal(server.url, "gallery")
    server.kill(signal.SIGTERM)
    assert journal == [tuple(moved)]
    assert_allocated_exactly(_rows(state, "gallery"), manifest)


def test_an_upload_whose_groups_cannot_be_saved_leaves_nothing_to_refuse_a_retry(
    gallery_dir, server_process, tmp_path
):
    """The uploaded world's allocations are saved before its file moves into the worlds
    directory: a failed save is a 500 with no file left behind, so the retry is accepted
    (not refused as 'exists' for a world that was never hosted)."""
    state = tmp_path / "state.sqlite"
    server = server_process(gallery_dir, *_mcast_range(), "--token", f"{OWNER}:owner", state=state)
    db = sqlite3.connect(state, isolation_level=None)
    db.execute(
        "CREATE TRIGGER disk_full BEFORE INSERT ON allocations "
        "BEGIN SELECT RAISE(ABORT, 'database or disk is full'); END"
    )
    upload = single_usdc(gallery_world("copy"))

    async def put():
        async with aiohttp.ClientSession() as session:
            return await _put(session, server.url, "copy", upload)

    status, _ = run(put())
    assert status == 500 and sorted(p.name for p in gallery_dir.glob("copy.*")) == []
    db.execute("DROP TRIGGER disk_full")
    db.close()
    status, created = run(put())
    server.kill(signal.SIGTERM)
    assert status == 201 and created["world"] == "copy", created
    assert (gallery_dir / "copy.usdc").is_file()
    assert_allocated_exactly(_rows(state, "copy"), scene.decode_manifest(json.dumps(created)))
