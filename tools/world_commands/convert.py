"""`cuvr-world convert IN OUT`: rewrite a world in another format (.usda <-> .usdc).

The written world is read back and compared column by column, so a conversion that would
lose anything fails loudly instead. It is written and checked in a hidden folder beside the
output and moved into place only once it passed, so a failed check leaves the old file as it was.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import replace
from pathlib import Path

from tools.progress import progress_bar
from tools.world_cli import EXIT_OK, add_force_option, refuse_existing
from worlds.compare import world_differences
from worlds.errors import WorldError
from worlds.model import World
from worlds.staged import staged_together
from worlds.validate import unusable_findings


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "convert",
        help="convert a world between .usda (text) and .usdc (binary)",
        description="Convert a world between .usda (readable, for hand edits) and .usdc "
        "(compact). Texture paths stay relative, rewritten from the output's folder when it is "
        "another, so the converted world still finds its textures.",
    )
    parser.add_argument("source", type=Path, help="world to read (.usda or .usdc)")
    parser.add_argument("output", type=Path, help="world to write (.usda or .usdc)")
    add_force_option(parser)
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from worlds.usd_store import load_world, rooms_layer_path, save_world

    if args.source.resolve() == args.output.resolve():
        raise WorldError(str(args.output), "is the source file", "choose another output name")
    refuse_existing(args.output, args.force)
    with progress_bar() as progress:
        step = progress.add_task(f"reading {args.source.name}", total=3)
        world = rebased(load_world(args.source), args.source.parent, args.output.parent)
        progress.update(step, advance=1, description=f"writing {args.output.name}")
        broken = unusable_findings(world)  # still converted, to be fixed by hand
        untouched = "nothing was replaced" if args.output.exists() else "nothing was written"
        with staged_together(rooms_layer_path(args.output), args.output) as (_, partial):
            save_world(world, partial, geometry=not broken)
            progress.update(step, advance=1, description="checking")
            differences = world_differences(world, load_world(partial))
            if differences:
                raise WorldError(
                    str(args.output),
                    f"would not read back the same: {'; '.join(differences)}",
                    untouched,
                )
        progress.update(step, advance=1)
    size = args.output.stat().st_size
    print(f"{args.output}: {len(world.rooms)} rooms, {len(world.walls)} walls, {size} bytes")
    if broken:
        print(f"  no viewer geometry (it is damaged: {broken[0].message})")
    return EXIT_OK


def rebased(world: World, source_folder: Path, output_folder: Path) -> World:
    """`world` with its relative texture paths made relative to `output_folder` instead."""
    source_folder, output_folder = source_folder.absolute(), output_folder.absolute()
    if source_folder == output_folder:
        return world
    textures = tuple(
        replace(t, path=os.path.relpath(os.path.normpath(source_folder / t.path), output_folder))
        if t.path and not Path(t.path).is_absolute()
        else t
        for t in world.textures
    )
    return world.with_changes(textures=textures)
