"""The compiled world: what the renderer, the audio occlusion and collision read.

Compiling turns a `World` into flat float64 wall columns, a uniform-grid blockmap (Doom's
BLOCKMAP idea: each cell lists the walls that touch it), room adjacency through portals and
power-of-two texture mip pyramids packed into one texel atlas. Queries are numba kernels over
those arrays, so their cost follows what a ray or point touches, not the size of the world.
"""

from __future__ import annotations

import hashlib
import itertools
from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from worlds.model import NO_INDEX, SIDE_TEXTURES, World

MIP_DTYPE = np.dtype([("offset", "i8"), ("width", "i4"), ("height", "i4")])
MAX_TEXTURE_SIZE = 512
PLACEHOLDER_SIZE = 64
# Rays stop being collected past this many walls: no view or sound path crosses more.
MAX_RAY_HITS = 4096
# Grid caps: a world spanning the whole legal coordinate range, or walls of every legal
# length, still compile in bounded time and memory (the cells grow instead).
MAX_GRID_CELLS = 1 << 20
MAX_GRID_STEPS = 1 << 22  # cells walked along all walls' major axes together
_BATCH_STEPS = 1 << 18


@dataclass(frozen=True, eq=False)
class Blockmap:
    origin_x: float
    origin_y: float
    cell: float
    nx: int
    ny: int
    cell_start: np.ndarray  # int32 (nx*ny + 1): CSR offsets into cell_walls
    cell_walls: np.ndarray  # int32


@dataclass(frozen=True, eq=False)
class MipAtlas:
    """Every texture's mip chain in one RGB texel array, so kernels take one buffer."""

    texels: np.ndarray  # uint8 (total, 3)
    levels: np.ndarray  # MIP_DTYPE, all levels of all textures
    first_level: np.ndarray  # int32 per texture: index into levels of its full-size level
    level_count: np.ndarray  # int32 per texture


@dataclass(frozen=True, eq=False)
class CompiledWorld:
    world: World
    x0: np.ndarray
    y0: np.ndarray
    x1: np.ndarray
    y1: np.ndarray
    length: np.ndarray
    front: np.ndarray
    back: np.ndarray
    flags: np.ndarray
    blockmap: Blockmap
    adjacency_start: np.ndarray  # int32 (rooms + 1): CSR offsets into the two arrays below
    adjacency_room: np.ndarray  # int32: neighbouring room through a portal
    adjacency_wall: np.ndarray  # int32: the portal wall
    room_bounds: np.ndarray  # float64 (rooms, 4): min x, min y, max x, max y
    mips: MipAtlas

    def room_at(self, x: float, y: float) -> int:
        """The room containing (x, y), or NO_INDEX outside every room."""
        b = self.blockmap
        return int(
            _room_at(x, y, self.x0, self.y0, self.x1, self.y1, self.front, self.back,
                     b.origin_x, b.origin_y, b.cell, b.nx, b.ny, b.cell_start, b.cell_walls)
        )  # fmt: skip

    def walls_along_ray(
        self, x: float, y: float, dx: float, dy: float, max_distance: float = np.inf
    ) -> tuple[np.ndarray, np.ndarray]:
        """Walls the ray (x, y) + t*(dx, dy)/|d| meets within max_distance: ids and distances,
        nearest first."""
        norm = float(np.hypot(dx, dy))
        if norm == 0.0:
            return np.empty(0, np.int32), np.empty(0)
        b = self.blockmap
        ids, dist = ray_hits(
            x, y, dx / norm, dy / norm, max_distance, self.x0, self.y0, self.x1, self.y1,
            b.origin_x, b.origin_y, b.cell, b.nx, b.ny, b.cell_start, b.cell_walls,
        )  # fmt: skip
        order = np.argsort(dist, kind="stable")
        ids, dist = ids[order], dist[order]
        _, first = np.unique(ids, return_index=True)
        keep = np.sort(first)
        return ids[keep], dist[keep]

    def walls_between(self, ax: float, ay: float, bx: float, by: float) -> np.ndarray:
        """Walls the segment a -> b crosses, nearest to a first."""
        ids, _ = self.walls_along_ray(ax, ay, bx - ax, by - ay, float(np.hypot(bx - ax, by - ay)))
        return ids

    def neighbours(self, room: int) -> tuple[np.ndarray, np.ndarray]:
        """Rooms adjacent to `room` through portals, and the portal walls."""
        lo, hi = self.adjacency_start[room], self.adjacency_start[room + 1]
        return self.adjacency_room[lo:hi], self.adjacency_wall[lo:hi]


def without_dangling_references(world: World) -> World:
    """`world` with every texture and source index that names no entry set to NO_INDEX
    (the same world object when there is none)."""
    tables = {"walls": world.walls, "rooms": world.rooms, "things": world.things}
    references = [("walls", c, len(world.textures)) for c in SIDE_TEXTURES] + [
        ("rooms", "floor_tex", len(world.textures)), ("rooms", "ceiling_tex", len(world.textures)),
        ("walls", "source", len(world.sources)), ("things", "ref", len(world.sources)),
    ]  # fmt: skip
    changed: dict[str, np.ndarray] = {}
    for table, column, count in references:
        values = tables[table][column]
        dangling = (values != NO_INDEX) & ((values < 0) | (values >= count))
        if dangling.any():
            fixed = changed.setdefault(table, tables[table].copy())
            fixed[column][dangling] = NO_INDEX
    return world.with_changes(**changed) if changed else world


def compile_world(
    world: World, texture_images: Mapping[str, np.ndarray] | None = None
) -> CompiledWorld:
    """Compile `world`. `texture_images` maps texture names to RGB uint8 images; a texture
    without an image gets a generated checkerboard, so a world always renders. A texture or
    source index past the end of its table (a damaged file: the validator warns of it) is
    dropped, as if none were given: the kernels index without bounds checks."""
    world = without_dangling_references(world)
    a, b = world.wall_points()
    x0, y0 = np.ascontiguousarray(a[:, 0]), np.ascontiguousarray(a[:, 1])
    x1, y1 = np.ascontiguousarray(b[:, 0]), np.ascontiguousarray(b[:, 1])
    front = np.ascontiguousarray(world.walls["front"])
    back = np.ascontiguousarray(world.walls["back"])
    start, neighbour, via = _adjacency(front, back, len(world.rooms))
    return CompiledWorld(
        world=world,
        x0=x0,
        y0=y0,
        x1=x1,
        y1=y1,
        length=np.hypot(x1 - x0, y1 - y0),
        front=front,
        back=back,
        flags=np.ascontiguousarray(world.walls["flags"]),
        blockmap=build_blockmap(x0, y0, x1, y1),
        adjacency_start=start,
        adjacency_room=neighbour,
        adjacency_wall=via,
        room_bounds=_room_bounds(x0, y0, x1, y1, front, back, len(world.rooms)),
        mips=build_mip_atlas(world.texture_names, texture_images or {}),
    )


def _adjacency(front: np.ndarray, back: np.ndarray, room_count: int):
    portals = np.flatnonzero(back != NO_INDEX)
    source = np.concatenate([front[portals], back[portals]])
    target = np.concatenate([back[portals], front[portals]])
    walls = np.concatenate([portals, portals]).astype(np.int32)
    order = np.argsort(source, kind="stable")
    start = np.zeros(room_count + 1, np.int32)
    np.cumsum(np.bincount(source, minlength=room_count), out=start[1:])
    return start, target[order].astype(np.int32), walls[order]


def _room_bounds(x0, y0, x1, y1, front, back, room_count: int) -> np.ndarray:
    bounds = np.tile([np.inf, np.inf, -np.inf, -np.inf], (room_count, 1))
    for side in (front, back):
        valid = side != NO_INDEX
        rooms = side[valid]
        for xs, ys in ((x0, y0), (x1, y1)):
            np.minimum.at(bounds[:, 0], rooms, xs[valid])
            np.minimum.at(bounds[:, 1], rooms, ys[valid])
            np.maximum.at(bounds[:, 2], rooms, xs[valid])
            np.maximum.at(bounds[:, 3], rooms, ys[valid])
    return bounds


def build_blockmap(
    x0: np.ndarray, y0: np.ndarray, x1: np.ndarray, y1: np.ndarray, cell: float | None = None
) -> Blockmap:
    """A uniform grid listing, per cell, every wall whose segment touches the cell."""
    lo_x = float(min(x0.min(initial=0.0), x1.min(initial=0.0))) - 1e-3
    lo_y = float(min(y0.min(initial=0.0), y1.min(initial=0.0))) - 1e-3
    hi_x = float(max(x0.max(initial=1.0), x1.max(initial=1.0))) + 1e-3
    hi_y = float(max(y0.max(initial=1.0), y1.max(initial=1.0))) + 1e-3
    if cell is None:
        cell = _cell_size(x0, y0, x1, y1, hi_x - lo_x, hi_y - lo_y)
    nx = int(np.ceil((hi_x - lo_x) / cell))
    ny = int(np.ceil((hi_y - lo_y) / cell))
    cells, walls = _wall_cells(x0, y0, x1, y1, lo_x, lo_y, cell, nx, ny)
    order = np.argsort(cells, kind="stable")
    start = np.zeros(nx * ny + 1, np.int32)
    np.cumsum(np.bincount(cells, minlength=nx * ny), out=start[1:])
    return Blockmap(lo_x, lo_y, cell, nx, ny, start, walls[order].astype(np.int32))


def _cell_size(x0, y0, x1, y1, width: float, height: float) -> float:
    """About two walls' worth of area per cell, within sane bounds; larger where the grid
    would pass MAX_GRID_CELLS or its walls would walk more than MAX_GRID_STEPS cells."""
    cell = float(np.clip(2.0 * np.sqrt(width * height / max(len(x0), 1)), 0.5, 16.0))
    walked = float(np.maximum(np.abs(x1 - x0), np.abs(y1 - y0)).sum())
    return max(cell, float(np.sqrt(width * height / MAX_GRID_CELLS)), walked / MAX_GRID_STEPS)


def _wall_cells(x0, y0, x1, y1, ox, oy, cell, nx, ny) -> tuple[np.ndarray, np.ndarray]:
    """(cell, wall) pairs, wall by wall: every cell whose closed square the wall touches."""
    # Walls go in batches of about _BATCH_STEPS cells walked, which bounds the work arrays.
    walked = np.cumsum(np.maximum(np.abs(x1 - x0), np.abs(y1 - y0)) / cell + 2.0)
    total = float(walked[-1]) if len(walked) else 0.0
    cuts = np.searchsorted(walked, np.arange(_BATCH_STEPS, total, _BATCH_STEPS))
    edges = np.unique(np.concatenate(([0], cuts, [len(x0)])))
    cells, walls = [np.empty(0, np.int64)], [np.empty(0, np.int64)]
    for a, b in itertools.pairwise(edges):
        c, w = _walk(x0[a:b], y0[a:b], x1[a:b], y1[a:b], ox, oy, cell, nx, ny)
        cells.append(c)
        walls.append(w + a)
    return np.concatenate(cells), np.concatenate(walls)


def _walk(x0, y0, x1, y1, ox, oy, cell, nx, ny) -> tuple[np.ndarray, np.ndarray]:
    """`_wall_cells` for one batch. Each wall steps cell by cell along its major axis u and
    lists the few cells of its minor axis v that it spans in that step; the corner test then
    keeps exactly the cells the segment touches, so the result is the bounding-box scan's."""
    steep = np.abs(y1 - y0) > np.abs(x1 - x0)
    u0, u1, v0, v1 = (np.where(steep, a, b) for a, b in ((y0, x0), (y1, x1), (x0, y0), (x1, y1)))
    ou, ov = np.where(steep, oy, ox), np.where(steep, ox, oy)
    nu, nv = np.where(steep, ny, nx), np.where(steep, nx, ny)
    u_min, u_max = np.minimum(u0, u1), np.maximum(u0, u1)
    v_first = _cell_of(np.minimum(v0, v1), ov, cell, nv)
    v_last = _cell_of(np.maximum(v0, v1), ov, cell, nv)
    wall, k = _ranges(_cell_of(u_min, ou, cell, nu), _cell_of(u_max, ou, cell, nu))
    du = u1 - u0
    slope = np.divide(v1 - v0, du, out=np.zeros_like(du), where=du != 0)[wall]
    ua = np.maximum(ou[wall] + k * cell, u_min[wall])
    ub = np.minimum(ou[wall] + (k + 1) * cell, u_max[wall])
    va = v0[wall] + (ua - u0[wall]) * slope
    vb = v0[wall] + (ub - u0[wall]) * slope
    # A millionth of a cell of margin covers float rounding; the corner test has the last word.
    low = np.floor((np.minimum(va, vb) - ov[wall]) / cell - 1e-6).astype(np.int64)
    high = np.floor((np.maximum(va, vb) - ov[wall]) / cell + 1e-6).astype(np.int64)
    low = np.clip(low, v_first[wall], v_last[wall])
    step, r = _ranges(low, np.clip(high, v_first[wall], v_last[wall]))
    wall, k = wall[step], k[step]
    cx = np.where(steep[wall], r, k)
    cy = np.where(steep[wall], k, r)
    hit = _touches(x0, y0, x1, y1, wall, cx, cy, ox, oy, cell)
    return (cy * nx + cx)[hit], wall[hit]


def _cell_of(value: np.ndarray, origin, cell: float, n) -> np.ndarray:
    return np.clip(((value - origin) // cell).astype(np.int64), 0, n - 1)


def _ranges(first: np.ndarray, last: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every integer of each inclusive range first[i]..last[i], with its i."""
    counts = last - first + 1
    item = np.repeat(np.arange(len(first)), counts)
    return item, first[item] + np.arange(len(item)) - np.repeat(np.cumsum(counts) - counts, counts)


def _touches(x0, y0, x1, y1, wall, cx, cy, ox, oy, cell) -> np.ndarray:
    """Whether cell (cx, cy) meets wall's line: not all four corners strictly on one side."""
    dx, dy = x1[wall] - x0[wall], y1[wall] - y0[wall]
    sides = []
    for ex in (0, 1):
        for ey in (0, 1):
            px = ox + (cx + ex) * cell - x0[wall]
            py = oy + (cy + ey) * cell - y0[wall]
            sides.append(np.sign(dx * py - dy * px))
    sides = np.stack(sides)
    return ~((sides > 0).all(axis=0) | (sides < 0).all(axis=0))


@njit(cache=True, nogil=True)
def _room_at(x, y, x0, y0, x1, y1, front, back, ox, oy, cell, nx, ny, start, cell_walls):
    """Cast a ray towards +x; the nearest wall it crosses says which room (x, y) is in."""
    cy = int((y - oy) // cell)
    cx = int((x - ox) // cell)
    if cy < 0 or cy >= ny or cx >= nx:
        return -1
    cx = max(cx, 0)
    best = np.inf
    best_wall = -1
    best_slope = np.inf
    while cx < nx:
        c = cy * nx + cx
        for k in range(start[c], start[c + 1]):
            w = cell_walls[k]
            ya, yb = y0[w], y1[w]
            if (ya <= y) == (yb <= y):
                continue  # the wall does not straddle the ray's line (half-open rule)
            slope = (x1[w] - x0[w]) / (yb - ya)
            xi = x0[w] + (y - ya) * slope
            # The ray may meet two walls at a shared vertex; the half-open rule counts the
            # vertex as lying just below the ray, so the nearer wall there is the one that is
            # nearer just above it: the smaller dx/dy.
            if x <= xi and (xi < best or (xi == best and slope < best_slope)):
                best = xi
                best_wall = w
                best_slope = slope
        if best_wall >= 0 and best <= ox + (cx + 1) * cell:
            break
        cx += 1
    if best_wall < 0:
        return -1
    cross = (x1[best_wall] - x0[best_wall]) * (y - y0[best_wall]) - (
        y1[best_wall] - y0[best_wall]
    ) * (x - x0[best_wall])
    return front[best_wall] if cross < 0 else back[best_wall]


@njit(cache=True, nogil=True)
def ray_hits(x, y, dx, dy, max_t, x0, y0, x1, y1, ox, oy, cell, nx, ny, start, cell_walls):
    """Grid DDA (Amanatides & Woo) over the blockmap, collecting segment hits."""
    ids = np.empty(64, np.int32)
    dist = np.empty(64)
    n = 0
    cx = int((x - ox) // cell)
    cy = int((y - oy) // cell)
    step_x = 1 if dx > 0 else -1
    step_y = 1 if dy > 0 else -1
    next_x = ox + (cx + (1 if dx > 0 else 0)) * cell
    next_y = oy + (cy + (1 if dy > 0 else 0)) * cell
    t_max_x = (next_x - x) / dx if dx != 0 else np.inf
    t_max_y = (next_y - y) / dy if dy != 0 else np.inf
    t_dx = cell / abs(dx) if dx != 0 else np.inf
    t_dy = cell / abs(dy) if dy != 0 else np.inf
    t_cell = 0.0
    while t_cell <= max_t and n < MAX_RAY_HITS:
        if 0 <= cx < nx and 0 <= cy < ny:
            c = cy * nx + cx
            for k in range(start[c], start[c + 1]):
                w = cell_walls[k]
                ex, ey = x1[w] - x0[w], y1[w] - y0[w]
                denom = dx * ey - dy * ex
                if denom == 0.0:
                    continue
                qx, qy = x0[w] - x, y0[w] - y
                t = (qx * ey - qy * ex) / denom
                u = (qx * dy - qy * dx) / denom
                if 0.0 <= u <= 1.0 and 0.0 <= t <= max_t:
                    if n == ids.shape[0]:
                        ids = np.concatenate((ids, np.empty(n, np.int32)))
                        dist = np.concatenate((dist, np.empty(n)))
                    ids[n] = w
                    dist[n] = t
                    n += 1
        elif (
            (cx < 0 and dx <= 0)
            or (cx >= nx and dx >= 0)
            or (cy < 0 and dy <= 0)
            or (cy >= ny and dy >= 0)
        ):
            break  # left the grid for good
        if t_max_x < t_max_y:
            t_cell = t_max_x
            t_max_x += t_dx
            cx += step_x
        else:
            t_cell = t_max_y
            t_max_y += t_dy
            cy += step_y
    return ids[:n], dist[:n]


def to_power_of_two(image: np.ndarray) -> np.ndarray:
    """Resize to the nearest power-of-two size per axis (capped), as mip chains need."""
    h, w = image.shape[:2]
    size_w = int(min(MAX_TEXTURE_SIZE, 2 ** round(np.log2(max(w, 1)))))
    size_h = int(min(MAX_TEXTURE_SIZE, 2 ** round(np.log2(max(h, 1)))))
    if (size_w, size_h) == (w, h):
        return np.ascontiguousarray(image)
    return cv2.resize(image, (size_w, size_h), interpolation=cv2.INTER_AREA)


def mip_chain(image: np.ndarray) -> list[np.ndarray]:
    """The paper's power-of-two reductions, down to one texel on the short side."""
    levels = [to_power_of_two(image)]
    while min(levels[-1].shape[:2]) > 1:
        h, w = levels[-1].shape[:2]
        levels.append(cv2.resize(levels[-1], (w // 2, h // 2), interpolation=cv2.INTER_AREA))
    return levels


def placeholder_texture(seed: int) -> np.ndarray:
    """A checkerboard tinted by `seed`, for textures whose image is missing."""
    rng = np.random.default_rng(seed)
    tint = rng.integers(80, 200, 3)
    yy, xx = np.mgrid[:PLACEHOLDER_SIZE, :PLACEHOLDER_SIZE]
    checker = ((xx // 8 + yy // 8) % 2).astype(np.float64)[..., None]
    return (tint * (0.6 + 0.4 * checker)).astype(np.uint8)


def build_mip_atlas(names: tuple[str, ...], images: Mapping[str, np.ndarray]) -> MipAtlas:
    """Each texture's mip chain, packed once per distinct image: names whose images are the
    same array, or arrays of equal content, share one chain (the client gives every texture
    showing one chunk the same array, so thousands of names may show one image). The kernels
    reach a texture's levels only through first_level and level_count, so sharing rows
    changes no texel they read."""
    chunks: list[np.ndarray] = []
    rows: list[tuple[int, int, int]] = []
    first = np.zeros(len(names), np.int32)
    count = np.zeros(len(names), np.int32)
    chains: dict[tuple, tuple[int, int]] = {}  # image key -> (first level row, level count)
    keys = _ImageKeys()
    offset = 0
    for i, name in enumerate(names):
        image = images.get(name)
        key = ("placeholder", i) if image is None else keys.of(image)
        if key not in chains:
            chain = mip_chain(image if image is not None else placeholder_texture(i))
            chains[key] = (len(rows), len(chain))
            for level in chain:
                h, w = level.shape[:2]
                rows.append((offset, w, h))
                chunks.append(level.reshape(-1, 3))
                offset += w * h
        first[i], count[i] = chains[key]
    texels = np.concatenate(chunks) if chunks else np.zeros((0, 3), np.uint8)
    return MipAtlas(np.ascontiguousarray(texels), np.array(rows, MIP_DTYPE), first, count)


class _ImageKeys:
    """Content keys of images, each array hashed once however many names it is under."""

    def __init__(self) -> None:
        self._by_id: dict[int, tuple] = {}

    def of(self, image: np.ndarray) -> tuple:
        # id() is stable here: the caller's mapping keeps every image alive for the build.
        key = self._by_id.get(id(image))
        if key is None:
            digest = hashlib.blake2b(np.ascontiguousarray(image), digest_size=32).digest()
            key = self._by_id[id(image)] = (image.shape, image.dtype.str, digest)
        return key
