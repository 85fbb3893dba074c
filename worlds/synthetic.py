"""Large synthetic worlds, built with numpy alone, for tests and benchmarks at scale."""

from __future__ import annotations

import itertools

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

    room_count = columns * rows
    cell = np.arange(room_count)
    rooms = empty(ROOM_DTYPE, room_count)
    rooms["floor"] = 0.25 * ((cell // rows + cell % rows) % 3)
    rooms["ceiling"] = rooms["floor"] + 3.0
    names = tuple(f"cell_{k // rows}_{k % rows}" for k in range(room_count))
    return _world(np.concatenate([h_start, v_start]), np.concatenate([h_end, v_end]),
                  np.concatenate([h_front, v_front]), np.concatenate([h_back, v_back]), rooms,
                  names, size, f"lattice-{columns}x{rows}x{segments}")  # fmt: skip


def _world(starts, ends, fronts, backs, rooms, names, size: float, name: str) -> World:
    """A world of the walls starts[k] -> ends[k] between rooms (floors and ceilings set):
    portals show their upper and lower parts, solid walls their middle, one texture each."""
    points, index = np.unique(np.round(np.concatenate([starts, ends]), 9), axis=0,
                              return_inverse=True)  # fmt: skip
    count = len(starts)
    vertices = np.zeros(len(points), dtype=VERTEX_DTYPE)
    vertices["x"], vertices["y"] = points[:, 0], points[:, 1]

    walls = empty(WALL_DTYPE, count)
    walls["v0"], walls["v1"] = index.ravel()[:count], index.ravel()[count:]
    walls["front"], walls["back"] = fronts, backs
    portal = walls["back"] != NO_INDEX
    walls["front_middle"][~portal] = 0
    for side in ("front_upper", "front_lower", "back_upper", "back_lower"):
        walls[side][portal] = 0

    cell = np.arange(len(rooms))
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
        room_names=names,
        textures=tuple(Texture(n, f"textures/{n}.png") for n in ("wall", "floor", "ceiling")),
        channels=tuple(Channel(f"239.255.{1 + k // 250}.{1 + k % 250}", 50000) for k in cell),
        name=name,
    )


def _edge(start, end, pieces: int, door: float | None):
    """The walls of one room side from `start` to `end`: `pieces` solid walls, split around a
    centred doorway `door` metres wide (None: no doorway). Yields (a, b, is_door)."""
    a, b = np.asarray(start, float), np.asarray(end, float)
    length = float(np.hypot(*(b - a)))
    if door is None:
        cuts = [(np.linspace(0.0, 1.0, pieces + 1), False)]
    else:
        half = 0.5 * door / length
        cuts = [(np.linspace(0.0, 0.5 - half, pieces // 2 + 1), False),
                (np.array([0.5 - half, 0.5 + half]), True),
                (np.linspace(0.5 + half, 1.0, pieces - pieces // 2 + 1), False)]  # fmt: skip
    for fractions, is_door in cuts:
        for f0, f1 in itertools.pairwise(fractions):
            yield tuple(a + f0 * (b - a)), tuple(a + f1 * (b - a)), is_door


def building_world(columns: int, rows: int, segments: int = 8, size: float = 4.0,
                   wall: float = 0.2, door: float = 1.0) -> World:  # fmt: skip
    """A columns x rows block of square rooms behind solid walls `wall` thick, each side cut
    into `segments` walls around a centred doorway `door` wide; a doorway is a small room of
    its own (lower lintel) joining the two rooms. Unlike `lattice_world`, views end at the
    nearest solid wall, as in a building."""
    g = wall / 2
    starts, ends, fronts, backs = [], [], [], []

    def add(a, b, front: int, back: int = NO_INDEX) -> None:
        starts.append(a)
        ends.append(b)
        fronts.append(front)
        backs.append(back)

    room_count = columns * rows
    door_room = {}  # (cell, "x" or "y") -> the doorway room east or north of that cell
    for i in range(columns):
        for j in range(rows):
            if i + 1 < columns:
                door_room[i * rows + j, "x"] = room_count + len(door_room)
            if j + 1 < rows:
                door_room[i * rows + j, "y"] = room_count + len(door_room)
    for i in range(columns):
        for j in range(rows):
            cell = i * rows + j
            x0, y0, x1, y1 = i * size + g, j * size + g, (i + 1) * size - g, (j + 1) * size - g
            # Clockwise (interior on the right): west up, north east, east down, south west.
            west = door_room.get((cell - rows, "x")) if i > 0 else None
            south = door_room.get((cell - 1, "y")) if j > 0 else None
            north, east = door_room.get((cell, "y")), door_room.get((cell, "x"))
            sides = (((x0, y0), (x0, y1), west), ((x0, y1), (x1, y1), north),
                     ((x1, y1), (x1, y0), east), ((x1, y0), (x0, y0), south))  # fmt: skip
            for a, b, doorway in sides:
                width = None if doorway is None else door
                for p, q, is_door in _edge(a, b, segments, width):
                    add(p, q, cell, doorway if is_door else NO_INDEX)
    for (cell, axis), room in door_room.items():
        i, j = divmod(cell, rows)
        if axis == "x":  # between this cell and the one east of it, along x = (i+1)*size
            x, yc = (i + 1) * size, (j + 0.5) * size
            add((x + g, yc - door / 2), (x - g, yc - door / 2), room)
            add((x - g, yc + door / 2), (x + g, yc + door / 2), room)
        else:
            xc, y = (i + 0.5) * size, (j + 1) * size
            add((xc - door / 2, y - g), (xc - door / 2, y + g), room)
            add((xc + door / 2, y + g), (xc + door / 2, y - g), room)
    rooms = empty(ROOM_DTYPE, room_count + len(door_room))
    rooms["ceiling"] = 3.0
    rooms["ceiling"][room_count:] = 2.2  # a doorway's lintel
    names = tuple(f"cell_{k // rows}_{k % rows}" for k in range(room_count)) + tuple(
        f"door_{k}" for k in range(len(door_room))
    )
    return _world(np.array(starts), np.array(ends), np.array(fronts), np.array(backs), rooms,
                  names, size, f"building-{columns}x{rows}x{segments}")  # fmt: skip
