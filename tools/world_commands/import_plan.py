"""`cuvr-world import-plan plan.png --scale PX_PER_M -o world.usda`: a floor-plan drawing
read into rooms, walls and doorways, with a preview of what was found."""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2

from tools.progress import progress_bar
from tools.world_cli import add_force_option, refuse_existing
from tools.world_commands.import_mesh import print_notes
from worlds import plan_import
from worlds.errors import WorldError
from worlds.model import NO_INDEX
from worlds.staged import check_image_target, staged
from worlds.usd_store import save_world
from worlds.validate import has_errors


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "import-plan",
        help="import a floor-plan image (dark walls on a light ground)",
        description="Find the walls of a floor plan (threshold, morphology, line detection, "
        "snapping to angles and a grid), the rooms they enclose and the doorways in them. "
        "A preview PNG shows the walls found over the plan. Every repair is listed.",
    )
    parser.add_argument("plan", type=Path, help="plan image (.png, .jpg, ...)")
    parser.add_argument(
        "--scale", type=float, required=True, metavar="PX_PER_M", help="pixels per metre"
    )
    parser.add_argument("-o", "--output", type=Path, required=True, help="world file (.usda)")
    parser.add_argument(
        "--grid",
        type=float,
        default=plan_import.GRID,
        help=f"metres walls snap to (default {plan_import.GRID:g})",
    )
    parser.add_argument(
        "--ceiling",
        type=float,
        default=plan_import.CEILING,
        help=f"room height in metres (default {plan_import.CEILING:g})",
    )
    parser.add_argument(
        "--preview", type=Path, help="preview image (default: OUTPUT with .preview.png)"
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="list every note")
    add_force_option(parser)
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    refuse_existing(args.output, args.force)
    preview_path = args.preview or args.output.with_suffix(".preview.png")
    check_image_target(preview_path)
    with progress_bar() as progress:
        task = progress.add_task(f"reading {args.plan.name}", total=None)

        def report(step: str, done: int, total: int) -> None:
            progress.update(task, description=step, completed=done, total=total)

        grey = plan_import.read_plan(args.plan)
        result = plan_import.import_plan(
            grey, args.scale, args.plan.stem, args.grid, args.ceiling, report
        )
        report(f"saving {args.output.name}", 3, 3)
        save_world(result.world, args.output)
        with staged(preview_path) as (partial,):
            if not cv2.imwrite(str(partial), plan_import.preview(grey, result, args.scale)):
                raise WorldError(str(preview_path), "could not be written", "is the disk full?")
    _print_summary(result, args.output, preview_path, args.verbose)
    return 1 if has_errors(result.findings) else 0


def _print_summary(
    result: plan_import.PlanImport, output: Path, preview: Path, verbose: bool
) -> None:
    world = result.world
    portals = int((world.walls["back"] != NO_INDEX).sum())
    doorways = sum(name.startswith("door") for name in world.room_names)
    print(
        f"{output}: {len(result.walls)} walls found (median {result.thickness:.2f} m thick), "
        f"{len(world.rooms) - doorways} rooms, {doorways} doorways, {len(world.walls)} world "
        f"walls ({portals} portals); preview {preview}"
    )
    print_notes(result.notes, plan_import.DROPPED, verbose)
    for finding in result.findings:
        print(f"  {finding.severity.value}: {finding.message}")
