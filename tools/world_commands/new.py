"""`cuvr-world new OUT.usda [--template NAME]`: start a world from an empty room or a sample.

The template's textures are copied into `textures/` beside the new world, so it stands alone.
A texture whose image the template lacks gets no path (a placeholder) and a warning: the
`textures/NAME.png` there may be another world's image of that name.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tools.world_cli import EXIT_OK, add_force_option, refuse_existing
from worlds import samples
from worlds.builder import RoomSpec, build_world, spawn
from worlds.errors import WorldError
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

    if args.name is not None and not args.name.strip():
        hint = "give the world a name, or leave --name out to name it after its file"
        raise WorldError(f"--name {args.name!r}", "is empty", hint)
    refuse_existing(args.output, args.force)
    world, source = template_world(args.template, args.name or args.output.stem)
    textures, missing = _copy_textures(world, source, args.output.parent)
    for name, why in missing:
        print(f"cuvr-world new: warning: texture {name!r} of template {args.template!r}: "
              f"{why}; it is drawn as a placeholder", file=sys.stderr)  # fmt: skip
    world = world.with_changes(textures=textures)
    save_world(world, args.output)
    print(f"{args.output}: new world {world.name!r} from template {args.template!r}, "
          f"{len(world.rooms)} rooms, {len(world.textures)} textures")  # fmt: skip
    return EXIT_OK


def _copy_textures(
    world: World, source_dir: Path, target_dir: Path
) -> tuple[tuple[Texture, ...], list[tuple[str, str]]]:
    """The world's textures pointing at their copies beside it, and (name, why) for those
    whose image the template lacks: they get no path (a placeholder), as import-doom gives a
    texture its WAD lacks, since textures/NAME.png may hold another world's image."""
    (target_dir / "textures").mkdir(parents=True, exist_ok=True)
    textures, missing = [], []
    for texture in world.textures:
        source = source_dir / texture.path
        if not texture.path or not source.is_file():
            missing.append(
                (texture.name, f"{source} is missing" if texture.path else "names no image file")
            )
            textures.append(Texture(texture.name, ""))
            continue
        # Another world's different NAME.png there is never replaced.
        path = write_by_content(target_dir / "textures", texture.name, ".png", source.read_bytes())
        textures.append(Texture(texture.name, path.relative_to(target_dir).as_posix()))
    return tuple(textures), missing
