"""`cuvr-world import-plan plan.png --scale PX_PER_M -o world.usda`: a floor-plan drawing
read into rooms, walls and doorways, with a preview of what was found."""

from __future__ import annotations

import argparse
from pathlib import Path

from tools.progress import progress_bar
from tools.world_cli import add_force_option, refuse_existing
from tools.world_commands.import_mesh import print_notes
from worlds import plan_import
from worlds.errors import WorldError
from worlds.model import NO_INDEX, World
from worlds.staged import check_image_target, check_new_target, encoded_image, staged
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
    _check_preview(preview_path, args.plan, args.force)
    with progress_bar() as progress:
        task = progress.add_task(f"reading {args.plan.name}", total=None)

        def report(step: str, done: int, total: int) -> None:
            progress.update(task, description=step, completed=done, total=total)

        grey = plan_import.read_plan(args.plan)
        result = plan_import.import_plan(
            grey, args.scale, args.plan.stem, args.grid, args.ceiling, report
        )
        preview = encoded_image(plan_import.preview(grey, result, args.scale), preview_path)
        report(f"saving {args.output.name}", 3, 3)
        _save(result.world, args.output, preview, preview_path)
    _print_summary(result, args.output, preview_path, args.verbose)
    return 1 if has_errors(result.findings) else 0


def _check_preview(preview: Path, plan: Path, force: bool) -> None:
    """Before any work: a --preview naming the plan would overwrite the drawing itself."""
    check_image_target(preview)
    if preview.exists() and plan.exists() and preview.samefile(plan):
        raise WorldError(str(preview), "is the plan image itself", "give --preview another name")
    check_new_target(preview, force)


def _save(world: World, output: Path, preview: bytes, preview_path: Path) -> None:
    """The world and its preview, both or neither: the preview is written whole under a
    temporary name first, and put in place only once the world is."""
    with staged(preview_path) as (partial,):
        try:
            partial.write_bytes(preview)
        except OSError as error:
            raise WorldError(str(preview_path), f"could not be written: {error.strerror}",
                             "is the disk full? nothing was replaced") from None  # fmt: skip
        save_world(world, output)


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
