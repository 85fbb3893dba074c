"""Arriving in a world a hostile server describes: a manifest with no rooms is one clear line
and a non-zero exit (the real `cuvr-client --headless` against a loopback server), and a spawn
outside every room puts the client inside its spawn room instead."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from client.net.scene import SceneError
from client.session import Session, SessionConfig
from protocol import scene
from tests.client.conftest import REPO, step_sessions, two_rooms
from tests.client.test_hostile_room_geometry import _served
from tests.client.test_texture_budget import _scene_server
from tests.protocol.test_scene import VECTORS

UPDATE = scene.ChannelRef("239.255.254.30", 50010)


def _roomless(world: str) -> scene.Manifest:
    return scene.Manifest(world, 1, (), (), (), VECTORS["public_key"], UPDATE, (), ())


def test_a_world_without_rooms_is_one_line_and_a_failed_exit() -> None:
    with _scene_server(_roomless("hollow"), {}) as url:
        command = [sys.executable, "-m", "tools.client_cli", "--server", url, "--world",
                   "hollow", "--name", "ada", "--headless", "--no-video", "--no-audio"]  # fmt: skip
        done = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 1, done.stderr
    assert "Traceback" not in done.stderr
    lines = [line for line in done.stderr.splitlines() if line.startswith("cuvr-client:")]
    assert len(lines) == 1, done.stderr
    assert "the server's world 'hollow' has no rooms" in lines[0]


def test_connect_refuses_a_world_without_rooms() -> None:
    with _scene_server(_roomless("hollow"), {}) as url:
        session = Session(SessionConfig(url, "hollow", "ada", 64, 48))
        try:
            with pytest.raises(SceneError, match="has no rooms"):
                session.connect(time.monotonic)
        finally:
            session.link.close()


@pytest.mark.parametrize(
    "x, y, room",
    [
        (500.0, -500.0, 1),  # far outside, naming the east room
        (10.0, 7.0, 0),  # just north of the shared wall, naming the west room
        (1e300, 1e300, 0),  # finite but absurd
    ],
)
def test_a_spawn_outside_every_room_arrives_inside_its_room(x: float, y: float, room: int):
    manifest, held, _ = _served(two_rooms("astray", 30))
    spawn = scene.SpawnPoint(x, y, 0.0, 0.0, room)
    manifest = scene.Manifest(
        manifest.world, 1, manifest.rooms, (spawn,), manifest.chunks, manifest.server_key,
        UPDATE, (), (),
    )  # fmt: skip
    with _scene_server(manifest, held) as url:
        session = Session(SessionConfig(url, manifest.world, "ada", 64, 48))
        session.connect(time.monotonic)
        try:
            arrived = (session.x, session.y, session.room)
            assert session.compiled.room_at(session.x, session.y) == room
            session.motion.forward = 1.0
            step_sessions([session], 0.5)  # and it can walk from there
        finally:
            session.close(time.monotonic())
    assert arrived[2] == room
