"""Large synthetic worlds, built with numpy alone, for tests and benchmarks at scale."""

from __future__ import annotations

import numpy as np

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
)


def _segments(lines: int, cells: int, segments: int, size: float):
    """Fine segments of `lines` parallel grid lines, each crossing `cells` cells: the line
    index, the cell along it, and the start/end coordinate along the line."""
    line, step = np.divmod(np.arange(lines * cells * segments), cells * segments)
    d = size / segments
    return line, step // segments, step * d, (step + 1) * d


def lattice_world(columns: int, rows: int, segments: int = 1, size: float = 4.0) -> World:
    """A columns x rows grid of square rooms joined by portals; every cell side is cut into
    `segments` walls. Walls: 2 * columns * rows * segments plus the outer edge. Floors step
    by 0.25 m in a repeating pattern, so portals have upper and lower parts."""
    # Horizontal lines y = j*size run +x with the room below in front (the right side);
    # the bottom line runs -x so that its only room, above, is in front.
    j, c, a, b = _segments(rows + 1, columns, segments, size)
    below, above = (
        np.where(j > 0, c * rows + j - 1, NO_INDEX),
        np.where(j < rows, c * rows + j, NO_INDEX),
    )
    flip = below == NO_INDEX
    h_start = np.column_stack([np.where(flip, b, a), j * size])
    h_end = np.column_stack([np.where(flip, a, b), j * size])
    h_front, h_back = np.where(flip, above, below), np.where(flip, NO_INDEX, above)
    # Vertical lines x = i*size run +y with the room to the right in front.
    i, r, a, b = _segments(columns + 1, rows, segments, size)
    right, left = (
        np.where(i < columns, i * rows + r, NO_INDEX),
        np.where(i > 0, (i - 1) * rows + r, NO_INDEX),
    )
    flip = right == NO_INDEX
    v_start = np.column_stack([i * size, np.where(flip, b, a)])
    v_end = np.column_stack([i * size, np.where(flip, a, b)])
    v_front, v_back = np.where(flip, left, right), np.where(flip, NO_INDEX, left)

    ends = np.concatenate([h_start, v_start, h_end, v_end])
    points, index = np.unique(np.round(ends, 9), axis=0, return_inverse=True)
    count = len(ends) // 2
    vertices = np.zeros(len(points), dtype=VERTEX_DTYPE)
    vertices["x"], vertices["y"] = points[:, 0], points[:, 1]

    walls = empty(WALL_DTYPE, count)
    walls["v0"], walls["v1"] = index.ravel()[:count], index.ravel()[count:]
    walls["front"] = np.concatenate([h_front, v_front])
    walls["back"] = np.concatenate([h_back, v_back])
    portal = walls["back"] != NO_INDEX
    walls["front_middle"][~portal] = 0
    for side in ("front_upper", "front_lower", "back_upper", "back_lower"):
        walls[side][portal] = 0

    room_count = columns * rows
    rooms = empty(ROOM_DTYPE, room_count)
    cell = np.arange(room_count)
    rooms["floor"] = 0.25 * ((cell // rows + cell % rows) % 3)
    rooms["ceiling"] = rooms["floor"] + 3.0
    rooms["floor_tex"], rooms["ceiling_tex"] = 1, 2
    rooms["light"], rooms["absorption"] = 0.8, 0.6
    rooms["channel"] = cell
    things = empty(THING_DTYPE, 1)
    things["kind"], things["x"], things["y"] = ThingKind.SPAWN, size / 2, size / 2
    return World(
        vertices=vertices,
        walls=walls,
        rooms=rooms,
        things=things,
        room_names=tuple(f"cell_{k // rows}_{k % rows}" for k in range(room_count)),
        textures=tuple(Texture(n, f"textures/{n}.png") for n in ("wall", "floor", "ceiling")),
        channels=tuple(Channel(f"239.255.{1 + k // 250}.{1 + k % 250}", 50000) for k in cell),
        name=f"lattice-{columns}x{rows}x{segments}",
    )
