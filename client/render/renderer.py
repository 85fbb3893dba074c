"""The renderer: a reusable context that draws a compiled world into a caller's frame buffer.

`Renderer.render` allocates nothing per frame once warm: scratch columns, the sprite table and
the video buffer live in the renderer and only grow when a frame needs more than any before.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numba
import numpy as np

from client.render import kernels
from client.render.scene import SceneTables, scene_tables
from client.render.sprites import GREY_LUT, Sprite, SpriteKind, default_bitmap
from worlds.compiled import CompiledWorld

# Texture density: one texel per Doom map unit, with Doom's 32 units to the metre.
TEXELS_PER_METRE = 32.0
FALLOFF_METRES = 48.0  # distance at which shading reaches its floor
MAX_SEGMENTS = 256  # rooms one column may cross
CELL_SLOTS = 4  # blockmap cells a column remembers the hits of: the DDA's (gx & 1, gy & 1)
CELL_HITS = 32  # walls a remembered cell may hold that the ray line crosses
DEFAULT_EYE_HEIGHT = 1.6


@dataclass(frozen=True)
class Camera:
    """Eye at (x, y, z) in metres, looking along yaw (radians, 0 = +x, counter-clockwise)."""

    x: float
    y: float
    z: float
    yaw: float
    fov_degrees: float = 90.0


def camera_in_room(
    compiled: CompiledWorld, x: float, y: float, yaw: float, eye_height: float = DEFAULT_EYE_HEIGHT
) -> Camera:
    """A camera `eye_height` above the floor of the room at (x, y)."""
    room = compiled.room_at(x, y)
    floor = float(compiled.world.rooms["floor"][room]) if room >= 0 else 0.0
    return Camera(x, y, floor + eye_height, yaw)


def shade_table() -> np.ndarray:
    """lut[level, value]: a texel value at brightness level / (SHADE_LEVELS - 1)."""
    levels = np.arange(kernels.SHADE_LEVELS)[:, None] / (kernels.SHADE_LEVELS - 1)
    return np.round(levels * np.arange(256)[None, :]).astype(np.uint8)


def _capacity(array: np.ndarray, axis: int, needed: int) -> np.ndarray:
    """`array`, or a larger zeroed one when it holds fewer than `needed` along `axis`: scratch
    grows rarely (doubling) and is otherwise reused as is."""
    if array.shape[axis] >= needed:
        return array
    shape = list(array.shape)
    shape[axis] = max(needed, 2 * shape[axis])
    return np.zeros(shape, array.dtype)


def cell_scratch(columns: int, hits: int = CELL_HITS) -> tuple[np.ndarray, ...]:
    """Per column, the walls its ray line crosses in the last blockmap cells the walk visited:
    cell id per slot (-1: none), hit count, wall, depth (see kernels.cell_hits); a cell with
    more than `hits` of them is not remembered."""
    return (np.full((columns, CELL_SLOTS), -1, np.int64), np.zeros((columns, CELL_SLOTS), np.int64),
            np.zeros((columns, CELL_SLOTS, hits), np.int32),
            np.zeros((columns, CELL_SLOTS, hits)))  # fmt: skip


class Renderer:
    def __init__(self, width: int, height: int, threads: int = 1,
                 texels_per_metre: float = TEXELS_PER_METRE) -> None:  # fmt: skip
        if width < 1 or height < 1:
            raise ValueError(f"frame size must be positive, got {width}x{height}")
        self.width, self.height, self.threads = width, height, threads
        self.texels_per_metre = texels_per_metre
        self._lut = shade_table()
        self._row_distance = np.zeros(height)
        # Kernels draw columns, so they draw into a column-major image, transposed at the end.
        self._columns = np.zeros((width, height, 3), np.uint8)
        self._depth = np.zeros(width)
        self._seg = (
            np.zeros((width, MAX_SEGMENTS), np.int32),  # wall (-1: the ray left the world)
            np.zeros((width, MAX_SEGMENTS)),  # depth
            np.zeros((width, MAX_SEGMENTS)),  # metres along the wall's seen side
            np.zeros((width, MAX_SEGMENTS), np.int32),  # near room
            np.zeros((width, MAX_SEGMENTS), np.int32),  # far room (-1: the wall stops the ray)
            np.zeros((width, MAX_SEGMENTS), np.bool_),  # seen from the front
        )
        self._clips = (np.zeros((width, MAX_SEGMENTS), np.int32),
                       np.zeros((width, MAX_SEGMENTS), np.int32))  # fmt: skip
        self._cells = cell_scratch(width)
        # Per column, the sprites its ray meets: id, depth, fraction along the plane.
        self._hits = (np.zeros((width, 8), np.int32), np.zeros((width, 8)),
                      np.zeros((width, 8)))  # fmt: skip
        self._sprite_floats = np.zeros((7, 8))  # ax ay bx by z_bottom z_top light
        # kind (0 video, 1 atlas), ref, segmented; the kernel's first and last screen column
        self._sprite_ints = np.zeros((5, 8), np.int64)
        self._frame_table = np.zeros((3, 8), np.int64)  # offset width height
        self._default = default_bitmap()
        self._video = np.zeros(self._default.size * 8, np.uint8)
        self._tables: SceneTables | None = None

    def tables_for(self, compiled: CompiledWorld) -> SceneTables:
        if self._tables is None or self._tables.compiled is not compiled:
            self._tables = scene_tables(compiled)
        return self._tables

    def render(
        self,
        compiled: CompiledWorld,
        camera: Camera,
        sprites: Sequence[Sprite] = (),
        out: np.ndarray | None = None,
        sources: Mapping[str, np.ndarray] | None = None,
        painter: bool = False,
        interlace_phase: int = -1,
    ) -> np.ndarray:
        """Draw the view into `out` ((H, W, 3) uint8, C-contiguous) and return the depth per
        column (perpendicular metres to the first wall part at eye height; inf where the ray
        leaves the world). The depth array is the renderer's and is rewritten next frame.
        `sources` maps window video source names to 4-bit frames. `painter` selects the
        back-to-front reference mode; `interlace_phase` 0 or 1 draws only that row parity."""
        if out is None:
            out = np.zeros((self.height, self.width, 3), np.uint8)
        if out.shape != (self.height, self.width, 3) or out.dtype != np.uint8:
            raise ValueError(
                f"out must be a ({self.height}, {self.width}, 3) uint8 array, got "
                f"{out.shape} {out.dtype}"
            )
        if not out.flags.c_contiguous:
            raise ValueError("out must be C-contiguous")
        tables = self.tables_for(compiled)
        sprites = [s for s in sprites if s.width > 0 and s.height > 0]
        video, refs = self._pack_video(compiled, sprites, sources or {})
        sprite_table = self._pack_sprites(compiled, tables, camera, sprites, refs)
        self._hits = tuple(_capacity(h, 1, len(sprites)) for h in self._hits)
        cam = self._camera_tuple(camera)
        params = (int(compiled.room_at(camera.x, camera.y)), bool(painter), int(interlace_phase),
                  float(self.texels_per_metre), 1.0 / FALLOFF_METRES)  # fmt: skip
        kernel = kernels.render_frame
        if self.threads > 1:
            numba.set_num_threads(min(self.threads, numba.config.NUMBA_NUM_THREADS))
            kernel = kernels.render_frame_parallel
        kernel(self._columns, self._depth, cam, tables.geo, tables.blockmap, tables.rooms,
               tables.atlas, video, sprite_table, GREY_LUT, self._lut, self._row_distance,
               params, self._seg, self._clips, self._cells, self._hits)  # fmt: skip
        cv2.transpose(self._columns, out)
        return self._depth

    def _camera_tuple(self, camera: Camera) -> tuple[float, ...]:
        focal = (self.width / 2) / math.tan(math.radians(camera.fov_degrees) / 2)
        fx, fy = math.cos(camera.yaw), math.sin(camera.yaw)
        return (float(camera.x), float(camera.y), float(camera.z), fx, fy, -fy, fx, focal,
                self.height / 2)  # fmt: skip

    def _pack_video(self, compiled, sprites, sources) -> tuple[tuple, list[int]]:
        """Copy this frame's video (window sources, sprite frames, the default bitmap) into
        the reusable buffer. Table rows: one per world source, the default bitmap, then one
        per sprite with a frame. Returns the kernel tuple and each sprite's frame row."""
        names = compiled.world.sources
        frames = [sources.get(name) for name in names]
        default_row = len(frames)
        frames.append(self._default)
        refs = []
        for sprite in sprites:
            refs.append(len(frames) if sprite.frame is not None else default_row)
            if sprite.frame is not None:
                frames.append(sprite.frame)
        self._frame_table = table = _capacity(self._frame_table, 1, len(frames))
        total = sum(f.size for f in frames if f is not None)
        self._video = buffer = _capacity(self._video, 0, total)
        offset = 0
        rows = []
        for frame in frames:
            if frame is None:
                rows.append((-1, 0, 0))
                continue
            if frame.ndim != 2 or frame.dtype != np.uint8 or frame.size == 0:
                raise ValueError(f"video frames must be non-empty 2-D uint8 4-bit values, got "
                                 f"{frame.shape} {frame.dtype}")  # fmt: skip
            h, w = frame.shape
            # Column-major: the kernels read a frame one column per screen column.
            cv2.transpose(frame, buffer[offset : offset + frame.size].reshape(w, h))
            rows.append((offset, w, h))
            offset += frame.size
        table[:, : len(rows)] = np.array(rows).T
        return (buffer, table[0], table[1], table[2]), refs

    def _pack_sprites(self, compiled, tables, camera, sprites, refs) -> tuple:
        """The kernels' sprite table: plane ends, heights, room light and what each shows."""
        count = len(sprites)
        self._sprite_floats = floats = _capacity(self._sprite_floats, 1, count)
        self._sprite_ints = ints = _capacity(self._sprite_ints, 1, count)
        index = tables.texture_index
        # One row per sprite for the packing kernel: pose, frame row, exhibit texture (-1:
        # none), segmented. Row building is the only per-sprite Python left.
        rows = np.array([(s.x, s.y, s.yaw, s.width, s.z_bottom, s.height, ref,
                          index.get(s.texture, -1) if s.kind == SpriteKind.EXHIBIT else -1,
                          s.segmented) for s, ref in zip(sprites, refs, strict=True)],
                        np.float64).reshape(count, 9)  # fmt: skip
        b = compiled.blockmap
        kernels.pack_sprites(rows, float(camera.x), float(camera.y), len(compiled.world.sources),
                             (compiled.x0, compiled.y0, compiled.x1, compiled.y1, compiled.front,
                              compiled.back, b.origin_x, b.origin_y, b.cell, b.nx, b.ny,
                              b.cell_start, b.cell_walls),
                             tables.rooms[4], floats, ints)  # fmt: skip
        f, i = floats[:, :count], ints[:, :count]
        return (f[0], f[1], f[2], f[3], f[4], f[5], i[0], i[1], i[2], f[6], i[3], i[4])


_shared: dict[tuple[int, int], Renderer] = {}


def render(
    compiled: CompiledWorld,
    camera: Camera,
    sprites: Sequence[Sprite] = (),
    out: np.ndarray | None = None,
    renderer: Renderer | None = None,
    **options,
) -> np.ndarray:
    """Render with `renderer`, or a renderer shared per frame size when none is given."""
    if renderer is None:
        if out is None:
            raise ValueError("render needs `out` (or a renderer) to know the frame size")
        key = (out.shape[1], out.shape[0])
        renderer = _shared.setdefault(key, Renderer(*key))
    return renderer.render(compiled, camera, sprites, out=out, **options)
