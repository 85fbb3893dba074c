"""Packing a world into chunks (`worlds.chunks.pack_world`), old and new side by side in one run.

Every accepted edit repacks the whole world, so this is most of an edit's cost on a big world.
The old `worlds/chunks.py` is read from a git revision (default: the commit before packing
grouped walls and things by room with one sort) and loaded beside the current one. Worlds:
square lattices of n x n rooms (2n(n+1) walls, every inner wall a portal) and Freedoom2 MAP12
with its 200 textures (imported with `cuvr-world import-doom`). For each: the median time of
each version, and whether both give the same chunks, byte for byte, in the same order. For
the largest lattice, where an edit's time goes on the new code: apply, validate, compile, pack.

    .venv/bin/python -m benchmarks.chunk_packing [--old-rev 94e85ac] [--repeats 3]
"""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType

from benchmarks.revision import module_at
from benchmarks.timing import median_seconds
from protocol import scene
from scene_server.edits import apply_operations
from scene_server.server import reject_invalid
from worlds import chunks as new
from worlds.compiled import CompiledWorld, compile_world
from worlds.synthetic import lattice_world
from worlds.usd_store import load_textures, load_world

FREEDOOM2 = Path("/usr/share/games/doom/freedoom2.wad")
LATTICE_SIDES = (25, 50, 100, 150)
# The old packing scans every wall once per room; past this many rooms one timing is enough.
ONE_OLD_RUN_ROOMS = 5_000


def lattice(side: int) -> CompiledWorld:
    return compile_world(lattice_world(side, side))


def map12() -> CompiledWorld:
    with tempfile.TemporaryDirectory(prefix="chunk_packing_map12_") as name:
        path = Path(name) / "map12.usdc"
        subprocess.run(
            [sys.executable, "-m", "tools.world_cli", "import-doom", str(FREEDOOM2), "MAP12",
             "-o", str(path)],
            check=True, capture_output=True,
        )  # fmt: skip
        world = load_world(path)
        return compile_world(world, load_textures(world, path))


def same_chunks(old: ModuleType, compiled: CompiledWorld) -> bool:
    a, b = old.pack_world(compiled), new.pack_world(compiled)
    fields = ("meta", "rooms", "texture_levels", "exhibits", "room_textures")
    # The two versions' Chunk classes differ, so compare their fields.
    rows = [[dataclasses.astuple(c) for c in p.chunks.values()] for p in (a, b)]
    return rows[0] == rows[1] and all(getattr(a, f) == getattr(b, f) for f in fields)


def edit_breakdown(compiled: CompiledWorld) -> dict[str, float]:
    """Seconds per step of one edit (a room's heights), on the new code."""
    ops = (scene.SetHeights(room=len(compiled.world.rooms) // 2, floor=0.0, ceiling=3.5),)
    start = time.perf_counter()
    world = apply_operations(compiled.world, ops)
    applied = time.perf_counter()
    reject_invalid(world)
    validated = time.perf_counter()
    edited = compile_world(world)
    compiled_at = time.perf_counter()
    new.pack_world(edited)
    packed = time.perf_counter()
    return {
        "apply": applied - start,
        "validate": validated - applied,
        "compile": compiled_at - validated,
        "pack": packed - compiled_at,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--old-rev", default="94e85ac", help="git revision of the old packing")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    if not FREEDOOM2.is_file():
        sys.exit(f"chunk_packing: {FREEDOOM2} is missing (Debian package freedoom)")
    old = module_at(args.old_rev, "worlds/chunks.py")
    worlds = {f"lattice {n}x{n}": lattice(n) for n in LATTICE_SIDES} | {"MAP12": map12()}
    ratios, identical = {}, True
    for name, compiled in worlds.items():
        rooms, walls = len(compiled.world.rooms), len(compiled.world.walls)
        old_repeats = 1 if rooms > ONE_OLD_RUN_ROOMS else args.repeats
        old_s = median_seconds(lambda c=compiled: old.pack_world(c), old_repeats)
        new_s = median_seconds(lambda c=compiled: new.pack_world(c), args.repeats)
        same = same_chunks(old, compiled)
        identical &= same
        ratios[name] = new_s / old_s
        print(f"{name:16} {rooms:6} rooms {walls:6} walls  pack old {old_s * 1e3:8.1f} ms"
              f"  new {new_s * 1e3:7.1f} ms  new/old {new_s / old_s:5.3f}"
              f"  same chunks: {same}")  # fmt: skip
    largest = f"lattice {LATTICE_SIDES[-1]}x{LATTICE_SIDES[-1]}"
    steps = edit_breakdown(worlds[largest])
    total = sum(steps.values())
    shares = ", ".join(f"{step} {s * 1e3:.0f} ms" for step, s in steps.items())
    print(f"one edit of {largest}, new code: {total * 1e3:.0f} ms ({shares})")
    spread = ", ".join(f"{name} {ratio:.3f}" for name, ratio in ratios.items())
    print(f"summary: pack_world new/old time {spread}; chunks identical on every world: "
          f"{identical}; one edit of {largest} {total:.2f} s")  # fmt: skip
    if not identical:
        sys.exit("chunk_packing: the new packing changed some chunk (see above)")


if __name__ == "__main__":
    main()
