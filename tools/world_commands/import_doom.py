"""`cuvr-world import-doom WAD MAP -o out.usda`: a Doom-format map as a cuvr world.

Textures are written first, each renamed into place whole, then the world. A different image
of the same name already in textures/ (another world's) is left alone: this world's is written
as NAME-2.png and the world points there; an identical one is shared. Interrupted, it leaves
the textures written so far (whole, and the same a rerun writes) and no world.
"""

from __future__ import annotations

import argparse
import collections
from dataclasses import replace
from pathlib import Path

from tools.progress import progress_bar
from tools.world_cli import add_force_option, refuse_existing
from worlds import doom
from worlds.model import NO_INDEX, World
from worlds.usd_store import save_world
from worlds.wad import combine_wads, read_wad


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "import-doom",
        help="import a Doom/Freedoom map (MAP01, E1M1, ...) from a WAD",
        description="Import a Doom-format map: sectors become rooms, linedefs walls, player "
        "starts spawn points; textures are written as PNGs in textures/ beside the world.",
    )
    parser.add_argument("wad", type=Path, help="IWAD or PWAD file")
    parser.add_argument(
        "--iwad",
        type=Path,
        help="IWAD to load first, for a PWAD that uses its palette, patches and flats",
    )
    parser.add_argument("map", help="map marker, e.g. MAP01 or E1M1")
    parser.add_argument("-o", "--output", type=Path, required=True, help="world file (.usda)")
    parser.add_argument(
        "--scale",
        type=float,
        default=doom.UNITS_PER_METRE,
        help=f"Doom map units per metre (default {doom.UNITS_PER_METRE:g})",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="list every repair")
    add_force_option(parser)
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    refuse_existing(args.output, args.force)
    with progress_bar() as progress:
        step = progress.add_task(f"reading {args.wad.name}", total=None)
        wad = read_wad(args.wad)
        if args.iwad is not None:
            wad = combine_wads([read_wad(args.iwad), wad])
        progress.update(step, description=f"importing {args.map}")
        doom_map = doom.import_map(wad, args.map, args.scale)
        progress.update(step, total=1, completed=1)
        images = progress.add_task("textures", total=len(doom_map.world.textures))
        written = {}
        for name, image in doom.texture_images(wad, doom_map):
            written[name] = doom.write_texture(args.output.parent, name, image)
            progress.advance(images)
        progress.add_task(f"saving {args.output.name}", total=None)
        args.output.parent.mkdir(parents=True, exist_ok=True)
        save_world(_pointing_at(doom_map.world, written, args.output.parent), args.output)
    _print_summary(doom_map, args.output, args.verbose)
    return 0


def _pointing_at(world: World, written: dict[str, Path], folder: Path) -> World:
    """`world` with each texture's path the file written for it (NAME-2.png after a clash),
    and no path for a texture the WAD lacks: textures/NAME.png may be another world's image
    of that name, and the texture must get a placeholder instead."""
    textures = tuple(
        replace(t, path=written[t.name].relative_to(folder).as_posix() if t.name in written else "")
        for t in world.textures
    )
    return world.with_changes(textures=textures)


def _print_summary(doom_map: doom.DoomMap, output: Path, verbose: bool) -> None:
    world = doom_map.world
    portals = int((world.walls["back"] != NO_INDEX).sum())
    print(
        f"{output}: {len(world.rooms)} rooms, {len(world.walls)} walls ({portals} portals), "
        f"{len(world.things)} spawn points, {len(world.textures)} textures, "
        f"{len(doom_map.repairs)} repairs"
    )
    for kind, count in sorted(collections.Counter(r.kind for r in doom_map.repairs).items()):
        print(f"  {count:5d} {kind}")
    for repair in doom_map.repairs:
        if verbose or repair.kind.is_defect:
            print(f"  {repair}")
