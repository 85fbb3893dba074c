"""Generate the sample worlds and their textures: `python -m worlds.samples.make_samples`.

Textures are 64x64 procedural images from a fixed seed, so regenerating gives the same
pictures. Coordinates are metres, y to the north.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np

from worlds.builder import RoomSpec, WallOverride, build_world, cylinder, exhibit, spawn
from worlds.model import Texture, WallFlag, World
from worlds.samples import SAMPLES_DIR
from worlds.usd_store import save_world

SIZE = 64
NORTH, SOUTH = math.pi / 2, -math.pi / 2


def _noise(rng: np.random.Generator, scale: int) -> np.ndarray:
    """Smooth value noise in 0..1 with features about `scale` texels wide."""
    coarse = rng.random((SIZE // scale + 1, SIZE // scale + 1)).astype(np.float32)
    return cv2.resize(coarse, (SIZE, SIZE), interpolation=cv2.INTER_CUBIC).clip(0, 1)


def _tint(value: np.ndarray, dark: tuple[int, int, int], light: tuple[int, int, int]) -> np.ndarray:
    dark_rgb, light_rgb = np.array(dark, np.float32), np.array(light, np.float32)
    return (dark_rgb + value[..., None] * (light_rgb - dark_rgb)).astype(np.uint8)


def brick(rng: np.random.Generator) -> np.ndarray:
    y, x = np.mgrid[:SIZE, :SIZE]
    row = y // 8
    mortar = (y % 8 == 0) | ((x + 8 * (row % 2)) % 16 == 0)
    return _tint(np.where(mortar, 0.9, 0.25 + 0.3 * _noise(rng, 4)), (110, 40, 30), (230, 220, 200))


def wood(rng: np.random.Generator) -> np.ndarray:
    y, x = np.mgrid[:SIZE, :SIZE]
    grain = 0.5 + 0.5 * np.sin(x / 2.0 + 6 * _noise(rng, 16))
    plank = (y % 16 == 0).astype(np.float32)
    return _tint(np.clip(0.3 + 0.5 * grain - plank, 0, 1), (90, 55, 25), (190, 140, 80))


def tiles(rng: np.random.Generator) -> np.ndarray:
    y, x = np.mgrid[:SIZE, :SIZE]
    grout = (x % 16 == 0) | (y % 16 == 0)
    checker = ((x // 16 + y // 16) % 2).astype(np.float32)
    return _tint(np.where(grout, 0.1, 0.6 + 0.3 * checker), (60, 60, 70), (235, 235, 225))


def carpet(rng: np.random.Generator) -> np.ndarray:
    return _tint(0.4 * _noise(rng, 8) + 0.6 * rng.random((SIZE, SIZE)), (60, 20, 40), (150, 60, 90))


def marble(rng: np.random.Generator) -> np.ndarray:
    y, x = np.mgrid[:SIZE, :SIZE]
    veins = np.abs(np.sin((x + y) / 6.0 + 8 * _noise(rng, 16)))
    return _tint(0.55 + 0.45 * veins, (120, 120, 125), (245, 245, 240))


def stone(rng: np.random.Generator) -> np.ndarray:
    return _tint(0.5 * _noise(rng, 8) + 0.3 * _noise(rng, 2) + 0.2, (50, 50, 55), (150, 145, 140))


def plaster(rng: np.random.Generator) -> np.ndarray:
    return _tint(0.8 + 0.2 * _noise(rng, 4), (200, 195, 185), (250, 248, 240))


def metal(rng: np.random.Generator) -> np.ndarray:
    y, _ = np.mgrid[:SIZE, :SIZE]
    return _tint(0.5 + 0.3 * np.sin(y / 1.5) * _noise(rng, 32), (80, 85, 95), (200, 205, 215))


def painting(rng: np.random.Generator) -> np.ndarray:
    """A little abstract canvas: coloured discs on a wash, in a frame."""
    canvas = _tint(
        _noise(rng, 32), tuple(rng.integers(0, 128, 3)), tuple(rng.integers(128, 256, 3))
    )
    for _ in range(6):
        centre = tuple(int(v) for v in rng.integers(8, SIZE - 8, 2))
        colour = tuple(int(v) for v in rng.integers(0, 256, 3))
        cv2.circle(canvas, centre, int(rng.integers(3, 12)), colour, -1, cv2.LINE_AA)
    cv2.rectangle(canvas, (0, 0), (SIZE - 1, SIZE - 1), (120, 90, 30), 3)
    return canvas


TEXTURES: dict[str, Callable[[np.random.Generator], np.ndarray]] = {
    "brick": brick,
    "wood": wood,
    "tiles": tiles,
    "carpet": carpet,
    "marble": marble,
    "stone": stone,
    "plaster": plaster,
    "metal": metal,
    **{f"painting-{n}": painting for n in ("dawn", "harbour", "orchard", "storm", "garden")},
}


def shared_texture(name: str) -> Texture:
    return Texture(name, f"../textures/{name}.png")


def box(x0: float, y0: float, x1: float, y1: float) -> list[tuple[float, float]]:
    return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]


def museum() -> World:
    room = dict(wall_tex="plaster", ceiling_tex="plaster", floor_tex="wood", ceiling=4.0)
    passage = dict(wall_tex="plaster", ceiling_tex="plaster", floor_tex="marble", ceiling=3.0)
    rooms = [
        RoomSpec("lobby", box(0, 0, 10, 8), **{**room, "floor_tex": "marble"}),
        RoomSpec("east passage", box(10, 3, 11, 5), **passage),
        RoomSpec("impressionists", box(11, 0, 21, 8), **room),
        RoomSpec("north passage", box(4, 8, 6, 9), **passage),
        RoomSpec("moderns", box(0, 9, 10, 17), **room),
        RoomSpec("sculpture court", box(11, 9, 21, 17), holes=[box(15, 12, 17, 14)], **room),
        RoomSpec("court passage", box(15, 8, 17, 9), **passage),
    ]
    things = [
        spawn(5, 2, NORTH),
        spawn(3, 2, NORTH),
        exhibit(13.5, 0.05, NORTH, "painting-dawn", 1.6, 1.2, z=1.2),
        exhibit(18.5, 0.05, NORTH, "painting-harbour", 1.6, 1.2, z=1.2),
        exhibit(20.95, 4, math.pi, "painting-orchard", 1.2, 1.6, z=1.0),
        exhibit(2.5, 16.95, SOUTH, "painting-storm", 2.0, 1.4, z=1.2),
        exhibit(7.5, 16.95, SOUTH, "painting-garden", 1.4, 1.4, z=1.2),
        exhibit(16, 11.9, SOUTH, "video:sculpture-turntable", 1.0, 1.5, z=0.5),
    ]
    return build_world(
        rooms, things, textures=_declared("painting-"), name="museum", base_group="239.255.10.0"
    )


def mall() -> World:
    shop = dict(wall_tex="plaster", ceiling_tex="plaster", ceiling=3.5)
    rooms = [
        RoomSpec("concourse", box(0, 0, 40, 8), floor_tex="tiles", wall_tex="brick",
                 ceiling_tex="metal", ceiling=6.0),
        RoomSpec("bookshop", box(1, 8, 9, 15), floor_tex="carpet", **shop),
        RoomSpec("cafe", box(11, 8, 19, 15), floor=0.2, floor_tex="wood", **shop),
        RoomSpec("electronics", box(21, 8, 29, 15), floor_tex="tiles", **shop),
        RoomSpec("florist", box(31, 8, 39, 15), floor_tex="stone", **shop),
        RoomSpec("pharmacy", box(1, -7, 9, 0), floor_tex="tiles", **shop),
        RoomSpec("shoes", box(11, -7, 19, 0), floor_tex="carpet", **shop),
        RoomSpec("toys", box(21, -7, 29, 0), floor_tex="wood", **shop),
    ]  # fmt: skip
    things = [spawn(2, 4), spawn(20, 4), spawn(38, 4, math.pi), cylinder(34, 3, facets=6)]
    return build_world(rooms, things, name="mall", base_group="239.255.20.0")


OFFICE_PEOPLE = ("dave", "alice", "bob", "carol")


def office() -> World:
    """A corridor whose north wall has a window into each office (a fixed camera there)."""
    style = dict(wall_tex="plaster", ceiling_tex="plaster", floor_tex="carpet", ceiling=2.8)
    rooms = [RoomSpec("corridor", box(0, 0, 24, 3), **style)]
    overrides = []
    for k, person in enumerate(OFFICE_PEOPLE):
        x = 6 * k
        # 0.2 m of solid wall between neighbouring offices and between office and corridor.
        rooms.append(RoomSpec(f"office {person}", box(x, 3.2, x + 5.8, 8), **style))
        rooms.append(RoomSpec(f"door {person}", box(x + 4.6, 3, x + 5.6, 3.2),
                              **{**style, "ceiling": 2.2, "floor_tex": "wood"}))  # fmt: skip
        overrides.append(WallOverride((x + 5.1, 3.2), WallFlag.DOOR, texture="wood"))
        window_start = 0 if k == 0 else x - 0.4
        overrides.append(
            WallOverride(((window_start + x + 4.6) / 2, 3), WallFlag.WINDOW,
                         source=f"camera:office-{person}")
        )  # fmt: skip
    rooms.append(RoomSpec("meeting room", box(24, 0, 30, 8), **{**style, "floor_tex": "wood"}))
    things = [spawn(1, 1.5), spawn(2, 1.5), exhibit(29.95, 4, math.pi, "video:whiteboard", 2, 1.2)]
    return build_world(rooms, things, overrides, name="office", base_group="239.255.30.0")


def dungeon() -> World:
    """Stairs up to a pillared hall, a door and a treasure room with the cylinder."""
    dark = dict(wall_tex="stone", floor_tex="stone", ceiling_tex="stone", light=0.5)
    rooms = [
        RoomSpec("entrance", box(0, 0, 8, 8), ceiling=3.0, **dark),
        *(
            RoomSpec(f"step {n + 1}", box(8 + n, 2, 9 + n, 6), floor=0.25 * (n + 1),
                     ceiling=3.0 + 0.25 * n, **dark)
            for n in range(3)
        ),
        RoomSpec("pillar hall", box(11, 0, 19, 8), holes=[box(14, 3, 16, 5)], floor=1.0,
                 ceiling=4.5, **{**dark, "wall_tex": "brick"}),
        RoomSpec("door", box(19, 3, 19.5, 5), floor=1.0, ceiling=3.2,
                 **{**dark, "wall_tex": "metal"}),
        RoomSpec("treasury", box(19.5, 0, 27.5, 8), floor=0.6, ceiling=3.6,
                 **{**dark, "floor_tex": "marble", "light": 0.9}),
    ]  # fmt: skip
    overrides = [
        WallOverride((19, 4), WallFlag.DOOR, texture="wood"),
        WallOverride((19.5, 4), WallFlag.DOOR, texture="wood"),
    ]
    things = [spawn(2, 4), spawn(2, 2), cylinder(23.5, 4, facets=8, radius=1.2, speed=0.4)]
    return build_world(rooms, things, overrides, name="dungeon", base_group="239.255.40.0")


SAMPLES: dict[str, Callable[[], World]] = {
    "museum": museum,
    "mall": mall,
    "office": office,
    "dungeon": dungeon,
}


def _declared(prefix: str) -> list[Texture]:
    return [shared_texture(name) for name in TEXTURES if name.startswith(prefix)]


def with_shared_textures(world: World) -> World:
    return world.with_changes(textures=tuple(shared_texture(t.name) for t in world.textures))


def write_textures() -> None:
    folder = SAMPLES_DIR / "textures"
    folder.mkdir(exist_ok=True)
    for seed, (name, make) in enumerate(TEXTURES.items()):
        image = make(np.random.default_rng(seed))
        cv2.imwrite(str(folder / f"{name}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))


def main() -> None:
    write_textures()
    for name, make in SAMPLES.items():
        target = SAMPLES_DIR / name / f"{name}.usda"
        save_world(with_shared_textures(make()), target)
        print(f"wrote {target}")


if __name__ == "__main__":
    main()
