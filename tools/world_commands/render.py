"""`cuvr-world render WORLD --at X,Y,YAW [--size 640x480] -o view.png [--force]`: one view of
a world. An existing image is replaced only with --force.

YAW is in degrees (0 = +x, counter-clockwise); the eye stands --eye metres above the floor of
the room at (X, Y). Exhibits are drawn; participants are not (nobody is connected).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import cv2
import numpy as np

from client.render.renderer import DEFAULT_EYE_HEIGHT, Camera, Renderer, camera_in_room
from client.render.sprites import Sprite, exhibit_sprites
from tools.world_cli import EXIT_OK, add_force_option
from worlds.compiled import CompiledWorld, compile_world
from worlds.errors import WorldError
from worlds.staged import check_image_target, check_new_target, encoded_image, staged
from worlds.validate import require_usable


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "render",
        help="render the view from a point of a world to a PNG",
        description="Render what a participant standing at X,Y facing YAW degrees sees.",
    )
    parser.add_argument("world", type=Path, help="world file (.usda or .usdc)")
    parser.add_argument("--at", required=True, metavar="X,Y,YAW", help="position (m), yaw (deg)")
    add_view_options(parser)
    parser.add_argument("-o", "--output", type=Path, required=True, help="image file (.png)")
    add_force_option(parser)
    parser.set_defaults(run=run)


def add_view_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--size", default="640x480", metavar="WxH", help="frame size")
    parser.add_argument("--fov", type=float, default=90.0, help="horizontal field of view, deg")
    eye_help = f"eye height above the floor, m (default {DEFAULT_EYE_HEIGHT})"
    parser.add_argument("--eye", type=float, default=DEFAULT_EYE_HEIGHT, help=eye_help)
    parser.add_argument("--painter", action="store_true",
                        help="draw back to front (the paper's reference algorithm)")  # fmt: skip


def parse_size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise WorldError(f"--size {text!r}", "is not WxH", "write e.g. 640x480") from None
    if not (1 <= width <= 8192 and 1 <= height <= 8192):
        raise WorldError(f"--size {text!r}", "is out of range", "use 1..8192 per side")
    return width, height


def parse_pose(text: str) -> tuple[float, float, float]:
    try:
        x, y, yaw = (float(part) for part in text.split(","))
    except ValueError:
        raise WorldError(f"--at {text!r}", "is not X,Y,YAW", "write e.g. 2.5,4,90") from None
    return x, y, yaw


def load_compiled(path: Path) -> CompiledWorld:
    from worlds.usd_store import load_textures, load_world  # USD start-up is slow

    world = load_world(path)
    require_usable(world, str(path))
    return compile_world(world, load_textures(world, path))


def world_exhibits(compiled: CompiledWorld) -> list[Sprite]:
    things = compiled.world.things
    rooms = [compiled.room_at(float(t["x"]), float(t["y"])) for t in things]
    floors = np.array([compiled.world.rooms["floor"][r] if r >= 0 else 0.0 for r in rooms])
    return exhibit_sprites(compiled.world, floors)


def placed_camera(compiled: CompiledWorld, x: float, y: float, yaw_degrees: float, args) -> Camera:
    if not 1.0 <= args.fov <= 179.0:
        raise WorldError(f"--fov {args.fov:g}", "is out of range", "use 1..179 degrees")
    if not math.isfinite(yaw_degrees):
        raise WorldError(f"yaw {yaw_degrees:g}", "is not a number", "write degrees, e.g. 90")
    room = compiled.room_at(x, y)
    if room < 0:
        raise WorldError(f"({x:g}, {y:g})", "is outside every room of the world",
                         "pick a point inside a room (cuvr-world map draws them)")  # fmt: skip
    rooms = compiled.world.rooms
    headroom = float(rooms["ceiling"][room] - rooms["floor"][room])
    if not 0.0 < args.eye < headroom:
        raise WorldError(
            f"--eye {args.eye:g}",
            f"is not between floor and ceiling of room {compiled.world.room_names[room]!r}",
            f"use a height above 0 and below {headroom:g} m",
        )
    camera = camera_in_room(compiled, x, y, math.radians(yaw_degrees), args.eye)
    return Camera(camera.x, camera.y, camera.z, camera.yaw, args.fov)


def run(args: argparse.Namespace) -> int:
    width, height = parse_size(args.size)
    x, y, yaw = parse_pose(args.at)
    check_image_target(args.output)
    check_new_target(args.output, args.force)
    compiled = load_compiled(args.world)
    frame = np.zeros((height, width, 3), np.uint8)
    camera = placed_camera(compiled, x, y, yaw, args)
    Renderer(width, height).render(compiled, camera, world_exhibits(compiled), out=frame,
                                   painter=args.painter)  # fmt: skip
    image = encoded_image(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), args.output)
    with staged(args.output) as (partial,):
        partial.write_bytes(image)
    print(f"{args.output}: {width}x{height} view from ({x:g}, {y:g}) facing {yaw:g} deg")
    return EXIT_OK
