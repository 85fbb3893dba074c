"""`cuvr-world info WORLD [--json]`: what a world holds, at a glance."""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from tools.world_cli import EXIT_OK
from worlds.model import NO_INDEX, ThingKind, WallFlag, World


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "info",
        help="summarise a world: rooms, walls, channels, bounding box, textures",
        description="Summarise a world: its rooms, walls by kind, channels, bounding box, "
        "things, textures (and whether each file is there) and live sources.",
    )
    parser.add_argument("world", type=Path, help="world file (.usda or .usdc)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.set_defaults(run=run)


@dataclass(frozen=True)
class TextureStatus:
    name: str
    path: str
    problem: str  # empty when the image reads


@dataclass(frozen=True)
class WorldInfo:
    file: str
    name: str
    version: int
    rooms: list[str]
    walls: dict[str, int]
    channels: list[str]
    bounding_box: list[float]  # min x, min y, min z, max x, max y, max z (metres)
    things: dict[str, int]
    textures: list[TextureStatus]
    sources: list[str]
    links: list[str]
    extras: int


def _wall_counts(world: World) -> dict[str, int]:
    walls, flags = world.walls, world.walls["flags"]
    counts = {"total": len(walls), "portals": int((walls["back"] != NO_INDEX).sum())}
    counts |= {
        flag.name.lower() + "s": int(((flags & flag) != 0).sum()) for flag in WallFlag if flag
    }
    return counts


def _bounding_box(world: World) -> list[float]:
    if len(world.vertices) == 0:
        return [0.0] * 6
    x, y, rooms = world.vertices["x"], world.vertices["y"], world.rooms
    low = float(rooms["floor"].min()) if len(rooms) else 0.0
    high = float(rooms["ceiling"].max()) if len(rooms) else 0.0
    corners = [x.min(), y.min(), low, x.max(), y.max(), high]
    return [round(float(v), 6) for v in corners]  # heights are float32: 2.8 not 2.79999995


def world_info(world: World, path: Path) -> WorldInfo:
    from worlds.usd_store import read_texture

    kinds = np.bincount(world.things["kind"], minlength=max(ThingKind) + 1)
    textures = []
    for texture in world.textures:
        result = read_texture(path.parent / texture.path)
        textures.append(
            TextureStatus(texture.name, texture.path, result if isinstance(result, str) else "")
        )
    return WorldInfo(
        file=str(path),
        name=world.name,
        version=world.version,
        rooms=list(world.room_names),
        walls=_wall_counts(world),
        channels=[f"{c.group}:{c.port}" for c in world.channels],
        bounding_box=_bounding_box(world),
        things={kind.name.lower(): int(kinds[kind]) for kind in ThingKind},
        textures=textures,
        sources=list(world.sources),
        links=list(world.links),
        extras=len(world.extras),
    )


def _first(names: list[str], count: int) -> str:
    return ", ".join(names[:count]) + (" ..." if len(names) > count else "")


def _print_human(info: WorldInfo) -> None:
    box = info.bounding_box
    walls = ", ".join(f"{count} {kind}" for kind, count in info.walls.items() if kind != "total")
    missing = [t for t in info.textures if t.problem]
    print(f"{info.file}: world {info.name!r} version {info.version}")
    print(f"  rooms     {len(info.rooms)}: {_first(info.rooms, 8)}")
    print(f"  walls     {info.walls['total']} ({walls})")
    print(f"  channels  {len(info.channels)}: {_first(info.channels, 4)}")
    print(
        f"  bounds    x {box[0]:.2f}..{box[3]:.2f}, y {box[1]:.2f}..{box[4]:.2f}, "
        f"z {box[2]:.2f}..{box[5]:.2f} m"
    )
    print(f"  things    {', '.join(f'{n} {k}' for k, n in info.things.items())}")
    print(f"  textures  {len(info.textures)}, {len(missing)} unreadable")
    for texture in missing:
        print(f"    {texture.name}: {texture.problem}")
    if info.sources:
        print(f"  sources   {', '.join(info.sources)}")
    if info.extras:
        print(f"  extras    {info.extras} prims with data cuvr does not know (kept)")


def run(args: argparse.Namespace) -> int:
    from worlds.usd_store import load_world

    info = world_info(load_world(args.world), args.world)
    if args.json:
        summary = asdict(info)  # JSON has no NaN: a damaged world's unknown extent is null
        summary["bounding_box"] = [v if math.isfinite(v) else None for v in info.bounding_box]
        print(json.dumps(summary, indent=1, allow_nan=False))
    else:
        _print_human(info)
    return EXIT_OK
