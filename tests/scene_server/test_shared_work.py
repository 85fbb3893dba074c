"""Work the server does once and shares between clients (a pose's chunk order, a version's
encoded manifest) survives one of those clients going away while it is being done.

Before the shield, the first waiter's cancellation (a client disconnecting) cancelled the
shared future: every client waiting with it got CancelledError, and the cache kept the
cancelled future, so every later client at that pose (or asking for that manifest) did too.
"""

from __future__ import annotations

import asyncio
import gzip
from pathlib import Path

import pytest

from protocol import scene
from scene_server.config import ServerConfig
from scene_server.manifest import encoded_manifest, manifest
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
    assert decoded == manifest(hosted, server.allocator, server.public_key_hex)
    assert set(hosted.state.manifests) == {"identity", "gzip"}  # made once, then shared
