"""`cuvr-world new OUT.usda [--template NAME]`: start a world from an empty room or a sample.

The template's textures are copied into `textures/` beside the new world, so it stands alone.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from tools.world_cli import EXIT_OK, add_force_option, refuse_existing
from worlds import samples
from worlds.builder import RoomSpec, build_world, spawn
from worlds.model import Texture, World
from worlds.staged import write_by_content

EMPTY = "empty"


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "new",
        help="create a world from a template (an empty room or a sample world)",
        description="Create a world from a template: an empty 8 x 8 m room, or one of the "
        f"sample worlds ({', '.join(samples.list_samples())}).",
    )
    parser.add_argument("output", type=Path, help="world file to create (.usda or .usdc)")
    parser.add_argument("-t", "--template", default=EMPTY, choices=(EMPTY, *samples.list_samples()))
    parser.add_argument("--name", help="the world's name (default: the file name)")
    add_force_option(parser)
    parser.set_defaults(run=run)


def empty_world(name: str) -> World:
    room = RoomSpec("room", [(0, 0), (8, 0), (8, 8), (0, 8)], floor_tex="wood",
                    wall_tex="plaster", ceiling_tex="plaster")  # fmt: skip
    return build_world([room], [spawn(4, 4)], name=name)


def template_world(template: str, name: str) -> tuple[World, Path]:
    """The template world and the folder its texture paths are relative to."""
    from worlds.usd_store import load_world

    if template == EMPTY:
        world = empty_world(name)
        textures = tuple(Texture(t.name, f"{t.name}.png") for t in world.textures)
        return world.with_changes(textures=textures), samples.SAMPLES_DIR / "textures"
    source = samples.path(template)
    return load_world(source).with_changes(name=name), source.parent


def run(args: argparse.Namespace) -> int:
    from worlds.usd_store import save_world

    refuse_existing(args.output, args.force)
    world, source = template_world(args.template, args.name or args.output.stem)
    world = world.with_changes(textures=_copy_textures(world, source, args.output.parent))
    save_world(world, args.output)
    print(f"{args.output}: new world {world.name!r} from template {args.template!r}, "
          f"{len(world.rooms)} rooms, {len(world.textures)} textures")  # fmt: skip
    return EXIT_OK


def _copy_textures(world: World, source_dir: Path, target_dir: Path) -> tuple[Texture, ...]:
    (target_dir / "textures").mkdir(parents=True, exist_ok=True)
    textures = []
    for texture in world.textures:
        source = source_dir / texture.path
        target = Path("textures") / f"{texture.name}.png"
        if source.is_file():  # another world's different NAME.png there is never replaced
            data = source.read_bytes()
            path = write_by_content(target_dir / "textures", texture.name, ".png", data)
            target = path.relative_to(target_dir)
        textures.append(Texture(texture.name, target.as_posix()))
    return tuple(textures)
