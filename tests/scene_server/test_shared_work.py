"""Work the server does once and shares between clients (a pose's chunk order, a version's
encoded manifest) survives one of those clients going away while it is being done.

Before the shield, the first waiter's cancellation (a client disconnecting) cancelled the
shared future: every client waiting with it got CancelledError, and the cache kept the
cancelled future, so every later client at that pose (or asking for that manifest) did too.
"""

from __future__ import annotations

import asyncio
import gzip
import sys
import threading
from pathlib import Path

import aiohttp
import pytest
from aiohttp import web

from protocol import scene
from scene_server.app import create_app
from scene_server.config import ServerConfig
from scene_server.manifest import channels_in_force, encoded_manifest, manifest
from scene_server.schedule import ViewPose, schedule
from scene_server.server import SceneServer
from scene_server.stream import full_order


@pytest.fixture
def map12_server(doom_dir: Path, tmp_path: Path):
    server = SceneServer(ServerConfig(worlds_dir=doom_dir, state_path=tmp_path / "state.sqlite"))
    server.host_directory()
    try:
        yield server
    finally:
        server.close()


async def _one_leaves(work, cache: dict, key) -> tuple[object, object]:
    """Two waiters on `work()`; the first is cancelled while the shared work is pending.
    Returns what the second got and what a later caller gets."""
    leaving, staying = asyncio.create_task(work()), asyncio.create_task(work())
    await asyncio.sleep(0)  # both are waiting on the shared future now
    assert not cache[key].done(), "the work finished before the test could cancel a waiter"
    leaving.cancel()
    return await staying, await work()


def test_a_client_leaving_does_not_cancel_the_order_others_wait_for(map12_server) -> None:
    state = map12_server.worlds["map12"].state
    spawn = state.world.things[0]
    pose = ViewPose(float(spawn["x"]), float(spawn["y"]), 1.0, 0.0)
    staying, later = asyncio.run(_one_leaves(lambda: full_order(state, pose), state.orders, pose))
    expected = tuple(schedule(pose, state.compiled, state.packed))
    assert staying == later == expected


def test_a_client_leaving_does_not_cancel_the_manifest_others_wait_for(map12_server) -> None:
    hosted, server = map12_server.worlds["map12"], map12_server

    def work():
        return encoded_manifest(hosted, server.allocator, server.public_key_hex, "gzip")

    staying, later = asyncio.run(_one_leaves(work, hosted.state.manifests, "identity"))
    assert staying == later
    decoded = scene.decode_manifest(gzip.decompress(staying))
    channels = channels_in_force(hosted.id, hosted.state.world, server.allocator)
    assert decoded == manifest(hosted.id, hosted.state, channels, server.public_key_hex)
    assert set(hosted.state.manifests) == {"identity", "gzip"}  # made once, then shared


def _building_elsewhere() -> bool:
    """Whether a thread other than this one is inside `manifest` right now."""
    me = threading.get_ident()
    for thread, frame in sys._current_frames().items():
        while thread != me and frame is not None:
            if frame.f_code is manifest.__code__:
                return True
            frame = frame.f_back
    return False


def test_the_loop_answers_healthz_while_a_big_manifest_builds(map12_server) -> None:
    """MAP12's manifest (1,661 rooms) is built in a thread: /healthz, served by the same event
    loop, is answered while that thread is still inside the build. Built on the loop, no
    reply could come before the build was over."""
    server, hosted = map12_server, map12_server.worlds["map12"]

    async def scenario() -> tuple[int, int, bytes]:
        runner = web.AppRunner(create_app(server))
        await runner.setup()
        site = web.TCPSite(runner, "127.0.0.1", 0)
        await site.start()
        url = f"http://127.0.0.1:{runner.addresses[0][1]}"
        try:
            async with aiohttp.ClientSession() as session:

                async def fetch() -> bytes:
                    async with session.get(f"{url}/worlds/map12") as reply:
                        assert reply.status == 200
                        return await reply.read()

                manifest_reply = asyncio.create_task(fetch())
                answered = during = 0
                while not manifest_reply.done():
                    async with session.get(f"{url}/healthz") as reply:
                        assert reply.status == 200 and await reply.text() == "ok\n"
                    answered += 1
                    during += _building_elsewhere()
                return answered, during, await manifest_reply
        finally:
            await runner.cleanup()

    version = hosted.state
    channels = channels_in_force(hosted.id, version.world, server.allocator)
    expected = manifest(hosted.id, version, channels, server.public_key_hex)
    answered, during, body = asyncio.run(asyncio.wait_for(scenario(), 60))
    assert during >= 1, f"none of {answered} /healthz replies came while the build ran"
    assert scene.decode_manifest(body) == expected
