"""Loading and compiling a 100k-wall world, beside the floors that bound them.

Two worlds of the same walls: `lattice_world(224, 224)` (50,176 small rooms, a prim each) and
`lattice_world(32, 32, 50)` (1,024 rooms of ~100 walls). Each is saved as `.usdc`, then:

- `load_world` (ours: open the stage, read every room's wall arrays into numpy tables) is set
  beside `Usd.Stage.Open(..., LoadAll)` alone (USD's own parse and composition, the floor we
  cannot go under) and `np.load` of the same tables from an `.npz` (raw I/O);
- `compile_world` (wall arrays, blockmap, adjacency, room bounds, placeholder mips).

    .venv/bin/python -m benchmarks.world_store [--repeats 5]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from pxr import Usd

from benchmarks.timing import median_seconds
from worlds.compiled import compile_world
from worlds.model import World
from worlds.synthetic import lattice_world
from worlds.usd_store import load_world, rooms_layer_path, save_world


def open_stage_only(path: Path) -> None:
    Usd.Stage.Open(str(path), Usd.Stage.LoadAll)


def save_tables(world: World, path: Path) -> None:
    np.savez(path, vertices=world.vertices, walls=world.walls, rooms=world.rooms)


def load_tables(path: Path) -> None:
    with np.load(path) as tables:
        for name in tables.files:
            tables[name]


def measure(label: str, world: World, folder: Path, repeats: int) -> dict[str, float]:
    usdc, npz = folder / f"{label}.usdc", folder / f"{label}.npz"
    start = time.perf_counter()
    save_world(world, usdc, geometry=False)
    save_s = time.perf_counter() - start
    save_tables(world, npz)
    compile_world(world)  # numba kernels loaded before timing
    figures = {
        "walls": len(world.walls),
        "rooms": len(world.rooms),
        "save": save_s,
        "load": median_seconds(lambda: load_world(usdc), repeats),
        "stage": median_seconds(lambda: open_stage_only(usdc), repeats),
        "npz": median_seconds(lambda: load_tables(npz), repeats),
        "compile": median_seconds(lambda: compile_world(world), repeats),
        "megabytes": (usdc.stat().st_size + rooms_layer_path(usdc).stat().st_size) / 1e6,
    }
    assert len(load_world(usdc).walls) == len(world.walls)
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    worlds = {
        "many-rooms": lattice_world(224, 224),
        "big-rooms": lattice_world(32, 32, 50),
    }
    print(
        f"{'world':<11} {'walls':>7} {'rooms':>6} {'MB':>5} {'save s':>7} {'load s':>7} "
        f"{'Stage.Open s':>12} {'load/open':>9} {'npz s':>6} {'compile s':>9}"
    )
    results = {}
    with tempfile.TemporaryDirectory() as folder:
        for label, world in worlds.items():
            f = results[label] = measure(label, world, Path(folder), args.repeats)
            print(
                f"{label:<11} {f['walls']:>7} {f['rooms']:>6} {f['megabytes']:>5.1f} "
                f"{f['save']:>7.2f} {f['load']:>7.3f} {f['stage']:>12.3f} "
                f"{f['load'] / f['stage']:>9.2f} {f['npz']:>6.3f} {f['compile']:>9.3f}"
            )
    worst_load = max(f["load"] for f in results.values())
    worst_compile = max(f["compile"] for f in results.values())
    verdict = "meets" if worst_load < 1.0 else "MISSES"
    print(
        f"summary: 100k-wall .usdc loads in {worst_load:.2f} s at worst ({verdict} < 1 s; "
        f"{max(f['load'] / f['stage'] for f in results.values()):.1f}x USD's own Stage.Open), "
        f"compiles in {worst_compile:.2f} s"
    )


if __name__ == "__main__":
    main()
