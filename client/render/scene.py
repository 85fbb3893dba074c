"""The compiled world repacked as the kernel tuples the renderer reads every frame.

Built once per compiled world: per-wall edge vectors, texture and offset matrices, each room's
boundary walls (CSR, both sides of a portal), and the mip atlas split into flat columns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from worlds.compiled import CompiledWorld
from worlds.model import NO_INDEX, SIDE_TEXTURES

SIDE_OFFSETS = ("front_xoff", "front_yoff", "back_xoff", "back_yoff")


@dataclass(frozen=True, eq=False)
class SceneTables:
    compiled: CompiledWorld
    geo: tuple  # see kernels: x0 y0 ex ey length front back flags tex offsets source start walls
    blockmap: tuple
    rooms: tuple  # floor, ceiling, floor_tex, ceiling_tex, light
    atlas: tuple  # texels, level offset, level width, level height, first level, level count
    texture_index: dict[str, int]


def room_walls(front: np.ndarray, back: np.ndarray, room_count: int):
    """CSR of every wall bounding each room (a portal is listed in both its rooms)."""
    walls = np.arange(len(front), dtype=np.int32)
    two_sided = back != NO_INDEX
    rooms = np.concatenate([front, back[two_sided]])
    ids = np.concatenate([walls, walls[two_sided]])
    keep = rooms != NO_INDEX
    rooms, ids = rooms[keep], ids[keep]
    order = np.argsort(rooms, kind="stable")
    start = np.zeros(room_count + 1, np.int32)
    np.cumsum(np.bincount(rooms, minlength=room_count), out=start[1:])
    return start, np.ascontiguousarray(ids[order])


def scene_tables(compiled: CompiledWorld) -> SceneTables:
    world = compiled.world
    walls, rooms = world.walls, world.rooms
    start, members = room_walls(compiled.front, compiled.back, len(rooms))
    tex = np.ascontiguousarray(np.column_stack([walls[n] for n in SIDE_TEXTURES]), np.int32)
    offsets = np.column_stack([walls[n] for n in SIDE_OFFSETS]).astype(np.float64)
    geo = (
        compiled.x0,
        compiled.y0,
        np.ascontiguousarray(compiled.x1 - compiled.x0),
        np.ascontiguousarray(compiled.y1 - compiled.y0),
        compiled.length,
        compiled.front.astype(np.int32),
        compiled.back.astype(np.int32),
        compiled.flags.astype(np.int32),
        tex.reshape(-1, 6),
        np.ascontiguousarray(offsets.reshape(-1, 4)),
        np.ascontiguousarray(walls["source"], np.int32),
        start,
        members,
    )
    b = compiled.blockmap
    blockmap = (float(b.origin_x), float(b.origin_y), float(b.cell), int(b.nx), int(b.ny),
                b.cell_start, b.cell_walls)  # fmt: skip
    room_columns = (
        np.ascontiguousarray(rooms["floor"], np.float64),
        np.ascontiguousarray(rooms["ceiling"], np.float64),
        np.ascontiguousarray(rooms["floor_tex"], np.int32),
        np.ascontiguousarray(rooms["ceiling_tex"], np.int32),
        np.ascontiguousarray(rooms["light"], np.float64),
    )
    m = compiled.mips
    levels = m.levels
    atlas = (
        m.texels,
        np.ascontiguousarray(levels["offset"], np.int64),
        np.ascontiguousarray(levels["width"], np.int64),
        np.ascontiguousarray(levels["height"], np.int64),
        m.first_level.astype(np.int64),
        m.level_count.astype(np.int64),
    )
    names = {name: i for i, name in enumerate(world.texture_names)}
    return SceneTables(compiled, geo, blockmap, room_columns, atlas, names)
