"""`cuvr-world import-mesh MODEL -o world.usda`: a building model (GLB, glTF, OBJ, STL, PLY)
sliced into rooms, walls and doorways."""

from __future__ import annotations

import argparse
import collections
from collections.abc import Sequence
from pathlib import Path

from tools.progress import progress_bar
from tools.world_cli import add_force_option, refuse_existing
from worlds import mesh_import
from worlds.mesh_import import Note
from worlds.model import NO_INDEX
from worlds.usd_store import save_world
from worlds.validate import has_errors

DROPS_SHOWN = 3  # notes of each kind of drop listed without --verbose


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "import-mesh",
        help="import a building model (.glb, .gltf, .obj, .stl, .ply) by slicing it",
        description="Slice a building model horizontally: rooms are the enclosed free space "
        "above door height, doorways what is open at door height but closed above; storeys "
        "are laid side by side in plan. Every repair and ambiguity is listed.",
    )
    parser.add_argument("model", type=Path, help="model file")
    parser.add_argument("-o", "--output", type=Path, required=True, help="world file (.usda)")
    parser.add_argument(
        "--heights",
        type=float,
        nargs=2,
        metavar=("DOOR", "CLOSED"),
        default=(mesh_import.DOOR_HEIGHT, mesh_import.CLOSED_HEIGHT),
        help="cut heights above each storey's floor: where doorways are open and where they "
        f"are closed (default {mesh_import.DOOR_HEIGHT:g} {mesh_import.CLOSED_HEIGHT:g} m)",
    )
    parser.add_argument(
        "--levels", type=float, nargs="+", help="storey floor elevations (default: found)"
    )
    parser.add_argument("--scale", type=float, default=1.0, help="metres per model unit")
    parser.add_argument(
        "--up", choices=("y", "z"), help="the model's up axis (default y for glTF, else z)"
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="list every note")
    add_force_option(parser)
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    refuse_existing(args.output, args.force)
    with progress_bar() as progress:
        task = progress.add_task("importing", total=None)

        def report(step: str, done: int, total: int) -> None:
            progress.update(task, description=step, completed=done, total=total)

        result = mesh_import.import_mesh(
            args.model, args.scale, args.up, *args.heights, args.levels, report
        )
        report(f"saving {args.output.name}", 1, 1)
        save_world(result.world, args.output)
    _print_summary(result, args.output, args.verbose)
    return 1 if has_errors(result.findings) else 0


def _print_summary(result: mesh_import.MeshImport, output: Path, verbose: bool) -> None:
    world = result.world
    portals = int((world.walls["back"] != NO_INDEX).sum())
    print(
        f"{output}: {len(result.storeys)} storeys, {len(world.rooms)} rooms, "
        f"{len(world.walls)} walls ({portals} portals), {len(result.notes)} notes, "
        f"{len(result.findings)} validator findings"
    )
    for storey in result.storeys:
        print(
            f"  storey at {storey.level:.2f} m: {storey.rooms} rooms, {storey.doorways} "
            f"doorways, plan offset {storey.offset:.2f} m"
        )
    print_notes(result.notes, mesh_import.DROPPED, verbose)
    for finding in result.findings:
        print(f"  {finding.severity.value}: {finding.message}")


def print_notes(notes: Sequence[Note], dropped: frozenset, verbose: bool) -> None:
    """Totals per kind; every note when verbose, else the first few of each kind of drop, so
    the report always says what was dropped, where and why."""
    totals: collections.Counter = collections.Counter()
    for note in notes:
        totals[note.kind] += note.count
    for kind, count in sorted(totals.items()):
        print(f"  {count:5d} {kind}")
        shown = [n for n in notes if n.kind == kind]
        if not verbose and kind in dropped:
            more = len(shown) - DROPS_SHOWN
            shown = shown[:DROPS_SHOWN]
        else:
            more = 0
        for note in shown if verbose or kind in dropped else ():
            print(f"          {note}")
        if more > 0:
            print(f"          ... and {more} more (-v lists them)")
