"""A real `cuvr-scene-server` process on loopback, driven over HTTP, WebSocket and multicast."""

from __future__ import annotations

import asyncio
import contextlib
import functools
import gzip
import ipaddress
import json
import math
import os
import random
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import aiohttp
import cv2
import numpy as np
import pytest

from client.net.assembly import assemble_partial
from protocol import sap, scene
from protocol.edit_batch import encode_batch
from protocol.multicast import join, open_receiver
from protocol.sdp import room_from_sdp
from scene_server.library import single_usdc
from tests.scene_server.conftest import closets
from worlds.chunks import assemble_world, decode_container, decode_texture
from worlds.compiled import compile_world
from worlds.synthetic import lattice_world
from worlds.usd_store import load_textures, load_world, save_world

EDITOR, VISITOR = "editor-token", "visitor-token"


def _mcast_range() -> list[str]:
    """A /20 of our own (MAP12 has 1,661 rooms), so tests running side by side never hear
    each other's updates."""
    return ["--mcast-range", f"239.255.{16 * random.randint(4, 14)}.0/20"]


def run(coroutine):
    return asyncio.run(asyncio.wait_for(coroutine, 120))


async def _manifest(session: aiohttp.ClientSession, url: str, world: str) -> scene.Manifest:
    async with session.get(f"{url}/worlds/{world}") as reply:
        assert reply.status == 200
        return scene.decode_manifest(await reply.read())


async def _stream(url: str, world: str, pose: scene.PoseUpdate, have=()) -> list[scene.Chunk]:
    """Every chunk the server pushes, in order, until it says Done."""
    chunks = []
    stream = f"{url}/worlds/{world}/stream"
    async with aiohttp.ClientSession() as session, session.ws_connect(stream, max_msg_size=0) as ws:
        await ws.send_str(scene.encode_text_frame(scene.Hello(world, tuple(have))))
        await ws.send_str(scene.encode_text_frame(pose))
        async for message in ws:
            frame = scene.decode_server_frame(message.data)
            if isinstance(frame, scene.Chunk):
                chunks.append(frame)
            elif isinstance(frame, scene.Done):
                return chunks
            elif isinstance(frame, scene.Error):
                raise AssertionError(frame.message)
    raise AssertionError("stream closed before Done")


def manifest_and_journal(url: str, world: str) -> tuple[scene.Manifest, list[tuple[scene.Op, ...]]]:
    """A server's manifest of `world` and every batch its journal holds, signatures checked."""

    async def fetch():
        async with aiohttp.ClientSession() as session:
            manifest = await _manifest(session, url, world)
            async with session.get(f"{url}/worlds/{world}/updates?since=0") as reply:
                return manifest, await reply.json()

    manifest, journal = run(fetch())
    key = scene.public_key_from_hex(manifest.server_key)
    return manifest, [scene.decode_update(bytes.fromhex(h), key).ops for h in journal["updates"]]


def _spawn_pose(manifest: scene.Manifest) -> scene.PoseUpdate:
    spawn = manifest.spawns[0]
    return scene.PoseUpdate(spawn.x, spawn.y, spawn.z, spawn.yaw, math.radians(90), spawn.room)


async def _post(session, url: str, world: str, ops, token: str | None = EDITOR, raw=None):
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    body = raw if raw is not None else encode_batch(ops)
    async with session.post(f"{url}/worlds/{world}/edits", data=body, headers=headers) as reply:
        text = await reply.text()
        return reply.status, json.loads(text) if reply.content_type == "application/json" else text


# -- streaming ---------------------------------------------------------------------------------


@pytest.mark.slow
def test_streamed_freedoom_map_reassembles_to_the_servers_world(doom_dir, server_process):
    server = server_process(doom_dir, *_mcast_range())

    async def fetch():
        async with aiohttp.ClientSession() as session:
            manifest = await _manifest(session, server.url, "map12")
        return manifest, await _stream(server.url, "map12", _spawn_pose(manifest))

    manifest, chunks = run(fetch())
    by_kind: dict[scene.ChunkKind, list[scene.Chunk]] = {}
    for chunk in chunks:
        by_kind.setdefault(chunk.ref.kind, []).append(chunk)
    assert {c.ref.id for c in chunks} == {c.id for c in manifest.chunks}
    assert len(chunks) == len(manifest.chunks)  # nothing twice
    rooms = sorted(by_kind[scene.ChunkKind.ROOM], key=lambda c: decode_container(c.data)[0]["room"])
    world = assemble_world(
        by_kind[scene.ChunkKind.WORLD][0].data,
        [c.data for c in rooms],
        [c.data for c in by_kind.get(scene.ChunkKind.EXHIBIT, [])],
    )
    # The server's world, read independently from its file.
    source = load_world(doom_dir / "map12.usdc")
    for name in ("vertices", "walls", "rooms", "things"):
        np.testing.assert_array_equal(getattr(world, name), getattr(source, name), err_msg=name)
    assert world.room_names == source.room_names and world.textures == source.textures
    assert world.channels == source.channels
    # Every texture at every level matches the mip chain of the source's own images.
    mips = compile_world(source, load_textures(source, doom_dir / "map12.usdc")).mips
    names = source.texture_names
    for chunk in by_kind[scene.ChunkKind.TEXTURE_MIP]:
        texture = names.index(chunk.ref.name)
        row = mips.levels[mips.first_level[texture] + chunk.ref.level]
        offset, w, h = int(row["offset"]), int(row["width"]), int(row["height"])
        expected = mips.texels[offset : offset + w * h].reshape(h, w, 3)
        np.testing.assert_array_equal(decode_texture(chunk.data), expected)
    assert len(by_kind[scene.ChunkKind.TEXTURE_MIP]) == int(mips.level_count.sum())
    # A client returning with all of it cached (a Hello of megabytes) is sent nothing.
    held = [c.id for c in manifest.chunks]
    assert run(_stream(server.url, "map12", _spawn_pose(manifest), held)) == []


def test_progressive_order_and_cache(gallery_dir, server_process):
    server = server_process(gallery_dir, *_mcast_range())

    async def fetch():
        async with aiohttp.ClientSession() as session:
            manifest = await _manifest(session, server.url, "gallery")
        pose = _spawn_pose(manifest)
        first = await _stream(server.url, "gallery", pose)
        have = [c.ref.id for c in first[: len(first) // 2]]
        # Ids of chunks from elsewhere (another world's cache) swell the Hello past 256 KiB.
        foreign = [scene.chunk_id(str(i).encode()) for i in range(5000)]
        return manifest, first, await _stream(server.url, "gallery", pose, have + foreign), have

    manifest, chunks, rest, have = run(fetch())
    rooms = [c.ref.name for c in chunks if c.ref.kind == scene.ChunkKind.ROOM]
    assert chunks[0].ref.kind == scene.ChunkKind.WORLD
    assert manifest.rooms[manifest.spawns[0].room].name == "hub" == rooms[0]
    assert set(rooms[:3]) == {"hub", "east", "north"}  # the visible neighbours, by construction
    assert set(rooms[3:]) == {"bend", "hidden_a", "hidden_b"}
    # A client holding half the chunks is sent exactly the other half, in the same order.
    assert [c.ref.id for c in rest] == [c.ref.id for c in chunks if c.ref.id not in set(have)]
    # The manifest's rooms: boxes and portals as drawn (see conftest).
    index = {room.name: i for i, room in enumerate(manifest.rooms)}
    assert manifest.rooms[index["hub"]].bbox == (0.0, 0.0, 10.0, 10.0)
    portals = {room.name: {manifest.rooms[p].name for p in room.portals} for room in manifest.rooms}
    assert portals["hub"] == {"east", "north"}
    assert portals["bend"] == {"north", "hidden_a", "hidden_b"}


def _mip_levels(compiled, name: str) -> list[np.ndarray]:
    """A texture's mip chain as the renderer holds it, full size first."""
    texture = compiled.world.texture_names.index(name)
    first, count = compiled.mips.first_level[texture], compiled.mips.level_count[texture]
    rows = compiled.mips.levels[first : first + count]
    return [compiled.mips.texels[r["offset"] : r["offset"] + r["width"] * r["height"]]
            .reshape(r["height"], r["width"], 3) for r in rows]  # fmt: skip


def test_a_client_holding_a_coarse_level_draws_it_at_full_scale(gallery_dir, server_process):
    """The scheduler skips the levels between a texture's previews and the one a view needs,
    because a client reduces those from the finer one itself; and a client holding only a
    coarse level must still measure the texture in full-size texels."""
    rng = np.random.default_rng(11)
    (gallery_dir / "textures").mkdir()
    for name in load_world(gallery_dir / "gallery.usda").texture_names:  # texels with detail
        image = rng.integers(0, 256, (64, 128, 3), np.uint8)
        assert cv2.imwrite(str(gallery_dir / "textures" / f"{name}.png"), image)
    server = server_process(gallery_dir, *_mcast_range())
    held_level = 2

    async def fetch():
        async with aiohttp.ClientSession() as session:
            manifest = await _manifest(session, server.url, "gallery")
            chunks = {}
            for ref in manifest.chunks:
                if ref.kind != scene.ChunkKind.TEXTURE_MIP or ref.level == held_level:
                    async with session.get(f"{server.url}/chunks/{ref.id}") as reply:
                        chunks[ref.id] = await reply.read()
        return manifest, chunks

    manifest, chunks = run(fetch())
    assembled = assemble_partial(manifest, chunks)
    client = compile_world(assembled.world, assembled.textures)
    source = load_world(gallery_dir / "gallery.usda")
    served = compile_world(source, load_textures(source, gallery_dir / "gallery.usda"))
    assert {t.name for t in manifest.textures} <= set(assembled.textures)
    for texture in manifest.textures:
        theirs, ours = _mip_levels(served, texture.name), _mip_levels(client, texture.name)
        assert [level.shape for level in ours] == [level.shape for level in theirs]
        for level in range(held_level, len(theirs)):  # the real texels, from that level down
            np.testing.assert_array_equal(ours[level], theirs[level])
        assert not np.array_equal(ours[0], theirs[0])  # finer detail is still to come


def test_moving_reprioritises_the_stream(gallery_dir, server_process):
    # Paced, so the pose arrives while most of the world is still to come.
    server = server_process(gallery_dir, *_mcast_range(), "--throttle", "20000")

    async def walk():
        async with aiohttp.ClientSession() as session:
            manifest = await _manifest(session, server.url, "gallery")
            stream = f"{server.url}/worlds/gallery/stream"
            async with session.ws_connect(stream) as ws:
                await ws.send_str(scene.encode_text_frame(scene.Hello("gallery", ())))
                await ws.send_str(scene.encode_text_frame(_spawn_pose(manifest)))
                before, after = [], None
                async for message in ws:
                    frame = scene.decode_server_frame(message.data)
                    if isinstance(frame, scene.Done):
                        return before, after
                    if frame.ref.kind != scene.ChunkKind.ROOM:
                        continue
                    (before if after is None else after).append(frame.ref.name)
                    if after is None:  # in the hub: walk into the bend, facing east
                        await ws.send_str(scene.encode_text_frame(
                            scene.PoseUpdate(10.0, 17.5, 0.0, 0.0, math.radians(90))))  # fmt: skip
                        after = []
        raise AssertionError("no Done")

    before, after = run(walk())
    assert before == ["hub"]
    # At most one chunk was on its way; then the bend, and what it sees ahead of the east room,
    # which from the spawn came right after the hub.
    assert "bend" in after[:2]
    assert after.index("hidden_a") < after.index("east")
    assert after.index("hidden_b") < after.index("east")


def test_chunks_are_immutable_http_resources(gallery_dir, server_process):
    server = server_process(gallery_dir, *_mcast_range())

    async def fetch():
        async with aiohttp.ClientSession() as session:
            manifest = await _manifest(session, server.url, "gallery")
            ref = manifest.chunks[0]
            async with session.get(f"{server.url}/chunks/{ref.id}") as reply:
                body, headers = await reply.read(), reply.headers
            conditional = {"If-None-Match": headers["ETag"]}
            async with session.get(f"{server.url}/chunks/{ref.id}", headers=conditional) as again:
                status = again.status
            async with session.get(f"{server.url}/worlds/gallery/world.usdc") as download:
                usdc = await download.read()
        return ref, body, headers, status, usdc

    ref, body, headers, status, usdc = run(fetch())
    assert scene.chunk_id(body) == ref.id and len(body) == ref.size
    assert "immutable" in headers["Cache-Control"] and headers["ETag"] == f'"{ref.id}"'
    assert status == 304
    assert usdc.startswith(b"PXR-USDC")


# -- edits -------------------------------------------------------------------------------------


def test_manifest_is_gzipped_for_clients_that_accept_it(gallery_dir, server_process):
    """Nothing streams before the manifest arrives; on a slow link its size is the wait."""
    server = server_process(gallery_dir, *_mcast_range())
    url = f"{server.url}/worlds/gallery"

    async def fetch(encoding: str) -> tuple[str, bytes]:
        headers = {"Accept-Encoding": encoding}
        async with (
            aiohttp.ClientSession(auto_decompress=False) as session,
            session.get(url, headers=headers) as reply,
        ):
            assert reply.status == 200
            return reply.headers.get("Content-Encoding", ""), await reply.read()

    (zipped_as, zipped), (plain_as, plain) = run(fetch("gzip")), run(fetch("identity"))
    assert (zipped_as, plain_as) == ("gzip", "")
    assert gzip.decompress(zipped) == plain
    assert len(zipped) < len(plain)
    assert scene.decode_manifest(plain).world == "gallery"
    assert run(fetch("br, GZIP;q=0.5"))[0] == "gzip"
    assert run(fetch("gzip; Q=1"))[0] == "gzip"
    assert run(fetch("gzip;q=0, br")) == ("", plain)  # refused by weight: sent plain


def test_the_throttle_paces_the_manifest(gallery_dir, server_process):
    """A throttled server (a slow link, for benchmarks) sends the manifest at its rate too."""
    rate = 2000.0
    server = server_process(gallery_dir, *_mcast_range(), "--throttle", str(rate))

    async def timed() -> tuple[float, int]:
        async with aiohttp.ClientSession(auto_decompress=False) as session:
            start = time.monotonic()
            async with session.get(f"{server.url}/worlds/gallery") as reply:
                body = await reply.read()
            return time.monotonic() - start, len(body)

    elapsed, size = run(timed())
    assert size > rate / 2  # big enough for pacing to show
    assert elapsed >= (size - rate / 10) / rate * 0.9  # the bucket holds a tenth of a second


def _receiver(group: str, port: int):
    sock = open_receiver(port)
    join(sock, group)
    return sock


def _receive_updates(socks, count: int, timeout: float = 10.0) -> list[list[bytes]]:
    """Reassembled signed updates per socket, until each has `count` or time runs out."""
    reassemblers = [scene.UpdateReassembler() for _ in socks]
    got: list[list[bytes]] = [[] for _ in socks]
    deadline = time.monotonic() + timeout
    while any(len(g) < count for g in got) and time.monotonic() < deadline:
        readable, _, _ = select.select(socks, [], [], 0.2)
        for sock in readable:
            i = socks.index(sock)
            update = reassemblers[i].add(sock.recv(65536))
            if update is not None:
                got[i].append(update)
    return got


def test_edits_reach_two_multicast_listeners_and_a_dropped_one_is_repaired(
    gallery_dir, server_process
):
    server = server_process(gallery_dir, *_mcast_range())
    ceilings = [3.5, 3.75, 4.0]

    async def edit():
        async with aiohttp.ClientSession() as session:
            manifest = await _manifest(session, server.url, "gallery")
            group = manifest.update_group
            socks = [_receiver(group.group, group.port) for _ in range(2)]
            replies = [await _post(session, server.url, "gallery", [scene.SetHeights(0, 0.0, c)])
                       for c in ceilings]  # fmt: skip
            heard = await asyncio.to_thread(_receive_updates, socks, len(ceilings))
            for sock in socks:
                sock.close()
            # Listener B pretends it lost update 2: it repairs from seq 1 over HTTP.
            async with session.get(f"{server.url}/worlds/gallery/updates?since=1") as reply:
                repair = await reply.json()
            after = await _manifest(session, server.url, "gallery")
        return manifest, replies, heard, repair, after

    manifest, replies, heard, repair, after = run(edit())
    assert [r for r in replies] == [(200, {"seq": s, "version": s}) for s in (1, 2, 3)]
    key = scene.public_key_from_hex(manifest.server_key)
    for updates in heard:
        decoded = [scene.decode_update(u, key) for u in updates]
        assert [u.seq for u in decoded] == [1, 2, 3]
        assert [u.ops[0].ceiling for u in decoded] == ceilings
    repaired = [scene.decode_update(bytes.fromhex(u), key) for u in repair["updates"]]
    assert [u.seq for u in repaired] == [2, 3]
    assert repaired[0].ops == (scene.SetHeights(0, 0.0, 3.75),)
    assert after.version == 3


def test_unauthorised_and_invalid_edits_are_refused_whole(gallery_dir, server_process):
    server = server_process(gallery_dir, *_mcast_range())
    good = [scene.SetHeights(0, 0.0, 3.5)]
    # Valid first op, then one that puts the floor above the ceiling: all of it is refused.
    bad = [scene.SetHeights(1, 0.0, 3.5), scene.SetHeights(0, 5.0, 2.0)]

    async def edit():
        async with aiohttp.ClientSession() as session:
            results = {
                "none": await _post(session, server.url, "gallery", good, token=None),
                "unknown": await _post(session, server.url, "gallery", good, token="nope"),
                "visitor": await _post(session, server.url, "gallery", good, token=VISITOR),
                "invalid": await _post(session, server.url, "gallery", bad),
                "missing": await _post(session, server.url, "gallery", [scene.DeleteWall(999)]),
                "json": await _post(session, server.url, "gallery", None, raw=b"{not json"),
                "shape": await _post(session, server.url, "gallery", None, raw=b'{"ops": 3}'),
            }
            return results, await _manifest(session, server.url, "gallery")

    results, manifest = run(edit())
    assert results["none"][0] == 401 and results["unknown"][0] == 401
    assert results["visitor"][0] == 403
    status, body = results["invalid"]
    assert status == 422
    assert any(f["code"] == "room-height" and f["rooms"] == [0] for f in body["findings"])
    assert results["missing"][0] == 422 and "wall 999" in results["missing"][1]["error"]
    assert results["json"][0] == 400 and results["shape"][0] == 400
    assert manifest.version == 0
    source = load_world(gallery_dir / "gallery.usda")
    room = next(c for c in manifest.chunks if c.kind == scene.ChunkKind.ROOM and c.name == "east")
    east = [r.name for r in manifest.rooms].index("east")
    assert room == manifest.room_geometry(east)  # east untouched by the refused op
    assert float(source.rooms["ceiling"][1]) == 3.0


def test_a_batch_too_big_for_one_signed_update_is_refused_whole(gallery_dir, server_process):
    server = server_process(gallery_dir, *_mcast_range())
    name = "t" * 255  # the longest text an op carries
    op = scene.SetWallTextures(0, 0, name, name, name)
    # Enough copies for the signed update to pass the protocol's cap, while the JSON batch
    # stays well inside the HTTP body limit.
    batch = [op] * (scene.MAX_UPDATE_BYTES // (3 * len(name)) + 1)

    async def edit():
        async with aiohttp.ClientSession() as session:
            refused = await _post(session, server.url, "gallery", batch)
            unchanged = await _manifest(session, server.url, "gallery")
            alone = await _post(session, server.url, "gallery", [op])
            return refused, unchanged, alone

    (status, body), unchanged, alone = run(edit())
    assert status == 400, body
    assert "too big for one signed update" in body["error"] and "nothing applied" in body["error"]
    assert str(scene.MAX_UPDATE_BYTES) in body["error"]
    assert unchanged.version == 0
    assert alone == (200, {"seq": 1, "version": 1})


@pytest.mark.slow
def test_kill_9_during_a_burst_loses_no_acknowledged_edit(gallery_dir, server_process, tmp_path):
    state = tmp_path / "state.sqlite"
    network = _mcast_range()  # the restart keeps it: its allocations stay as they were
    server = server_process(gallery_dir, *network, state=state)
    acknowledged: dict[int, float] = {}

    async def burst():
        async with aiohttp.ClientSession() as session:

            async def one(i: int) -> None:
                ceiling = 3.0 + i / 64
                try:
                    status, body = await _post(session, server.url, "gallery",
                                               [scene.SetHeights(0, 0.0, ceiling)])  # fmt: skip
                except (aiohttp.ClientError, json.JSONDecodeError):
                    return
                if status == 200:
                    acknowledged[body["seq"]] = ceiling

            tasks = [asyncio.create_task(one(i)) for i in range(200)]
            while len(acknowledged) < 20:
                await asyncio.sleep(0.005)
            server.kill(signal.SIGKILL)
            await asyncio.gather(*tasks)

    run(burst())
    assert len(acknowledged) >= 20
    restarted = server_process(gallery_dir, *network, state=state)

    async def check():
        async with aiohttp.ClientSession() as session:
            manifest = await _manifest(session, restarted.url, "gallery")
            async with session.get(f"{restarted.url}/worlds/gallery/updates?since=0") as reply:
                journal = await reply.json()
            hub = manifest.room_geometry(0).id
            async with session.get(f"{restarted.url}/chunks/{hub}") as reply:
                hub_chunk = await reply.read()
        return manifest, journal, hub_chunk

    manifest, journal, hub_chunk = run(check())
    key = scene.public_key_from_hex(manifest.server_key)
    updates = [scene.decode_update(bytes.fromhex(h), key) for h in journal["updates"]]
    journaled = {u.seq: u.ops[0].ceiling for u in updates}
    for seq, ceiling in acknowledged.items():
        assert journaled[seq] == ceiling
    assert sorted(journaled) == list(range(1, len(journaled) + 1))  # ordered, no gaps
    assert manifest.version == max(journaled)
    _, tables = decode_container(hub_chunk)
    assert float(tables["room"]["ceiling"][0]) == np.float32(journaled[max(journaled)])


# -- allocation ----------------------------------------------------------------------------------


def _copy_of_the_gallery(gallery_dir):
    """A second world requesting the very same groups as the gallery."""
    copy = load_world(gallery_dir / "gallery.usda").with_changes(name="copy")
    save_world(copy, gallery_dir / "copy.usda")
    return copy


async def _channels(url):
    """Each world's room channels and update group, and the SDP of one of the gallery's rooms."""
    async with aiohttp.ClientSession() as session:
        found = {}
        for world in ("copy", "gallery"):
            manifest = await _manifest(session, url, world)
            found[world] = [r.channel for r in manifest.rooms] + [manifest.update_group]
        async with session.get(f"{url}/worlds/gallery/rooms/2.sdp") as reply:
            sdp = room_from_sdp(await reply.read())
    return found, sdp


def test_allocations_are_unique_and_stable_across_restarts(gallery_dir, server_process, tmp_path):
    copy = _copy_of_the_gallery(gallery_dir)
    state = tmp_path / "state.sqlite"
    network = ["--mcast-range", "239.255.1.0/24"]  # the gallery's requests lie inside it
    server = server_process(gallery_dir, *network, state=state)
    before, sdp = run(_channels(server.url))
    server.kill(signal.SIGTERM)
    after, _ = run(_channels(server_process(gallery_dir, *network, state=state).url))
    assert before == after
    groups = [c.group for world in before.values() for c in world]
    assert len(groups) == len(set(groups))
    # Worlds are hosted in name order: "copy" got its requests, "gallery" was moved.
    assert [c.group for c in before["copy"][:-1]] == [c.group for c in copy.channels]
    assert (sdp.group, sdp.port) == (before["gallery"][2].group, before["gallery"][2].port)


def test_a_moved_range_moves_the_allocations_outside_it_and_says_so(
    gallery_dir, server_process, tmp_path
):
    _copy_of_the_gallery(gallery_dir)
    state = tmp_path / "state.sqlite"
    wide, narrow = "239.255.0.0/16", "239.255.1.0/24"  # the copy got its requests inside both

    def serve(network: str):
        server = server_process(gallery_dir, "--mcast-range", network, state=state)
        found, _ = run(_channels(server.url))
        server.kill(signal.SIGTERM)
        events = [json.loads(line) for line in server.log.read_text().splitlines()]
        return found, [e for e in events if e["event"] == "channel moved"]

    before, _ = serve(wide)
    after, moves = serve(narrow)
    again, no_moves = serve(narrow)
    inside = ipaddress.IPv4Network(narrow)
    pairs = [(b, a) for w in before for b, a in zip(before[w], after[w], strict=True)]
    assert all(ipaddress.IPv4Address(a.group) in inside for _, a in pairs)
    assert all(a == b for b, a in pairs if ipaddress.IPv4Address(b.group) in inside)
    moved = {(b.group, b.port, a.group, a.port) for b, a in pairs if a != b}
    assert moved and len(moved) < len(pairs)  # some were outside it, some inside
    logged = {(m["old_group"], m["old_port"], m["group"], m["port"]) for m in moves}
    assert logged == moved and all(m["range"] == narrow for m in moves)
    groups = [a.group for _, a in pairs]
    assert len(groups) == len(set(groups))  # still unique across the worlds
    assert again == after and no_moves == []


def test_edits_and_uploads_that_need_more_groups_than_the_range_has_are_refused(
    gallery_dir, server_process, tmp_path, gallery
):
    tiny = ipaddress.IPv4Network("239.255.1.0/28")  # holds the gallery's own requests
    held = len({int(c) for c in gallery.rooms["channel"]}) + 1  # and its update group
    free = tiny.num_addresses - 2 - held
    assert 2 < free <= len(gallery.rooms) + 1, "the gallery no longer leaves a few groups free"
    state = tmp_path / "state.sqlite"
    flags = ("--mcast-range", str(tiny), "--token", "owner-token:owner")
    server = server_process(gallery_dir, *flags, state=state)
    # New rooms need a group each. Moved rooms give theirs back, but only once the edit is
    # journaled: until then a move needs its new group free.
    fill = closets(len(gallery.rooms), free - 1)

    def moving(rooms: range, subnet: int):  # each room asks for a group outside the range
        return [scene.SetChannel(r, f"239.254.{subnet}.{r + 1}", 50000) for r in rooms]

    async def crowd():
        async with aiohttp.ClientSession() as session:
            post = functools.partial(_post, session, server.url, "gallery")
            fills = await post(fill)
            over = await post(moving(range(2), 2))
            unchanged = await _manifest(session, server.url, "gallery")
            async with session.get(f"{server.url}/worlds/gallery/world.usdc") as reply:
                world_file = await reply.read()
            headers = {"Authorization": "Bearer owner-token"}
            url = f"{server.url}/worlds/second"
            async with session.put(url, data=world_file, headers=headers) as reply:
                upload = reply.status, await reply.json()
            last = await post(moving(range(1), 3))
            async with session.get(f"{server.url}/worlds") as reply:
                served = [w["id"] for w in (await reply.json())["worlds"]]
        return fills, over, unchanged, upload, last, served

    fills, over, unchanged, upload, last, served = run(crowd())
    assert fills == (200, {"seq": 1, "version": 1})
    status, body = over
    assert status == 409, body
    for words in (f"{tiny} is full", "nothing applied", "--mcast-range"):
        assert words in body["error"], body["error"]
    assert unchanged.version == 1
    assert upload[0] == 409 and f"{tiny} is full" in upload[1]["error"], upload
    assert last == (200, {"seq": 2, "version": 2})  # the last free group: the server is fine
    assert served == ["gallery"] and not list(gallery_dir.glob("second*"))
    server.kill(signal.SIGTERM)

    # The journal holds the two accepted batches only, so a restart serves them as they were.
    again = server_process(gallery_dir, *flags, state=state)
    manifest, batches = manifest_and_journal(again.url, "gallery")
    assert batches == [tuple(fill), tuple(moving(range(1), 3))]
    assert manifest.version == 2
    assert all(ipaddress.IPv4Address(r.channel.group) in tiny for r in manifest.rooms)


# -- hostile input and lifecycle ------------------------------------------------------------------


def test_hostile_requests_get_4xx_and_the_server_stays_up(gallery_dir, server_process):
    server = server_process(gallery_dir, *_mcast_range())

    async def attack():
        statuses = {}
        async with aiohttp.ClientSession() as session:
            for name, path in (
                ("short id", "/chunks/abc"), ("upper id", "/chunks/" + "A" * 64),
                ("traversal", "/chunks/..%2F..%2Fetc%2Fpasswd"), ("unknown", "/chunks/" + "0" * 64),
                ("no world", "/worlds/nowhere"), ("bad since", "/worlds/gallery/updates?since=x"),
                ("no room", "/worlds/gallery/rooms/99.sdp"),
            ):  # fmt: skip
                async with session.get(server.url + path) as reply:
                    statuses[name] = reply.status
            huge = b'{"ops": [' + b" " * (2 * 1024 * 1024) + b"]}"
            statuses["huge"] = (await _post(session, server.url, "gallery", None, raw=huge))[0]
            async with session.ws_connect(f"{server.url}/worlds/gallery/stream") as ws:
                await ws.send_str('{"type": "pose", "x": "NaN"}')
                frame = scene.decode_server_frame((await ws.receive()).data)
            async with session.get(f"{server.url}/healthz") as reply:
                healthy = reply.status
            async with session.get(f"{server.url}/metrics") as reply:
                metrics = await reply.text()
        return statuses, frame, healthy, metrics

    statuses, frame, healthy, metrics = run(attack())
    assert all(400 <= s < 500 for s in statuses.values()), statuses
    assert statuses["huge"] == 413 and statuses["unknown"] == 404
    assert isinstance(frame, scene.Error)
    assert healthy == 200 and server.alive()
    assert 'cuvr_rejections_total{reason="413"} 1' in metrics
    assert 'cuvr_world_version{world="gallery"} 0' in metrics


def test_sigterm_shuts_down_gracefully(gallery_dir, server_process):
    server = server_process(gallery_dir, *_mcast_range())
    assert server.kill(signal.SIGTERM) == 0
    events = [json.loads(line)["event"] for line in server.log.read_text().splitlines()]
    assert events[-1] == "stopped" and "listening" in events


def _children(pid: int) -> list[int]:
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError):  # a process that ended while we looked
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if int(fields[1]) == pid and fields[0] != "Z":
                found.append(int(stat.parent.name))
    return found


def test_sigterm_during_an_upload_ends_its_parser_and_its_files(
    gallery_dir, server_process, tmp_path, monkeypatch, free_tcp_port
):
    """An upload still parsing when the shutdown's wait is over is cancelled: its parser
    child outlived the server and went on writing into a temporary folder."""
    monkeypatch.setenv("TMPDIR", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    config = tmp_path / "server.toml"
    config.write_text(f'worlds_dir = "{gallery_dir}"\nlisten = "127.0.0.1:{free_tcp_port}"\n'
                      'state_path = "state.sqlite"\nshutdown_seconds = 0.3\n'
                      'tokens = [{ token = "owner-token", role = "owner" }]\n')  # fmt: skip
    start = [sys.executable, "-m", "tools.server_cli", "--config", str(config), *_mcast_range()]
    server = server_process.command(start, free_tcp_port)
    upload = single_usdc(lattice_world(40, 40))  # about 2 s to parse

    async def upload_then_stop():
        async with aiohttp.ClientSession() as session:
            put = asyncio.ensure_future(session.put(
                f"{server.url}/worlds/big", data=upload,
                headers={"Authorization": "Bearer owner-token"}))  # fmt: skip
            deadline = time.monotonic() + 30
            while not (parsers := _children(server.process.pid)) and time.monotonic() < deadline:
                await asyncio.sleep(0.02)
            assert parsers, "no upload parser started"
            server.process.send_signal(signal.SIGTERM)
            with contextlib.suppress(aiohttp.ClientError):
                await put
            return parsers

    parsers = run(upload_then_stop())
    assert server.process.wait(timeout=30) == 0
    assert [pid for pid in parsers if Path(f"/proc/{pid}").exists()] == []
    assert list((tmp_path / "tmp").iterdir()) == []
    assert not (gallery_dir / "big.usdc").exists()


def _terminated_before_exec() -> None:
    """In the child, before exec: a SIGTERM held pending, as if it came while the server
    was still loading (exec keeps both the mask and the pending signal)."""
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
    os.kill(os.getpid(), signal.SIGTERM)


def test_a_sigterm_held_from_before_serving_stops_the_server_gracefully(
    gallery_dir, server_process, tmp_path
):
    """A stop signal that comes before aiohttp's handlers are in place is held, then acted
    on once they are: the worlds load, and the server stops as SIGTERM stops it, exit 0."""
    command, _ = server_process.command_line(gallery_dir, *_mcast_range())
    log = tmp_path / "held.log"
    with log.open("wb") as out:
        process = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT,
                                   preexec_fn=_terminated_before_exec)  # fmt: skip
    try:
        code = process.wait(timeout=60)
    finally:
        process.kill()
    events = [json.loads(line)["event"] for line in log.read_text().splitlines()]
    assert code == 0 and events[-1] == "stopped" and "world loaded" in events, log.read_text()


def test_sap_announces_every_room_and_withdraws_on_shutdown(gallery_dir, server_process):
    sock = _receiver("239.255.255.255", sap.SAP_PORT)
    server = server_process(gallery_dir, *_mcast_range(), "--sap")

    async def channels():
        async with aiohttp.ClientSession() as session:
            manifest = await _manifest(session, server.url, "gallery")
        return {r.name: (r.channel.group, r.channel.port) for r in manifest.rooms}

    expected = run(channels())
    announced, withdrawn = {}, 0
    deadline = time.monotonic() + 15
    stopped = False
    while time.monotonic() < deadline and withdrawn < len(expected):
        if len(announced) == len(expected) and not stopped:
            server.kill(signal.SIGTERM)
            stopped = True
        if select.select([sock], [], [], 0.2)[0]:
            packet = sap.decode(sock.recv(2048))
            if packet.delete:
                withdrawn += 1
                continue
            room = room_from_sdp(packet.payload)
            if expected.get(room.name) == (room.group, room.port):
                announced[room.name] = room
    sock.close()
    assert set(announced) == set(expected)
    assert withdrawn >= len(expected)


def test_toml_config_limits_compaction_and_live_updates(
    gallery_dir, server_process, tmp_path, free_tcp_port
):
    port = free_tcp_port
    config = tmp_path / "server.toml"
    config.write_text(
        f"""
worlds_dir = "{gallery_dir}"
state_path = "state.sqlite"
listen = "127.0.0.1:{port}"
network = "239.255.{16 * random.randint(4, 14)}.0/20"
compact_every = 2
tokens = [{{ token = "owner-token", role = "owner", worlds = ["gallery"] }}]

[limits]
max_repair_gap = 2
"""
    )
    start = [sys.executable, "-m", "tools.server_cli", "--config", str(config)]
    server = server_process.command(start, port)

    async def session_run():
        async with aiohttp.ClientSession() as session:
            manifest = await _manifest(session, server.url, "gallery")
            stream = f"{server.url}/worlds/gallery/stream"
            async with session.ws_connect(stream) as ws:
                await ws.send_str(scene.encode_text_frame(scene.Hello("gallery", ())))
                await ws.send_str(scene.encode_text_frame(_spawn_pose(manifest)))
                frames = []
                async for message in ws:
                    frames.append(scene.decode_server_frame(message.data))
                    if isinstance(frames[-1], scene.Done):
                        if frames[-1].version == 3:
                            break
                        if frames[-1].version == 0:
                            for ceiling in (3.5, 3.6, 3.7):
                                reply = await _post(session, server.url, "gallery",
                                                    [scene.SetHeights(0, 0.0, ceiling)],
                                                    token="owner-token")  # fmt: skip
                                assert reply[0] == 200
            async with session.get(f"{server.url}/worlds/gallery/updates?since=0") as reply:
                far_behind = await reply.json()
            async with session.get(f"{server.url}/worlds/gallery/updates?since=2") as reply:
                near = await reply.json()
        return manifest, frames, far_behind, near

    manifest, frames, far_behind, near = run(session_run())
    after_first_done = frames[[type(f) for f in frames].index(scene.Done) + 1 :]
    updates = [f for f in after_first_done if isinstance(f, scene.UpdateFrame)]
    key = scene.public_key_from_hex(manifest.server_key)
    assert [scene.decode_update(u.signed, key).seq for u in updates] == [1, 2, 3]
    rooms_resent = {f.ref.name for f in after_first_done if isinstance(f, scene.Chunk)}
    assert rooms_resent == {"hub"}  # only the edited room's chunk is new
    assert far_behind["resync"] is True and far_behind["manifest"]["version"] == 3
    assert len(near["updates"]) == 1
    server.kill(signal.SIGTERM)
    events = [json.loads(line) for line in server.log.read_text().splitlines()]
    assert any(e["event"] == "snapshot written" and e["version"] == 2 for e in events)

    restarted = server_process.command(start, port)
    assert restarted.alive()
    loaded = [json.loads(line) for line in restarted.log.read_text().splitlines()]
    world = [e for e in loaded if e["event"] == "world loaded"][-1]
    assert (world["version"], world["replayed"]) == (3, 1)  # snapshot at 2, one edit replayed


def test_rate_limit_answers_429_and_the_server_stays_up(
    gallery_dir, server_process, tmp_path, free_tcp_port
):
    config = tmp_path / "limits.toml"
    config.write_text(f'worlds_dir = "{gallery_dir}"\n[limits]\nrequests_per_second = 2.0\n'
                      "request_burst = 5.0\n")  # fmt: skip
    port = free_tcp_port
    server = server_process.command(
        [sys.executable, "-m", "tools.server_cli", "--config", str(config),
         "--listen", f"127.0.0.1:{port}", "--state", str(tmp_path / "s.sqlite"), *_mcast_range()],
        port,
    )  # fmt: skip

    async def hammer():
        async with aiohttp.ClientSession() as session:
            statuses = []
            for _ in range(12):
                async with session.get(f"{server.url}/worlds") as reply:
                    statuses.append(reply.status)
            await asyncio.sleep(1.0)
            async with session.get(f"{server.url}/worlds") as reply:
                statuses.append(reply.status)
            await asyncio.sleep(1.0)
            # A stream flooding poses is cut off too (each pose costs a reschedule).
            async with session.ws_connect(f"{server.url}/worlds/gallery/stream") as ws:
                pose = scene.encode_text_frame(scene.PoseUpdate(5.0, 5.0, 0.0, 0.0, 1.5))
                for _ in range(20):
                    await ws.send_str(pose)
                frames = [scene.decode_server_frame(m.data) async for m in ws]
        return statuses, frames, ws.close_code

    statuses, frames, close_code = run(hammer())
    # The burst of 5 (less the launcher's health checks) is served, then the bucket is dry.
    assert statuses[0] == 200 and statuses.count(200) <= 5 + 1 and 429 in statuses[:12]
    assert statuses[-1] == 200 and server.alive()
    errors = [f for f in frames if isinstance(f, scene.Error)]
    assert close_code == 1008 and "rate limit" in errors[0].message
