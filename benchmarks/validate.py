"""Validator speed on a 100k-wall world, beside shapely 2's STRtree on the same segments.

The world is a jittered grid of quadrilateral rooms (every inner wall a portal, random
heights), built directly in numpy. The crossing check (blockmap plus pair tests) is timed
against `STRtree(lines).query(lines, predicate="intersects")`, the usual way to find
intersecting segments with shapely; then the whole validation is timed.

    .venv/bin/python benchmarks/validate.py [--cells 224]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import shapely

from worlds.model import (
    NO_INDEX,
    ROOM_DTYPE,
    THING_DTYPE,
    VERTEX_DTYPE,
    WALL_DTYPE,
    Channel,
    Texture,
    ThingKind,
    World,
    empty,
)  # fmt: skip
from worlds.validate import _conflicting_pairs, _Context, has_errors, validate

JITTER = 0.2  # of a cell: the quads stay simple and the walls leave the axes


def grid_world(cells: int, seed: int = 1) -> World:
    """cells x cells rooms of about 1 m, 2 * cells * (cells + 1) walls."""
    rng = np.random.default_rng(seed)
    n = cells
    gx, gy = np.meshgrid(np.arange(n + 1, dtype=float), np.arange(n + 1, dtype=float))
    inner = (gx > 0) & (gx < n) & (gy > 0) & (gy < n)
    gx[inner] += rng.uniform(-JITTER, JITTER, inner.sum())
    gy[inner] += rng.uniform(-JITTER, JITTER, inner.sum())
    vertices = np.zeros((n + 1) ** 2, VERTEX_DTYPE)
    vertices["x"], vertices["y"] = gx.ravel(), gy.ravel()

    def vertex(i, j):
        return j * (n + 1) + i

    def room(i, j):
        return np.where((i >= 0) & (i < n) & (j >= 0) & (j < n), j * n + i, NO_INDEX)

    # Horizontal walls run +x with the room below on their right; vertical walls run +y
    # with the room to their right (east) in front.
    hi, hj = (a.ravel() for a in np.meshgrid(np.arange(n), np.arange(n + 1)))
    vi, vj = (a.ravel() for a in np.meshgrid(np.arange(n + 1), np.arange(n)))
    v0 = np.concatenate([vertex(hi, hj), vertex(vi, vj)])
    v1 = np.concatenate([vertex(hi + 1, hj), vertex(vi, vj + 1)])
    front = np.concatenate([room(hi, hj - 1), room(vi, vj)])
    back = np.concatenate([room(hi, hj), room(vi - 1, vj)])
    flip = front == NO_INDEX  # boundary walls turn round to face their one room
    v0[flip], v1[flip] = v1[flip], v0[flip].copy()
    front[flip], back[flip] = back[flip], NO_INDEX

    walls = empty(WALL_DTYPE, len(v0))
    walls["v0"], walls["v1"], walls["front"], walls["back"] = v0, v1, front, back
    solid = back == NO_INDEX
    walls["front_middle"][solid] = 0
    for column in ("front_upper", "front_lower", "back_upper", "back_lower"):
        walls[column][~solid] = 0
    rooms = empty(ROOM_DTYPE, n * n)
    rooms["floor"] = rng.uniform(0.0, 0.5, n * n)
    rooms["ceiling"] = rooms["floor"] + rng.uniform(2.0, 3.0, n * n)
    rooms["floor_tex"] = rooms["ceiling_tex"] = rooms["channel"] = 0
    rooms["light"], rooms["absorption"] = 0.8, 0.6
    spawns = rng.choice(n * n, size=min(1000, n * n), replace=False)
    things = empty(THING_DTYPE, len(spawns))
    things["kind"] = ThingKind.SPAWN
    things["x"] = gx[spawns // n, spawns % n] * 0.5 + gx[spawns // n + 1, spawns % n + 1] * 0.5
    things["y"] = gy[spawns // n, spawns % n] * 0.5 + gy[spawns // n + 1, spawns % n + 1] * 0.5
    return World(
        vertices=vertices, walls=walls, rooms=rooms, things=things,
        room_names=tuple(f"cell {r}" for r in range(n * n)),
        textures=(Texture("plaster", "textures/plaster.png"),),
        channels=(Channel("239.255.1.1", 50000),),
    )  # fmt: skip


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

    validate(grid_world(4))  # load the numba kernels before timing
    world = grid_world(args.cells)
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
