"""A real scene-server process: metrics, the .usdc download, federation, uploads, limits, every
edit kind, and ffmpeg listening to a room through the served SDP."""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import ipaddress
import math
import re
import signal
import subprocess
import sys
import urllib.request

import aiohttp
import cv2
import numpy as np
import pytest
from pxr import Sdf

from protocol import scene
from protocol.edit_batch import encode_batch
from protocol.sdp import room_from_sdp
from scene_server.library import single_usdc
from tests.protocol import test_sdp
from tests.scene_server.conftest import REPO, free_port, gallery_world
from tests.scene_server.test_server_process import (
    EDITOR,
    _manifest,
    _mcast_range,
    _post,
    _spawn_pose,
    run,
)
from worlds.builder import RoomSpec, WallOverride, build_world, spawn
from worlds.chunks import assemble_world, decode_texture
from worlds.compiled import PLACEHOLDER_SIZE
from worlds.model import WallFlag
from worlds.usd_store import load_world, save_world

OWNER = "owner-token"
# Beside the config in the test's folder: the default is state.sqlite in the working directory
# (the repository), which every run, and every test run side by side, would share.
OWN_STATE = 'state_path = "state.sqlite"\n'
namespace = test_sdp.namespace  # the fixture: a network namespace routing 239.255/16 to lo
SAMPLE = re.compile(r'^([a-z_]+)(?:\{([a-z]+)="([^"]*)"\})? (\S+)$')


def parse_prometheus(text: str) -> dict[tuple[str, str], float]:
    """Samples by (name, label value); every line must be a TYPE comment or a sample."""
    samples = {}
    for line in text.splitlines():
        if line.startswith("# TYPE "):
            assert line.split()[3] in ("counter", "gauge"), line
            continue
        match = SAMPLE.match(line)
        assert match, f"not Prometheus text: {line!r}"
        name, _, label, value = match.groups()
        samples[name, label or ""] = float(value)
    return samples


async def _metrics(session: aiohttp.ClientSession, url: str) -> dict[tuple[str, str], float]:
    async with session.get(f"{url}/metrics") as reply:
        assert reply.headers["Content-Type"].startswith("text/plain")
        return parse_prometheus(await reply.text())


def test_metrics_count_what_the_clients_received(gallery_dir, server_process):
    server = server_process(gallery_dir, *_mcast_range())

    async def session_run():
        async with aiohttp.ClientSession() as session:
            manifest = await _manifest(session, server.url, "gallery")
            start = await _metrics(session, server.url)
            ref = manifest.chunks[-1]
            async with session.get(f"{server.url}/chunks/{ref.id}") as reply:
                got = len(await reply.read())
            stream = f"{server.url}/worlds/gallery/stream"
            frames, during = [], None
            async with session.ws_connect(stream) as ws:
                await ws.send_str(scene.encode_text_frame(scene.Hello("gallery", ())))
                await ws.send_str(scene.encode_text_frame(_spawn_pose(manifest)))
                async for message in ws:
                    if message.type == aiohttp.WSMsgType.BINARY:
                        frames.append(message.data)
                    elif isinstance(scene.decode_server_frame(message.data), scene.Done):
                        during = await _metrics(session, server.url)
                        break
            body = encode_batch([scene.SetHeights(0, 0.0, 3.5)])
            headers = {"Authorization": f"Bearer {EDITOR}"}
            async with session.post(f"{server.url}/worlds/gallery/edits", data=body,
                                    headers=headers) as reply:  # fmt: skip
                assert reply.status == 200
            async with session.post(f"{server.url}/worlds/gallery/edits", data=body) as reply:
                assert reply.status == 401
            await asyncio.sleep(0.2)  # the stream's handler has finished
            end = await _metrics(session, server.url)
        return manifest, start, got, frames, during, end

    manifest, start, got, frames, during, end = run(session_run())
    assert start[("cuvr_chunks_served_total", "")] == 0 == start[("cuvr_edits_total", "")]
    assert during[("cuvr_clients", "")] == 1 and end[("cuvr_clients", "")] == 0
    assert end[("cuvr_chunks_served_total", "")] == 1 + len(frames) == 1 + len(manifest.chunks)
    sent = end[("cuvr_bytes_sent_total", "")] - start[("cuvr_bytes_sent_total", "")]
    assert sent == got + sum(len(f) for f in frames)
    assert start[("cuvr_bytes_sent_total", "")] > 0  # the manifest counts too
    assert end[("cuvr_edits_total", "")] == 1
    assert end[("cuvr_rejections_total", "401")] == 1
    assert start[("cuvr_world_version", "gallery")] == 0
    assert end[("cuvr_world_version", "gallery")] == 1


def test_the_usdc_download_is_the_served_world(gallery_dir, server_process, tmp_path):
    server = server_process(gallery_dir, *_mcast_range())

    async def download():
        url = f"{server.url}/worlds/gallery/world.usdc"
        async with aiohttp.ClientSession() as session, session.get(url) as reply:
            assert int(reply.headers["Content-Length"]) > 0
            return await reply.read()

    path = tmp_path / "download.usdc"
    path.write_bytes(run(download()))
    # One flattened layer: it refers to no other file, and reads back (beside an empty rooms
    # layer, which load_world looks for) as the world the server was given.
    assert Sdf.Layer.FindOrOpen(str(path)).GetCompositionAssetDependencies() == []
    Sdf.Layer.CreateNew(str(tmp_path / "download.rooms.usdc")).Save()
    got, source = load_world(path), load_world(gallery_dir / "gallery.usda")
    for name in ("vertices", "walls", "rooms", "things"):
        np.testing.assert_array_equal(getattr(got, name), getattr(source, name), err_msg=name)
    assert (got.room_names, got.textures, got.channels) == (
        source.room_names, source.textures, source.channels
    )  # fmt: skip


def test_a_downloaded_world_keeps_its_texture_paths_and_uploads_again(server_process, tmp_path):
    """Flatten anchored "./" and "../" texture paths to the temporary folder it ran in, so
    the sample worlds' downloads pointed at /tmp/textures and their upload was refused."""
    worlds = tmp_path / "worlds"
    world = gallery_world("dotted")
    dotted = tuple(dataclasses.replace(t, path=f"./textures/{t.name}.png") for t in world.textures)
    save_world(world.with_changes(textures=dotted), worlds / "dotted.usda")
    server = server_process(worlds, *_mcast_range(), "--token", f"{OWNER}:owner")

    async def round_trip():
        async with aiohttp.ClientSession() as session:
            async with session.get(f"{server.url}/worlds/dotted/world.usdc") as reply:
                body = await reply.read()
            return body, await _put(session, server.url, "again", body)

    body, (status, reply) = run(round_trip())
    (tmp_path / "download.usdc").write_bytes(body)
    Sdf.Layer.CreateNew(str(tmp_path / "download.rooms.usdc")).Save()
    assert load_world(tmp_path / "download.usdc").textures == dotted
    assert status == 201, reply
    assert load_world(worlds / "again.usdc").textures == dotted


def _linked_world(name: str, url: str):
    """Two rooms; the outer east wall of the second is a LINK to `url`."""
    rooms = [RoomSpec("here", [(0, 0), (4, 0), (4, 4), (0, 4)]),
             RoomSpec("door", [(4, 0), (8, 0), (8, 4), (4, 4)])]  # fmt: skip
    link = WallOverride((8.0, 2.0), WallFlag.LINK, link=url)
    return build_world(rooms, [spawn(2.0, 2.0)], [link], name=name, base_group="239.255.2.0")


def test_a_link_wall_leads_to_a_world_on_another_server(server_process, tmp_path):
    there = tmp_path / "there"
    save_world(gallery_world(), there / "gallery.usda")
    other = server_process(there, *_mcast_range(), state=tmp_path / "there.sqlite")
    url = f"{other.url}/worlds/gallery"
    here = tmp_path / "here"
    save_world(_linked_world("lobby", url), here / "lobby.usda")
    server = server_process(here, *_mcast_range(), state=tmp_path / "here.sqlite")

    async def hop():
        async with aiohttp.ClientSession() as session:
            manifest = await _manifest(session, server.url, "lobby")
            async with session.get(f"{server.url}/worlds/lobby/links") as reply:
                links = (await reply.json())["links"]
            meta = next(c for c in manifest.chunks if c.kind == scene.ChunkKind.WORLD)
            rooms = [manifest.room_geometry(r).id for r in range(len(manifest.rooms))]
            parts = []
            for chunk in (meta.id, *rooms):
                async with session.get(f"{server.url}/chunks/{chunk}") as reply:
                    parts.append(await reply.read())
            async with session.get(links[0]["url"]) as reply:
                remote = scene.decode_manifest(await reply.read())
        return manifest, links, assemble_world(parts[0], parts[1:]), remote

    manifest, links, world, remote = run(hop())
    assert [(link["room"], link["url"]) for link in links] == [(1, url)]
    assert [dataclasses.asdict(link) for link in manifest.links] == links  # the manifest's own
    # The chunks the manifest lists carry the link too: the wall's flag and its URL.
    wall = links[0]["wall"]
    assert world.walls["flags"][wall] & WallFlag.LINK
    assert world.links[world.walls["link"][wall]] == url
    assert remote.world == "gallery" and len(remote.rooms) == len(gallery_world().rooms)


def test_oversized_textures_are_refused_and_replaced(tmp_path, server_process, free_tcp_port):
    worlds = tmp_path / "worlds"
    world = gallery_world()
    save_world(world, worlds / "gallery.usda")
    rng = np.random.default_rng(6)
    sizes = {name: 128 for name in world.texture_names} | {"stone": 512}
    images = {n: rng.integers(0, 256, (s, s, 3), dtype=np.uint8) for n, s in sizes.items()}
    for texture in world.textures:
        path = worlds / texture.path
        path.parent.mkdir(exist_ok=True)
        cv2.imwrite(str(path), cv2.cvtColor(images[texture.name], cv2.COLOR_RGB2BGR))
    config = tmp_path / "server.toml"
    config.write_text(f'worlds_dir = "{worlds}"\nlisten = "127.0.0.1:{free_tcp_port}"\n'
                      f'{OWN_STATE}[limits]\nmax_texture_side = 256\n')  # fmt: skip
    start = [sys.executable, "-m", "tools.server_cli", "--config", str(config), *_mcast_range()]
    server = server_process.command(start, free_tcp_port)

    async def full_size_levels():
        async with aiohttp.ClientSession() as session:
            manifest = await _manifest(session, server.url, "gallery")
            levels = {}
            for ref in manifest.chunks:
                if ref.kind == scene.ChunkKind.TEXTURE_MIP and ref.level == 0:
                    async with session.get(f"{server.url}/chunks/{ref.id}") as reply:
                        levels[ref.name] = decode_texture(await reply.read())
        return levels

    levels = run(full_size_levels())
    assert levels["stone"].shape == (PLACEHOLDER_SIZE, PLACEHOLDER_SIZE, 3)
    for name in sizes.keys() - {"stone"}:
        np.testing.assert_array_equal(levels[name], images[name])
    assert '"event": "texture refused", "texture": "stone"' in server.log.read_text()


def test_the_connection_limit_counts_open_streams(
    gallery_dir, server_process, tmp_path, free_tcp_port
):
    config = tmp_path / "server.toml"
    config.write_text(f'worlds_dir = "{gallery_dir}"\nlisten = "127.0.0.1:{free_tcp_port}"\n'
                      f"{OWN_STATE}[limits]\nmax_connections = 2\n")  # fmt: skip
    start = [sys.executable, "-m", "tools.server_cli", "--config", str(config), *_mcast_range()]
    server = server_process.command(start, free_tcp_port)
    stream = f"{server.url}/worlds/gallery/stream"

    async def crowd():
        async with aiohttp.ClientSession() as session:
            async with (
                session.ws_connect(stream),
                session.ws_connect(stream),
                session.get(f"{server.url}/worlds") as reply,
            ):
                full = reply.status, (await reply.json())["error"]
            await asyncio.sleep(0.2)
            async with session.get(f"{server.url}/worlds") as reply:
                return full, reply.status

    (full, message), after = run(crowd())
    assert full == 503 and "connection limit" in message
    assert after == 200 and server.alive()


# -- uploads -----------------------------------------------------------------------------------


async def _put(session, url: str, world: str, body: bytes, token: str | None = OWNER):
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    async with session.put(f"{url}/worlds/{world}", data=body, headers=headers) as reply:
        return reply.status, await reply.json()


def _invalid_world():
    """A room whose floor is above its ceiling."""
    return build_world([RoomSpec("upside", [(0, 0), (4, 0), (4, 4), (0, 4)], floor=3.0,
                                 ceiling=1.0)])  # fmt: skip


def test_world_uploads_hostile_invalid_and_good(gallery_dir, server_process, tmp_path):
    port = free_port()
    config = tmp_path / "server.toml"
    config.write_text(
        f'worlds_dir = "{gallery_dir}"\nlisten = "127.0.0.1:{port}"\n{OWN_STATE}'
        f'tokens = [{{ token = "{OWNER}", role = "owner" }}, {{ token = "{EDITOR}", '
        'role = "editor" }]\n[limits]\nmax_upload_bytes = 1048576\n'
    )
    start = [sys.executable, "-m", "tools.server_cli", "--config", str(config), *_mcast_range()]
    server = server_process.command(start, port)
    outside = tmp_path / "secret.usda"
    save_world(gallery_world(), outside)
    sublayered = f"#usda 1.0\n(\n    subLayers = [@{outside}@]\n)\n".encode()

    async def upload():
        async with aiohttp.ClientSession() as session:
            async with session.get(f"{server.url}/worlds/gallery/world.usdc") as reply:
                good = await reply.read()
            damaged = good[: -len(good) // 3] + bytes(len(good) // 3)
            put = functools.partial(_put, session, server.url)
            results = {
                "editor": await put("new", good, token=EDITOR),
                "no token": await put("new", good, token=None),
                "bad id": await put("UPPER", good),
                "dotted id": await put("v1.2", good),
                "exists": await put("gallery", good),
                "not usd": await put("new", b'{"ops": []}'),
                "truncated": await put("new", good[: len(good) // 3]),
                "damaged": await put("new", damaged),
                "sublayer": await put("new", sublayered),
                "invalid": await put("new", single_usdc(_invalid_world())),
                "huge": await put("new", b"#usda 1.0\n" + b" " * (2 << 20)),
                "good": await put("copy", good),
            }
            manifest = await _manifest(session, server.url, "copy")
        return results, manifest

    results, manifest = run(upload())
    assert results["editor"][0] == 403 and results["no token"][0] == 401
    assert results["exists"][0] == 409 and results["huge"][0] == 413
    for name in ("bad id", "dotted id", "not usd", "truncated", "damaged", "sublayer"):
        status, body = results[name]
        assert status == 400 and body["error"] and "\n" not in body["error"], (name, body)
    assert str(outside) in results["sublayer"][1]["error"]
    status, body = results["invalid"]
    assert status == 422 and any(f["code"] == "room-height" for f in body["findings"])
    status, created = results["good"]
    assert status == 201 and created["world"] == "copy" == manifest.world
    assert len(manifest.rooms) == len(gallery_world().rooms)
    assert server.alive()
    # Saved into the worlds directory, so a restart hosts it again.
    server.kill(signal.SIGTERM)
    restarted = server_process.command(start, port)

    async def listed():
        url = f"{restarted.url}/worlds"
        async with aiohttp.ClientSession() as session, session.get(url) as reply:
            return {w["id"] for w in (await reply.json())["worlds"]}

    assert run(listed()) == {"gallery", "copy"}


# -- every edit operation, over HTTP ------------------------------------------------------------


CLOSET = [(0.0, -4.0), (0.0, -1.0), (3.0, -1.0), (3.0, -4.0)]  # clockwise, south of the hub


def _segments(world, room: int) -> set[tuple[tuple[float, float], tuple[float, float]]]:
    vertices, walls = world.vertices, world.walls[world.walls["front"] == room]
    return {
        tuple((float(vertices["x"][v]), float(vertices["y"][v])) for v in (w["v0"], w["v1"]))
        for w in walls
    }


def _edges(corners, dx: float = 0.0):
    moved = [(x + dx, y) for x, y in corners]
    return list(zip(moved, moved[1:] + moved[:1], strict=True))


def _every_kind_of_batch(gallery, group: str) -> list[list[scene.Op]]:
    """Twelve operation kinds in six valid batches; the closet is room 6, its walls n..n+3."""
    n, closet = len(gallery.walls), len(gallery.rooms)
    return [
        [scene.AddRoom("closet", 0.0, 2.5, "floor", "ceiling", 0.5),
         *(scene.AddWall(closet, *a, *b, -1, 0, "wall") for a, b in _edges(CLOSET))],
        [scene.MoveWall(n + i, *a, *b) for i, (a, b) in enumerate(_edges(CLOSET, 1.0))],
        [scene.DeleteWall(n), scene.AddWall(closet, 1.0, -4.0, 1.0, -1.0, -1, 0, "brick")],
        [scene.SetWallTextures(n, 0, "", "stone", ""), scene.SetFlatTextures(closet, "tiles", ""),
         scene.SetHeights(closet, 0.25, 2.75), scene.SetChannel(closet, group, 50100)],
        [scene.AddExhibit(2.0, -1.1, 1.0, -math.pi / 2, 1.0, 0.75, "brick")],
        [scene.MoveExhibit(2, 3.0, -1.1, 1.2, -math.pi / 2)],
    ]  # fmt: skip


async def _world_from_chunks(session, url: str, manifest: scene.Manifest):
    async def get(chunk_id: str) -> bytes:
        async with session.get(f"{url}/chunks/{chunk_id}") as reply:
            return await reply.read()

    meta = next(c.id for c in manifest.chunks if c.kind == scene.ChunkKind.WORLD)
    exhibits = [c.id for c in manifest.chunks if c.kind == scene.ChunkKind.EXHIBIT]
    rooms = [await get(manifest.room_geometry(r).id) for r in range(len(manifest.rooms))]
    return assemble_world(await get(meta), rooms, [await get(c) for c in exhibits])


def test_every_operation_kind_applies_and_replays_after_restart(
    gallery_dir, gallery, server_process, tmp_path
):
    mcast = _mcast_range()
    group = str(ipaddress.IPv4Network(mcast[1])[200])  # free: the range allocates from its start
    state = tmp_path / "state.sqlite"
    server = server_process(gallery_dir, *mcast, state=state)
    batches = _every_kind_of_batch(gallery, group)

    async def edit(url: str):
        async with aiohttp.ClientSession() as session:
            replies = [await _post(session, url, "gallery", ops) for ops in batches]
            manifest = await _manifest(session, url, "gallery")
            return replies, manifest, await _world_from_chunks(session, url, manifest)

    replies, manifest, world = run(edit(server.url))
    assert [status for status, _ in replies] == [200] * len(batches), replies
    closet = world.room_names.index("closet")
    assert _segments(world, closet) == set(_edges(CLOSET, 1.0))
    textures = {world.textures[w["front_middle"]].name for w in world.walls if w["front"] == closet}
    assert textures == {"brick", "stone", "wall"}  # re-added, re-textured and untouched walls
    room = world.rooms[closet]
    assert (room["floor"], room["ceiling"]) == (0.25, 2.75)
    assert world.textures[room["floor_tex"]].name == "tiles"
    assert (manifest.rooms[closet].channel.group, manifest.rooms[closet].channel.port) == (
        group, 50100
    )  # fmt: skip
    assert manifest.rooms[closet].bbox == (1.0, -4.0, 4.0, -1.0)
    exhibit = world.things[2]
    np.testing.assert_allclose([exhibit["x"], exhibit["y"], exhibit["z"]], [3.0, -1.1, 1.2], 1e-6)
    server.kill(signal.SIGTERM)

    async def remove(url: str):
        async with aiohttp.ClientSession() as session:
            before = await _manifest(session, url, "gallery")
            replies = [
                await _post(session, url, "gallery", [op])
                for op in (scene.RemoveExhibit(2), scene.RemoveRoom(closet))
            ]
            return before, replies, await _manifest(session, url, "gallery")

    before, replies, after = run(remove(server_process(gallery_dir, *mcast, state=state).url))
    # The journal replayed on restart rebuilds exactly the same chunks.
    assert [c.id for c in before.chunks] == [c.id for c in manifest.chunks]
    assert [r[1]["seq"] for r in replies] == [len(batches) + 1, len(batches) + 2]
    assert [r.name for r in after.rooms] == list(gallery.room_names)
    assert not any(c.kind == scene.ChunkKind.EXHIBIT and c.name == "closet" for c in after.chunks)


def test_bad_configuration_exits_2_with_one_line(tmp_path):
    broken = tmp_path / "broken.toml"
    broken.write_text('worlds_dir = "w"\nlisten = \n')
    for flags in (["--config", str(broken)], ["--worlds", str(tmp_path / "nowhere")], []):
        result = subprocess.run([sys.executable, "-m", "tools.server_cli", *flags], cwd=REPO,
                                capture_output=True, text=True, timeout=60)  # fmt: skip
        lines = result.stderr.strip().splitlines()
        assert result.returncode == 2 and len(lines) == 1, (flags, result.stderr)
        assert lines[0].startswith("cuvr-scene-server: ") and "Traceback" not in result.stderr


@pytest.mark.slow
def test_ffmpeg_listens_to_a_room_through_the_servers_sdp(
    gallery_dir,
    server_process,
    namespace,
    tmp_path,
):
    server = server_process(gallery_dir, *_mcast_range())
    with urllib.request.urlopen(f"{server.url}/worlds/gallery/rooms/1.sdp") as reply:
        assert reply.headers["Content-Type"] == "application/sdp"
        description = reply.read()
    (tmp_path / "room.sdp").write_bytes(description)
    heard = _heard(namespace, tmp_path, room_from_sdp(description))
    assert len(heard) >= 2 * 8000  # a second of 8 kHz mono
    # What ffmpeg decoded is a stretch of exactly what was sent, from whichever packet it
    # heard first.
    at = test_sdp.sent_samples(8 * 50).astype("<i2").tobytes().find(heard)
    assert at >= 0 and at % 2 == 0


def _heard(netns: str, folder, room) -> bytes:
    """A second of what ffmpeg, in `netns`, decodes from `folder`/room.sdp while SENDER
    talks in the room."""
    inside = ["ip", "netns", "exec", netns]
    voice = [*inside, sys.executable, "-c", test_sdp.SENDER, room.group, str(room.port), "8"]
    ear = [*inside, "ffmpeg", "-loglevel", "error", "-nostdin", "-protocol_whitelist",
           "file,udp,rtp", "-i", "room.sdp", "-t", "1", "-f", "s16le", "-y",
           "heard.raw"]  # fmt: skip
    with subprocess.Popen(voice, cwd=REPO) as talker:
        try:
            subprocess.run(ear, cwd=folder, check=True, capture_output=True, timeout=30)
        finally:
            talker.kill()
    return (folder / "heard.raw").read_bytes()
