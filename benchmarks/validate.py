"""Validator speed on a 100k-wall world, beside shapely 2's STRtree on the same segments.

The world is `worlds.synthetic.lattice_world` (every inner wall a portal, stepped floors)
with its inner corners jittered, so walls leave the axes. The crossing check (blockmap
plus pair tests) is timed against `STRtree(lines).query(lines, predicate="intersects")`,
the usual way to find intersecting segments with shapely; then the whole validation.

    .venv/bin/python benchmarks/validate.py [--cells 224]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import shapely

from worlds.model import World
from worlds.synthetic import lattice_world
from worlds.validate import _conflicting_pairs, _Context, has_errors, validate

JITTER = 0.2  # of a cell: the rooms stay simple and the walls leave the axes


def jittered_lattice(cells: int, seed: int = 1) -> World:
    """cells x cells rooms, 2 * cells * (cells + 1) walls; inner corners moved at random."""
    size = 1.0
    world = lattice_world(cells, cells, size=size)
    vertices = world.vertices.copy()
    x, y = vertices["x"], vertices["y"]
    inner = (x > 0) & (x < cells * size) & (y > 0) & (y < cells * size)
    rng = np.random.default_rng(seed)
    x[inner] += rng.uniform(-JITTER, JITTER, inner.sum()) * size
    y[inner] += rng.uniform(-JITTER, JITTER, inner.sum()) * size
    return world.with_changes(vertices=vertices)


def best_of(repeats: int, run) -> tuple[float, object]:
    best, result = np.inf, None
    for _ in range(repeats):
        start = time.perf_counter()
        result = run()
        best = min(best, time.perf_counter() - start)
    return best, result


def ours_crossings(world: World) -> list:
    return _conflicting_pairs(_Context.of(world))


def shapely_crossings(lines: np.ndarray) -> np.ndarray:
    return shapely.STRtree(lines).query(lines, predicate="intersects")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cells", type=int, default=224, help="grid side (224: 100,800 walls)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    validate(jittered_lattice(4))  # load the numba kernels before timing
    world = jittered_lattice(args.cells)
    walls = len(world.walls)
    a, b = world.wall_points()
    lines = shapely.linestrings(np.stack([a, b], axis=1))
    print(f"world: {args.cells}x{args.cells} rooms, {walls} walls, {len(world.vertices)} vertices")

    ours_s, pairs = best_of(args.repeats, lambda: ours_crossings(world))
    peer_s, hits = best_of(args.repeats, lambda: shapely_crossings(lines))
    touching = int((hits[0] < hits[1]).sum())
    print(f"crossing check, ours (blockmap + exact filter): {ours_s * 1e3:8.1f} ms "
          f"{walls / ours_s:12,.0f} walls/s  ({len(pairs)} crossings or overlaps)")  # fmt: skip
    print(f"shapely STRtree query intersects:               {peer_s * 1e3:8.1f} ms "
          f"{walls / peer_s:12,.0f} walls/s  ({touching} touching pairs)")  # fmt: skip
    print(f"ratio crossing check (shapely time / ours): {peer_s / ours_s:.2f}x")

    whole_s, findings = best_of(args.repeats, lambda: validate(world))
    errors = sum(f.severity.value == "error" for f in findings)
    print(f"whole validation, ours:                         {whole_s * 1e3:8.1f} ms "
          f"{walls / whole_s:12,.0f} walls/s  ({errors} errors, "
          f"{len(findings) - errors} warnings)")  # fmt: skip
    assert not has_errors(findings), "the synthetic world should be valid"
    print(f"SUMMARY validate {walls} walls: crossing check {ours_s * 1e3:.0f} ms vs shapely "
          f"STRtree {peer_s * 1e3:.0f} ms ({peer_s / ours_s:.2f}x), whole validation "
          f"{whole_s:.2f} s ({walls / whole_s:,.0f} walls/s)")  # fmt: skip


if __name__ == "__main__":
    main()
