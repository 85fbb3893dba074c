"""`cuvr-world map WORLD OUT.png [OUT.svg ...] [--force]`: a top-down map of a world. Existing
maps are replaced only with --force; one that exists without it refuses them all, before any
is drawn."""

from __future__ import annotations

import argparse
from pathlib import Path

from tools.progress import progress_bar
from tools.world_cli import EXIT_OK, add_force_option
from worlds.errors import WorldError
from worlds.staged import check_new_target, check_writable_target, staged
from worlds.validate import require_usable

MAP_SUFFIXES = (".png", ".svg")
SIZES = range(64, 8193)  # below, the margins leave no map; above, the image is gigabytes


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "map",
        help="draw a top-down map (PNG and/or SVG)",
        description="Draw a top-down map: rooms coloured by channel, walls, portals dashed, "
        "windows blue, doors brown, federation links magenta, things marked.",
    )
    parser.add_argument("world", type=Path, help="world file (.usda or .usdc)")
    parser.add_argument("outputs", type=Path, nargs="+", help="map files (.png or .svg)")
    parser.add_argument("--size", type=int, default=1600, help="PNG size in pixels (longest side)")
    add_force_option(parser)
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from worlds.mapview import map_svg, write_png
    from worlds.usd_store import load_world

    if args.size not in SIZES:
        raise WorldError(f"--size {args.size}", "is out of range",
                         f"use {SIZES.start}..{SIZES.stop - 1} pixels")  # fmt: skip
    for output in args.outputs:
        if output.suffix not in MAP_SUFFIXES:
            raise WorldError(str(output), "is neither .png nor .svg", "name it map.png or map.svg")
        check_writable_target(output)
        check_new_target(output, args.force)
    with progress_bar() as progress:
        step = progress.add_task(f"reading {args.world.name}", total=1 + len(args.outputs))
        world = load_world(args.world)
        require_usable(world, str(args.world))
        for output in args.outputs:
            progress.update(step, advance=1, description=f"drawing {output.name}")
            with staged(output) as (partial,):
                if output.suffix == ".svg":
                    partial.write_text(map_svg(world))
                else:
                    write_png(world, partial, args.size)
            print(f"{output}: map of {world.name!r}")
        progress.update(step, advance=1)
    return EXIT_OK
