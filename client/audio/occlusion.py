"""Wall occlusion of voices: the direct path from speaker to listener, tested against walls.

Each solid wall the path crosses passes (1 - absorption) of the amplitude, where absorption is
that of the wall's front room; an open portal passes everything. A closed door is a portal
with no opening, so it blocks like a wall, and opening it restores the level. Windows are
glass: they attenuate like solid walls even though they can be seen through.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from worlds.compiled import CompiledWorld, ray_hits
from worlds.model import NO_INDEX, WallFlag

# A portal narrower than this (ceiling minus floor, metres) no longer lets sound through.
MIN_OPENING = 0.05


def wall_transmission(compiled: CompiledWorld) -> np.ndarray:
    """The amplitude factor each wall applies to a sound path crossing it."""
    rooms = compiled.world.rooms
    front, back = compiled.front, compiled.back
    solid_factor = 1.0 - np.clip(rooms["absorption"][front].astype(np.float64), 0.0, 1.0)
    portal = back != NO_INDEX
    safe_back = np.where(portal, back, front)
    opening = np.minimum(rooms["ceiling"][front], rooms["ceiling"][safe_back]) - np.maximum(
        rooms["floor"][front], rooms["floor"][safe_back]
    )
    glass = (compiled.flags & WallFlag.WINDOW) != 0
    passes = portal & (opening > MIN_OPENING) & ~glass
    return np.where(passes, 1.0, solid_factor)


def path_transmission(
    compiled: CompiledWorld,
    transmission: np.ndarray,
    listener_x: float,
    listener_y: float,
    source_x: np.ndarray,
    source_y: np.ndarray,
) -> np.ndarray:
    """Per source, the product of `transmission` over the walls between it and the listener."""
    b = compiled.blockmap
    return _path_transmission(
        listener_x, listener_y, np.ascontiguousarray(source_x, np.float64),
        np.ascontiguousarray(source_y, np.float64), compiled.x0, compiled.y0, compiled.x1,
        compiled.y1, transmission, b.origin_x, b.origin_y, b.cell, b.nx, b.ny, b.cell_start,
        b.cell_walls,
    )  # fmt: skip


@njit(cache=True, nogil=True)
def _path_transmission(lx, ly, sx, sy, x0, y0, x1, y1, factor, ox, oy, cell, nx, ny, start, walls):
    out = np.ones(sx.shape[0])
    for s in range(sx.shape[0]):
        dx, dy = sx[s] - lx, sy[s] - ly
        length = np.hypot(dx, dy)
        if length == 0.0:
            continue
        ids, _ = ray_hits(lx, ly, dx / length, dy / length, length, x0, y0, x1, y1,
                                  ox, oy, cell, nx, ny, start, walls)  # fmt: skip
        # A wall listed in several blockmap cells is met once per cell: count it once.
        for w in np.unique(ids):
            out[s] *= factor[w]
    return out
