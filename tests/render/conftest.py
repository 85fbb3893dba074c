"""Worlds and cameras the renderer tests share: builder worlds, Freedoom maps, random poses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from client.render.renderer import Camera
from worlds.builder import RoomSpec, WallOverride, build_world, spawn
from worlds.compiled import CompiledWorld, compile_world
from worlds.model import WallFlag
from worlds.synthetic import building_world, lattice_world

FREEDOOM2 = Path("/usr/share/games/doom/freedoom2.wad")
DOOM_EYE_HEIGHT = 41 / 32  # Doom's view height, 41 units, at the importer's 32 units/m


def stepped_rooms():
    """A hall with a pillar (a hole), a raised closet with a low ceiling, and a sunken
    corridor with a window-like portal (the neighbour's floor higher and ceiling lower)."""
    hall = RoomSpec("hall", [(0, 0), (10, 0), (10, 10), (0, 10)], [[(4, 4), (5, 4), (5, 5),
                    (4, 5)]], ceiling=4.0, light=0.9)  # fmt: skip
    closet = RoomSpec("closet", [(10, 3), (14, 3), (14, 7), (10, 7)], floor=0.5, ceiling=2.5,
                      light=0.6, wall_tex="brick")  # fmt: skip
    corridor = RoomSpec("corridor", [(0, 10), (3, 10), (3, 20), (0, 20)], floor=-0.5,
                        ceiling=3.0, light=0.7)  # fmt: skip
    niche = RoomSpec("niche", [(3, 14), (5, 14), (5, 16), (3, 16)], floor=1.0, ceiling=2.2)
    return build_world([hall, closet, corridor, niche], [spawn(2, 2)])


def rotated_star():
    """Irregular (non-axis-aligned, non-convex) rooms joined by slanted portals."""
    centre = RoomSpec("centre", [(0, -3), (3, 0), (0, 3), (-3, 0)], ceiling=3.5)
    rooms = [centre]
    corners = [((0, -3), (3, 0)), ((3, 0), (0, 3)), ((0, 3), (-3, 0)), ((-3, 0), (0, -3))]
    for i, (a, b) in enumerate(corners):
        mx, my = (a[0] + b[0]) / 2, (a[1] + b[1]) / 2
        tip = (mx * 3.1, my * 3.1)
        notch = (mx * 2.0 + (b[0] - a[0]) * 0.1, my * 2.0 + (b[1] - a[1]) * 0.1)
        rooms.append(RoomSpec(f"arm{i}", [a, tip, notch, b], floor=0.3 * i,
                              ceiling=2.6 + 0.4 * i))  # fmt: skip
    return build_world(rooms, [spawn(0, 0)])


@pytest.fixture(scope="session")
def builder_worlds() -> dict[str, CompiledWorld]:
    worlds = {"stepped": stepped_rooms(), "star": rotated_star(), "lattice": lattice_world(6, 5),
              "fine_lattice": lattice_world(5, 4, segments=10),
              "building": building_world(5, 4, segments=30)}  # fmt: skip
    return {name: compile_world(world) for name, world in worlds.items()}


@pytest.fixture(scope="session")
def window_world() -> CompiledWorld:
    room = RoomSpec("office", [(0, 0), (6, 0), (6, 6), (0, 6)])
    window = WallOverride((6, 3), flags=WallFlag.WINDOW, source="camera:lobby")
    return compile_world(build_world([room], [spawn(1, 3)], [window]))


@pytest.fixture(scope="session")
def freedoom():
    """Freedoom map `name` compiled (placeholder textures: depth and images need no art)."""
    if not FREEDOOM2.is_file():
        pytest.skip(f"{FREEDOOM2} not installed (Debian package freedoom)")
    from worlds.doom import import_map
    from worlds.wad import read_wad

    wad = read_wad(FREEDOOM2)
    cache: dict[str, CompiledWorld] = {}

    def load(name: str) -> CompiledWorld:
        if name not in cache:
            cache[name] = compile_world(import_map(wad, name).world)
        return cache[name]

    return load


def random_cameras(
    compiled: CompiledWorld, count: int, seed: int, eye_height: float = 1.6
) -> list[Camera]:
    """Cameras at random points of random rooms (rooms tall enough to stand in), eye height
    above the floor, random yaw."""
    rng = np.random.default_rng(seed)
    rooms = compiled.world.rooms
    tall = np.flatnonzero(rooms["ceiling"] - rooms["floor"] > eye_height + 0.1)
    cameras: list[Camera] = []
    while len(cameras) < count:
        room = int(rng.choice(tall))
        x0, y0, x1, y1 = compiled.room_bounds[room]
        x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
        if compiled.room_at(x, y) != room:
            continue
        z = float(rooms["floor"][room]) + eye_height
        cameras.append(Camera(x, y, z, rng.uniform(-np.pi, np.pi)))
    return cameras


@pytest.fixture(scope="session")
def cameras():
    return random_cameras
