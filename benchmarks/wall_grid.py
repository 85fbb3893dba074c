"""The wall grid (blockmap) before and after walking walls instead of scanning their bounding
boxes, side by side in one run.

The old `worlds/compiled.py` is read from a git revision (default: the commit before the walk)
and loaded as a module beside the current one. For Freedoom2 MAP12 (imported with
`cuvr-world import-doom`) and for a triangle room whose long side runs corner to corner of the
legal coordinate range (the hostile diagonal wall), it reports `compile_world` time (median),
the peak memory of building the grid (tracemalloc) and the grid's own bytes. For MAP12 it also
checks that both grids are equal array for array, that renders from the spawn and 16 more
viewpoints are equal pixel for pixel, and that audio occlusion from 64 listener positions to
every thing is equal bit for bit.

    .venv/bin/python -m benchmarks.wall_grid [--old-rev 939a833] [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path
from types import ModuleType

import numpy as np

from benchmarks.revision import module_at
from client.audio.occlusion import path_transmission, wall_transmission
from client.render.renderer import Renderer, camera_in_room
from worlds import compiled as new
from worlds.builder import RoomSpec, build_world, spawn
from worlds.model import NO_INDEX, ThingKind, World
from worlds.usd_store import load_world
from worlds.validate import SAFE_COORDINATE

REPO = Path(__file__).resolve().parent.parent
FREEDOOM2 = Path("/usr/share/games/doom/freedoom2.wad")


def map12() -> World:
    with tempfile.TemporaryDirectory(prefix="wall_grid_map12_") as name:
        subprocess.run(
            [sys.executable, "-m", "tools.world_cli", "import-doom", str(FREEDOOM2), "MAP12",
             "-o", f"{name}/map12.usdc"],
            cwd=REPO, check=True, capture_output=True,
        )  # fmt: skip
        return load_world(Path(name) / "map12.usdc")


def diagonal_world() -> World:
    edge = SAFE_COORDINATE
    room = RoomSpec("wedge", [(-edge, -edge), (edge, edge), (-edge, edge)])
    return build_world([room], [spawn(-edge / 2, edge / 2)])


def columns(world: World) -> tuple[np.ndarray, ...]:
    a, b = world.wall_points()
    return tuple(np.ascontiguousarray(c) for c in (a[:, 0], a[:, 1], b[:, 0], b[:, 1]))


def compile_seconds(module: ModuleType, world: World, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        module.compile_world(world)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def grid_peak_bytes(module: ModuleType, world: World) -> tuple[int, int]:
    """Peak traced bytes while building the grid, and the grid's own bytes."""
    cols = columns(world)
    tracemalloc.start()
    grid = module.build_blockmap(*cols)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak, grid.cell_start.nbytes + grid.cell_walls.nbytes


def same_grid(a, b) -> bool:
    head = ("origin_x", "origin_y", "cell", "nx", "ny")
    return all(getattr(a, k) == getattr(b, k) for k in head) and all(
        np.array_equal(getattr(a, k), getattr(b, k)) and getattr(a, k).dtype == getattr(b, k).dtype
        for k in ("cell_start", "cell_walls")
    )


def viewpoints(compiled, count: int, seed: int) -> list[tuple[float, float, float]]:
    """The spawn, then random points inside rooms, each with a random heading."""
    things = compiled.world.things
    start = things[things["kind"] == ThingKind.SPAWN][0]
    views = [(float(start["x"]), float(start["y"]), float(start["angle"]))]
    rng = np.random.default_rng(seed)
    lo, hi = compiled.room_bounds[:, :2].min(axis=0), compiled.room_bounds[:, 2:].max(axis=0)
    while len(views) < count:
        x, y = rng.uniform(lo, hi)
        if compiled.room_at(x, y) != NO_INDEX:
            views.append((float(x), float(y), float(rng.uniform(0, 2 * np.pi))))
    return views


def same_renders(old_compiled, new_compiled) -> tuple[bool, int]:
    renderer = Renderer(320, 200)
    views = viewpoints(new_compiled, 17, seed=12)
    for x, y, yaw in views:
        frames = []
        for compiled in (old_compiled, new_compiled):
            frame = np.zeros((200, 320, 3), np.uint8)
            depth = renderer.render(compiled, camera_in_room(compiled, x, y, yaw), out=frame)
            frames.append((frame, depth.copy()))
        (fa, da), (fb, db) = frames
        if not (np.array_equal(fa, fb) and np.array_equal(da, db)):
            return False, len(views)
    return True, len(views)


def same_occlusion(old_compiled, new_compiled) -> tuple[bool, int]:
    things = new_compiled.world.things
    sx, sy = things["x"].astype(np.float64), things["y"].astype(np.float64)
    listeners = viewpoints(new_compiled, 64, seed=7)
    for x, y, _ in listeners:
        a = path_transmission(old_compiled, wall_transmission(old_compiled), x, y, sx, sy)
        b = path_transmission(new_compiled, wall_transmission(new_compiled), x, y, sx, sy)
        if not np.array_equal(a, b):
            return False, len(listeners)
    return True, len(listeners)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--old-rev", default="939a833", help="git revision of the old grid")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    if not FREEDOOM2.is_file():
        sys.exit(f"wall_grid: {FREEDOOM2} is missing (Debian package freedoom)")
    old = module_at(args.old_rev, "worlds/compiled.py")
    worlds = {"MAP12": map12(), "diagonal": diagonal_world()}
    ratios = []
    for name, world in worlds.items():
        old_s = compile_seconds(old, world, 1 if name == "diagonal" else args.repeats)
        new_s = compile_seconds(new, world, args.repeats)
        old_peak, old_bytes = grid_peak_bytes(old, world)
        new_peak, new_bytes = grid_peak_bytes(new, world)
        ratios.append(old_s / new_s)
        print(f"{name:8} compile_world old {old_s * 1e3:9.1f} ms  new {new_s * 1e3:7.1f} ms"
              f"  ({old_s / new_s:6.1f}x)   grid peak old {old_peak / 2**20:8.1f} MiB"
              f"  new {new_peak / 2**20:6.1f} MiB   grid bytes old {old_bytes / 2**20:6.2f} MiB"
              f"  new {new_bytes / 2**20:5.2f} MiB")  # fmt: skip
    a, b = old.compile_world(worlds["MAP12"]), new.compile_world(worlds["MAP12"])
    renders, views = same_renders(a, b)
    occlusion, listeners = same_occlusion(a, b)
    print(f"MAP12 grids equal: {same_grid(a.blockmap, b.blockmap)}; renders equal from {views} "
          f"views: {renders}; occlusion equal from {listeners} listeners: {occlusion}")  # fmt: skip
    print(f"summary: compile_world new/old time MAP12 {1 / ratios[0]:.2f}, diagonal "
          f"{1 / ratios[1]:.4f}; MAP12 grid, renders and occlusion unchanged: "
          f"{same_grid(a.blockmap, b.blockmap) and renders and occlusion}")  # fmt: skip


if __name__ == "__main__":
    main()
