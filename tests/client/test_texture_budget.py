"""The client's texture budget against hostile manifests: a loopback scene server (aiohttp, in a
thread) that lists one tiny chunk under thousands of textures at a high mip level, and a real
session that joins it; and real worlds, whose textures the budget must leave alone."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from aiohttp import web
from hypothesis import given
from hypothesis import strategies as st

from client.net import scene as net
from client.net.assembly import (
    MAX_WORLD_TEXTURES,
    PLACEHOLDER_BYTES,
    TEXTURE_BUDGET_BYTES,
    assemble_partial,
    full_shape,
    full_size,
)
from client.session import Session, SessionConfig
from protocol import scene
from scene_server.manifest import chunk_ref
from tests.client.conftest import step_sessions, two_rooms
from tests.protocol.test_scene import VECTORS
from worlds.chunks import encode_container, pack_world
from worlds.compiled import compile_world
from worlds.model import NO_INDEX, SIDE_TEXTURES, Texture, World
from worlds.usd_store import load_textures, load_world

REPO = Path(__file__).resolve().parents[2]
FREEDOOM2 = Path("/usr/share/games/doom/freedoom2.wad")
FLOOD = 3000  # textures naming the one tiny chunk: 3000 x 512 x 512 x 3 = 2.2 GiB unbounded


def _png(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    assert ok
    return data.tobytes()


def _mip_ref(data: bytes, name: str, level: int) -> scene.ChunkRef:
    return scene.ChunkRef(scene.chunk_id(data), len(data), scene.ChunkKind.TEXTURE_MIP, name, level)


def _manifest(world: World, extra: list[tuple[scene.ChunkRef, list[str]]]) -> tuple:
    """`world` packed, with a manifest listing its geometry and, as texture levels, only the
    `extra` chunks, each under the texture names given; and every chunk's bytes by id."""
    packed = pack_world(compile_world(world, {}))
    geometry = [packed.chunks[packed.meta], *(packed.chunks[r] for r in packed.rooms)]
    refs = [chunk_ref(world, c) for c in geometry] + [ref for ref, _ in extra]
    index = {ref.id: i for i, ref in enumerate(refs)}
    rooms = tuple(
        scene.RoomEntry(
            name,
            (0.0, 0.0, 30.0, 6.0),
            (1 - i,),
            scene.ChannelRef(world.channels[i].group, world.channels[i].port),
            (index[packed.rooms[i]],),
        )
        for i, name in enumerate(world.room_names)
    )
    textures = tuple(
        scene.TextureEntry(name, (index[ref.id],)) for ref, names in extra for name in names
    )
    update = scene.ChannelRef(world.channels[0].group.rsplit(".", 1)[0] + ".200", 50010)
    spawn = scene.SpawnPoint(3.0, 3.0, 0.0, 0.0, 0)
    manifest = scene.Manifest(
        world.name, 1, rooms, (spawn,), tuple(refs), VECTORS["public_key"], update, (), textures
    )
    return manifest, {c.id: c.data for c in geometry}


@contextlib.contextmanager
def _scene_server(
    manifest: scene.Manifest, chunks: dict[str, bytes], later: dict[str, bytes] | None = None,
    release: threading.Event | None = None,
) -> Iterator[str]:  # fmt: skip
    """A loopback server answering the manifest, its chunks, and a stream sending them all;
    the `later` chunks only once `release` is set (a stream that is slow to bring them)."""
    body = scene.encode_manifest(manifest)
    later = later or {}
    refs = {ref.id: ref for ref in manifest.chunks}

    async def get_manifest(_: web.Request) -> web.Response:
        return web.Response(body=body, content_type="application/json")

    async def get_chunk(request: web.Request) -> web.Response:
        data = chunks.get(request.match_info["id"])
        if data is None and release is not None and release.is_set():
            data = later.get(request.match_info["id"])
        return web.Response(body=data) if data is not None else web.Response(status=404)

    async def stream(request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse()
        await ws.prepare(request)
        await ws.receive()  # the Hello

        async def send(held: dict[str, bytes]) -> None:
            for chunk_id, data in held.items():
                await ws.send_bytes(scene.encode_binary_frame(scene.Chunk(refs[chunk_id], data)))

        await send(chunks)
        if later:
            await asyncio.to_thread(release.wait)
            await send(later)
        async for _ in ws:  # poses, until the client goes
            pass
        return ws

    app = web.Application()
    app.router.add_get(f"/worlds/{manifest.world}", get_manifest)
    app.router.add_get("/chunks/{id}", get_chunk)
    app.router.add_get(f"/worlds/{manifest.world}/stream", stream)
    loop = asyncio.new_event_loop()
    runner = web.AppRunner(app, shutdown_timeout=1)
    loop.run_until_complete(runner.setup())
    site = web.TCPSite(runner, "127.0.0.1", 0)
    loop.run_until_complete(site.start())
    port = runner.addresses[0][1]
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        asyncio.run_coroutine_threadsafe(runner.cleanup(), loop).result(timeout=10)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(timeout=5)
        loop.close()


def _flood_world() -> tuple[World, list[str]]:
    world = two_rooms("flood", 27)
    flood = [f"flood-{i}" for i in range(FLOOD)]
    declared = tuple(Texture(n, "") for n in flood) + world.textures  # the real ones last
    walls = world.walls.copy()
    for side in SIDE_TEXTURES:
        walls[side][walls[side] >= 0] += FLOOD
    rooms = world.rooms.copy()
    for flat in ("floor_tex", "ceiling_tex"):
        rooms[flat][rooms[flat] >= 0] += FLOOD
    return world.with_changes(textures=declared, walls=walls, rooms=rooms), flood


def _bytes_per_name(textures: dict[str, np.ndarray], world: World) -> int:
    """What the atlas's full-size level holds: each name's image, or its placeholder."""
    return sum(
        textures[n].nbytes if n in textures else PLACEHOLDER_BYTES for n in set(world.texture_names)
    )


def test_a_flood_of_textures_on_one_tiny_chunk_stays_within_the_budget(caplog) -> None:
    world, flood = _flood_world()
    texels = np.arange(12, dtype=np.uint8).reshape(2, 2, 3)
    tiny = _png(texels)  # claimed level 8: 512x512
    huge = _png(np.full((2048, 2048, 3), 90, np.uint8))  # a level 0 four times too big a side
    real = list(world.texture_names[FLOOD:])
    extra = [(_mip_ref(tiny, "tiny", 8), real + flood[2:]), (_mip_ref(huge, "huge", 0), flood[:2])]
    manifest, chunks = _manifest(world, extra)
    chunks |= {scene.chunk_id(tiny): tiny, scene.chunk_id(huge): huge}
    caplog.set_level(logging.WARNING, logger=net.__name__)
    with _scene_server(manifest, chunks) as url:
        session = Session(SessionConfig(url, "flood", "alice", 160, 120))
        session.connect(time.monotonic)
        try:
            held = lambda: len(session.link.shared.chunks) == len(chunks)  # noqa: E731
            assert step_sessions([session], 20, held)
            session._follow_world(time.monotonic(), force=True)
            for _ in range(3):  # more rebuilds: still one warning
                session.link.assemble()
            step_sessions([session], 1.0)
            assembled, compiled = session.assembled, session.compiled
        finally:
            session.close(time.monotonic())
    textures = assembled.textures
    assert assembled.refused is not None and assembled.refused.textures > 0
    assert _bytes_per_name(textures, assembled.world) <= TEXTURE_BUDGET_BYTES
    assert sum({id(a): a.nbytes for a in textures.values()}.values()) <= 2 * 512 * 512 * 3
    assert compiled.mips.texels.nbytes <= TEXTURE_BUDGET_BYTES * 4 / 3  # with the mip chains
    shown = {
        assembled.world.texture_names[i]
        for i in np.concatenate([assembled.world.walls[s] for s in SIDE_TEXTURES])
        if i >= 0
    }
    assert shown and shown <= set(textures)  # what the walls show won over the flood
    np.testing.assert_array_equal(textures[real[0]], texels.repeat(256, 0).repeat(256, 1))
    assert textures[flood[0]].shape == (512, 512, 3)  # the 2048-texel level 0, shrunk
    warnings = [r for r in caplog.records if "'flood'" in r.getMessage()]
    assert len(warnings) == 1 and "MiB" in warnings[0].getMessage()
    assert not any(r.exc_info for r in caplog.records)


def test_texture_names_past_the_cap_are_dropped_and_out_of_range_surfaces_untextured() -> None:
    world = two_rooms("names", 28)
    many = world.textures + tuple(Texture(f"n{i}", "") for i in range(MAX_WORLD_TEXTURES))
    manifest, chunks = _manifest(world.with_changes(textures=many), [])
    walls = world.walls.copy()
    walls["front_middle"][0] = 10**6  # a room chunk's texture column is the server's word
    hostile = encode_container(
        {"kind": "room", "room": 0},
        {
            "room": world.rooms[0:1],
            "walls": walls[walls["front"] == 0],
            "wall_index": np.flatnonzero(walls["front"] == 0).astype(np.int32),
        },
    )
    ref = scene.ChunkRef(scene.chunk_id(hostile), len(hostile), scene.ChunkKind.ROOM)
    rooms = (
        scene.RoomEntry("west", (0.0,) * 4, (), manifest.rooms[0].channel, (len(manifest.chunks),)),
        *manifest.rooms[1:],
    )
    manifest = scene.Manifest(
        manifest.world,
        1,
        rooms,
        manifest.spawns,
        (*manifest.chunks, ref),
        manifest.server_key,
        manifest.update_group,
    )
    assembled = assemble_partial(manifest, chunks | {ref.id: hostile})
    assert assembled is not None
    assert len(assembled.world.textures) == MAX_WORLD_TEXTURES
    assert assembled.refused is not None and assembled.refused.names_dropped == len(world.textures)
    assert assembled.world.walls["front_middle"][0] == NO_INDEX
    for side in SIDE_TEXTURES:
        assert (assembled.world.walls[side] < MAX_WORLD_TEXTURES).all()
    compile_world(assembled.world, assembled.textures)  # compiles with placeholders


@pytest.fixture(scope="module")
def map12(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if not FREEDOOM2.is_file():
        pytest.skip("Debian freedoom is not installed")
    path = tmp_path_factory.mktemp("doom") / "map12.usdc"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "tools.world_cli",
            "import-doom",
            str(FREEDOOM2),
            "MAP12",
            "-o",
            str(path),
        ],
        cwd=REPO,
        check=True,
        capture_output=True,
    )
    return path


def test_the_largest_real_world_keeps_every_texture(map12: Path) -> None:
    """Freedoom2 MAP12 (what `cuvr-world import-doom` makes of it), every chunk held: each
    texture is the server's full-size level, bit for bit, and nothing is refused; with the
    full-size levels not yet arrived, each is the server's level 1 with every texel doubled."""
    world = load_world(map12)
    server = compile_world(world, load_textures(world, map12))
    packed = pack_world(server)
    index = {chunk_id: i for i, chunk_id in enumerate(packed.chunks)}
    channel = scene.ChannelRef("239.255.0.2", 5000)
    rooms = tuple(
        scene.RoomEntry(f"r{r}", (0.0,) * 4, (), channel, (index[packed.rooms[r]],))
        for r in range(len(world.rooms))
    )
    textures = tuple(
        scene.TextureEntry(t.name, tuple(index[c] for c in levels))
        for t, levels in zip(world.textures, packed.texture_levels, strict=True)
    )
    refs = tuple(chunk_ref(world, c) for c in packed.chunks.values())
    manifest = scene.Manifest(
        "map12", 1, rooms, (), refs, VECTORS["public_key"], channel, (), textures
    )
    held = {c.id: c.data for c in packed.chunks.values()}
    assembled = assemble_partial(manifest, held)
    assert assembled is not None and assembled.refused is None
    assert set(assembled.textures) == set(world.texture_names)
    for i, name in enumerate(world.texture_names):
        np.testing.assert_array_equal(assembled.textures[name], _level(server, i, 0), name)
    assert _bytes_per_name(assembled.textures, assembled.world) * 10 < TEXTURE_BUDGET_BYTES
    coarse = {k: v for k, v in held.items() if packed.chunks[k].level != 0}
    assembled = assemble_partial(manifest, coarse)
    for i, name in enumerate(world.texture_names):
        doubled = _level(server, i, 1).repeat(2, 0).repeat(2, 1)
        np.testing.assert_array_equal(assembled.textures[name], doubled, name)


def _level(compiled, texture: int, level: int) -> np.ndarray:
    """Mip `level` of `texture` as the server's compiled atlas holds it."""
    mips = compiled.mips
    row = mips.levels[mips.first_level[texture] + level]
    texels = mips.texels[row["offset"] : row["offset"] + row["width"] * row["height"]]
    return texels.reshape(row["height"], row["width"], 3)


@given(st.integers(1, 600), st.integers(1, 600), st.integers(0, scene.MAX_LEVELS - 1))
def test_the_shape_charged_before_decoding_is_the_shape_built(width, height, level) -> None:
    image = np.zeros((height, width, 3), np.uint8)
    assert full_size(image, level).shape[:2] == full_shape(width, height, level)
