"""`cuvr-world export world.usda -o world.glb`: the world as watertight solids (GLB, OBJ, STL,
3MF), doors and windows cut, floors and ceilings included, textures as PBR materials."""

from __future__ import annotations

import argparse
from pathlib import Path

from tools.world_cli import add_force_option
from worlds import export
from worlds.errors import WorldError
from worlds.staged import check_new_target
from worlds.usd_store import load_textures, load_world
from worlds.validate import require_usable


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "export",
        help="export a world as solid geometry (.glb, .obj, .stl, .3mf)",
        description="Export every wall part as a solid of the given thickness behind its face, "
        "with door and window openings cut, plus floor and ceiling slabs; one node per room. "
        "An OBJ's images go in a folder beside it, MODEL.textures.",
    )
    low, high = export.WALL_THICKNESSES
    parser.add_argument("world", type=Path, help="world file (.usda or .usdc)")
    parser.add_argument("-o", "--output", type=Path, required=True, help="model file")
    parser.add_argument(
        "--wall-thickness",
        type=float,
        default=export.WALL_THICKNESS,
        help=f"metres, {low:g}..{high:g} (default {export.WALL_THICKNESS:g})",
    )
    add_force_option(parser)
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    export.check_format(args.output)
    export.check_thickness(args.wall_thickness, "--wall-thickness")
    check_new_target(args.output, args.force)  # before the work; an OBJ's other files after
    world = load_world(args.world)
    require_usable(world, str(args.world), export.UNUSABLE)
    result = export.world_solids(world, args.wall_thickness)
    if not result.solids:  # trimesh refuses an empty GLB or 3MF, and an empty OBJ is no use
        raise WorldError(str(args.world), "has nothing to export (no room has walls or a floor)",
                         "add rooms to it first")  # fmt: skip
    scene = export.export_scene(world, load_textures(world, args.world), result)
    export.write_scene(scene, args.output, args.force)
    print(
        f"{args.output}: {len(world.rooms)} rooms, {len(result.solids)} solids, "
        f"{result.openings} openings cut, {len(result.skipped)} not cut"
    )
    for skipped in result.skipped:
        print(f"  {skipped}")
    return 0
