"""`cuvr-world validate WORLD [--json]`: every problem in a world, with ids and places.

Exit 0 when the world is valid (warnings allowed), 1 when it has errors, 2 when it cannot be
read.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

from tools.world_cli import EXIT_INVALID, EXIT_OK
from worlds.validate import Finding, Severity, has_errors, texture_file_findings, validate


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "validate",
        help="check a world for broken geometry, rooms, portals, textures and channels",
        description="Check a world the way a map editor's analysis does: crossing or "
        "overlapping walls, unclosed or overlapping rooms, inconsistent portals, heights, "
        "things outside rooms, channels, federation links, textures.",
    )
    parser.add_argument("world", type=Path, help="world file (.usda or .usdc)")
    parser.add_argument("--json", action="store_true", help="print findings as JSON")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from worlds.usd_store import load_world  # USD start-up is slow; pay it only here

    world = load_world(args.world)
    findings = validate(world) + texture_file_findings(world, args.world)
    if args.json:
        json.dump(_as_json(args.world, findings), sys.stdout, indent=1)
        print()
    else:
        _print_human(args.world, findings)
    return EXIT_INVALID if has_errors(findings) else EXIT_OK


def _print_human(path: Path, findings: list[Finding]) -> None:
    for finding in findings:
        print(f"{finding.severity.value} {finding.code}: {finding.message}")
    errors = sum(f.severity == Severity.ERROR for f in findings)
    warnings = len(findings) - errors
    verdict = "invalid" if errors else "valid"
    print(f"{path}: {verdict}, {errors} error{'s' * (errors != 1)}, "
          f"{warnings} warning{'s' * (warnings != 1)}")  # fmt: skip


def _as_json(path: Path, findings: list[Finding]) -> dict:
    errors = sum(f.severity == Severity.ERROR for f in findings)
    return {
        "world": str(path),
        "valid": errors == 0,
        "errors": errors,
        "warnings": len(findings) - errors,
        "findings": [{**asdict(f), "severity": f.severity.value} for f in findings],
    }
