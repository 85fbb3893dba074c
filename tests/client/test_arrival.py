"""Arriving in a world a hostile server describes: a manifest with no rooms is one clear line
and a non-zero exit (the real `cuvr-client --headless` against a loopback server), and a spawn
outside every room puts the client inside its spawn room instead, also one that is only ever
the back side of its walls; a session put in a room whose geometry is still to come stands in
it once it comes."""

from __future__ import annotations

import math
import subprocess
import sys
import threading
import time

import pytest

from client.net.scene import SceneError
from client.session import Session, SessionConfig
from protocol import scene
from tests.client.conftest import REPO, step_sessions, two_rooms
from tests.client.test_hostile_room_geometry import _served
from tests.client.test_texture_budget import _scene_server
from tests.protocol.test_scene import VECTORS
from worlds.builder import RoomSpec, build_world, spawn
from worlds.model import NO_INDEX, World
from worlds.validate import has_errors, validate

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


DAIS = [(4, 2), (8, 2), (8, 6), (4, 6)]
SIDES = ("upper", "middle", "lower", "xoff", "yoff")


def hall_with_a_back_only_dais() -> World:
    """A hall (0..12 x 0..8) round a raised dais (room 1) whose walls all face the hall: the
    dais is the back of every wall it has, the front of none."""
    rooms = [RoomSpec("hall", [(0, 0), (12, 0), (12, 8), (0, 8)], holes=[DAIS]),
             RoomSpec("dais", DAIS, floor=0.5)]  # fmt: skip
    world = build_world(rooms, [spawn(2, 2)], name="dais", base_group="239.255.254.0")
    walls = world.walls.copy()
    flip = walls["front"] == 1
    for a, b in (("v0", "v1"), ("front", "back"), *((f"front_{s}", f"back_{s}") for s in SIDES)):
        walls[a][flip], walls[b][flip] = walls[b][flip], walls[a][flip]
    return world.with_changes(walls=walls)


def test_the_dais_world_is_sound_and_its_dais_only_ever_a_back_side() -> None:
    world = hall_with_a_back_only_dais()
    assert not has_errors(validate(world)), validate(world)
    walls = world.walls
    assert not (walls["front"] == 1).any() and (walls["back"] == 1).sum() == len(DAIS)


@pytest.mark.parametrize(
    "world, x, y, room",
    [
        ("two", 500.0, -500.0, 1),  # far outside, naming the east room
        ("two", 10.0, 7.0, 0),  # just north of the shared wall, naming the west room
        ("two", 1e300, 1e300, 0),  # finite but absurd
        ("dais", 500.0, -500.0, 1),  # naming a room that fronts no wall
    ],
)
def test_a_spawn_outside_every_room_arrives_inside_its_room(world, x: float, y: float, room: int):
    built = two_rooms("astray", 30) if world == "two" else hall_with_a_back_only_dais()
    manifest, held, _ = _served(built)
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


def test_a_session_teleported_ahead_of_its_rooms_geometry_stands_in_it_when_it_comes() -> None:
    """The stream brings the east room after connect has returned (it waits for the spawn
    room only): a session put in east before then is in no room yet, and must be in east,
    and join its group, once east's geometry arrives."""
    manifest, held, _ = _served(two_rooms("late", 31))
    manifest = scene.Manifest(
        manifest.world, 1, manifest.rooms, (scene.SpawnPoint(3.0, 3.0, 0.0, 0.0, 0),),
        manifest.chunks, manifest.server_key, UPDATE, (), (),
    )  # fmt: skip
    east = manifest.room_geometry(1).id
    release = threading.Event()
    with _scene_server(manifest, held, {east: held.pop(east)}, release) as url:
        session = Session(SessionConfig(url, manifest.world, "ada", 64, 48))
        try:
            session.connect(time.monotonic)
            assert session.assembled.rooms_present == {0}
            session.teleport(29.5, 3.0, math.pi)
            assert session.room == NO_INDEX, "east has not arrived: (29.5, 3) is in no room"
            release.set()
            assert step_sessions([session], 10, lambda: 1 in session.rooms_in_reach), (
                f"east arrived ({sorted(session.assembled.rooms_present)}) but the session "
                f"stands in room {session.room} and reaches {sorted(session.rooms_in_reach)}"
            )
            assert session.room == 1
        finally:
            release.set()
            session.close(time.monotonic())
