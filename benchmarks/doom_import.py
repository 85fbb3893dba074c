"""Doom map import speed on Freedoom2's 32 maps.

The floor is reading each map's five lumps into numpy records (what any importer must do);
the import adds repairs, door opening, sealing, the World tables and spawn lookup; textures
are the composited RGB images the map uses. Best of 5 runs per map.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from worlds.doom import import_map, texture_images
from worlds.wad import read_wad

WAD = Path("/usr/share/games/doom/freedoom2.wad")
RUNS = 5


def best_seconds(work: Callable[[], object]) -> float:
    times = []
    for _ in range(RUNS):
        start = time.perf_counter()
        work()
        times.append(time.perf_counter() - start)
    return min(times)


def _cold_textures(wad, doom_map) -> dict:
    wad.library.decoded.clear()  # decode every patch again, as a fresh import would
    return dict(texture_images(wad, doom_map))


def main() -> None:
    wad = read_wad(WAD)
    import_map(wad, "MAP01")  # load numba's cached kernels once
    print(f"{'map':6} {'lines':>6} {'floor ms':>9} {'import ms':>10} {'ratio':>6} {'tex ms':>7}")
    totals = [0.0, 0.0, 0.0]
    map12 = (0.0, 0.0)
    for name in wad.map_names():
        lines = len(wad.map_lumps(name).linedefs)
        floor = best_seconds(lambda name=name: wad.map_lumps(name))
        doom_map = import_map(wad, name)
        imported = best_seconds(lambda name=name: import_map(wad, name))
        textures = best_seconds(lambda m=doom_map: _cold_textures(wad, m))
        totals = [t + v for t, v in zip(totals, (floor, imported, textures), strict=True)]
        if name == "MAP12":
            map12 = (imported, textures)
        print(
            f"{name:6} {lines:6d} {floor * 1e3:9.3f} {imported * 1e3:10.2f} "
            f"{imported / floor:6.0f} {textures * 1e3:7.2f}"
        )
    print(
        f"summary: MAP12 (10884 linedefs) imports in {map12[0] * 1e3:.0f} ms plus "
        f"{map12[1] * 1e3:.0f} ms of textures (target < 1 s); all 32 maps "
        f"{totals[1] * 1e3:.0f} ms + {totals[2] * 1e3:.0f} ms textures, "
        f"{totals[1] / totals[0]:.0f}x the lump-reading floor"
    )


if __name__ == "__main__":
    main()
