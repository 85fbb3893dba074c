"""Spatial mixing cost per 20 ms block, beside a plain numpy sum of the same sources.

    .venv/bin/python benchmarks/audio.py [--repeats 200]

The world is a 30 x 30 grid of 4 m rooms joined by portals, with some walls solid, so the
occlusion test really walks the blockmap. Each row reports the median time of one block and
its ratio to the sum (the floor any mixer pays) and to real time (20 ms).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

# The repository before this folder: benchmarks/client.py must not shadow the client package.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.timing import median_seconds
from client.audio.mixer import Sources, SpatialMixer
from client.audio.spatial import Listener
from worlds.builder import RoomSpec, build_world
from worlds.compiled import compile_world

FRAME = 160
BLOCK_SECONDS = 0.02


def grid_world(size: int = 30, cell: float = 4.0):
    rng = np.random.default_rng(0)
    rooms = []
    for i in range(size):
        for j in range(size):
            x, y = i * cell, j * cell
            # Shrinking some rooms leaves solid walls between neighbours.
            inset = 0.2 if rng.random() < 0.3 else 0.0
            outline = [(x + inset, y), (x + cell, y), (x + cell, y + cell), (x + inset, y + cell)]
            rooms.append(RoomSpec(f"r{i}_{j}", outline))
    return compile_world(build_world(rooms))


def measure(compiled, count: int, repeats: int) -> tuple[float, float]:
    rng = np.random.default_rng(count)
    extent = compiled.room_bounds[:, 2].max()
    sources = Sources(
        np.arange(count),
        rng.uniform(0, extent, count),
        rng.uniform(0, extent, count),
        rng.normal(size=count),
        rng.normal(size=count),
    )
    frames = rng.uniform(-0.1, 0.1, (count, FRAME)).astype(np.float32)
    mixer = SpatialMixer(compiled=compiled, capacity=count)
    listener = Listener(extent / 2, extent / 2, 0.3)
    mixer.mix(listener, sources, frames)  # compile kernels, seed the gain ramps
    ours = median_seconds(lambda: mixer.mix(listener, sources, frames), repeats)
    floor = median_seconds(lambda: frames.sum(axis=0), repeats)
    return ours, floor


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200)
    args = parser.parse_args()
    compiled = grid_world()
    print(f"world: {len(compiled.x0)} walls, {len(compiled.world.rooms)} rooms")
    print(f"{'sources':>8} {'mix ms':>8} {'sum ms':>8} {'mix/sum':>8} {'% real time':>12}")
    results = {}
    for count in (10, 100, 1000):
        ours, floor = measure(compiled, count, args.repeats)
        results[count] = ours
        share = 100 * ours / BLOCK_SECONDS
        row = f"{count:>8} {ours * 1e3:>8.3f} {floor * 1e3:>8.4f} {ours / floor:>8.1f}"
        print(f"{row} {share:>11.2f}%")
    growth = results[1000] / results[10]
    verdict = "meets" if results[100] < 0.002 else "misses"
    print(
        f"summary: 100 sources mix in {results[100] * 1e3:.3f} ms per 20 ms block "
        f"({100 * results[100] / BLOCK_SECONDS:.1f}% of real time, {verdict} the < 2 ms target); "
        f"10 -> 1000 sources costs {growth:.1f}x"
    )


if __name__ == "__main__":
    main()
