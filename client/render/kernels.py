"""Raycasting kernels: one ray per screen column, walls as vertical spans, floors per row.

Conventions shared by every kernel:

- The camera never pitches or rolls. Column c's ray is d = forward + k*left with
  k = (W/2 - c - 0.5) / focal, so the ray parameter t *is* perpendicular depth.
- A height h at depth t lands on screen row y = horizon - (h - eye) * focal / t; a span from
  y_top to y_bottom covers the rows whose centres lie in [y_top, y_bottom). `screen_row`
  rounds every span boundary the same way, so the front-to-back and painter's modes, which
  compute the same boundaries, fill exactly the same pixels.
- Interlacing draws only the rows whose parity is `phase` (phase < 0 draws every row).

Front to back (Build's portal walk): the ray walks from the camera's room to the nearest wall
of that room, draws the room's ceiling and floor up to it, draws the wall (or a portal's upper
and lower parts), narrows the column's open rows [top, bottom) and steps into the next room,
until the column is closed. Nothing is overdrawn and the cost follows what the column sees.

Painter's (the paper's reference): the ray collects its wall hits from the blockmap (grid DDA,
independent of the room walk), sorted by depth up to the first solid wall, and draws them and
the rooms between them unclipped from back to front. Everything behind the first solid wall is
covered by it and the rooms in front of it, so stopping there changes no pixel.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from worlds.compiled import _room_at

SHADE_LEVELS = 32
MIN_BRIGHTNESS = 0.2
BIG_ROW = 1 << 20
SQRT2 = 1.4142135623730951
WALK_EPSILON = 1e-7  # metres: walls this far behind the entry point still count (vertex hits)
U_EPSILON = 1e-9
U_MARGIN = 1e-6  # far wider than U_EPSILON plus a divide's rounding
NEAR_SPRITE = 0.05  # metres: sprite planes nearer than this are not drawn
COLUMN_MARGIN = 2  # columns: rounding never moves a plane's projected end this far
ROOM_SCAN_LIMIT = 24  # rooms with more walls find their exit wall through the blockmap
MIN_DEPTH = 1e-6  # metres: a wall the eye touches is drawn at this depth
MISSING_TEXEL = 150  # grey for a surface without a texture
TEXEL_BIAS = float(1 << 24)  # a multiple of every texture size, larger than any world
WINDOW = 2  # WallFlag.WINDOW

# The per-column, per-segment and per-span helpers are inlined into their callers (numba IR
# inlining): a call passes every array of the tables it takes by value, and those calls cost
# ~20% of a frame. Images are the same either way.
inlined = njit(cache=True, nogil=True, _nrt=False, error_model="numpy", inline="always")


@njit(cache=True, nogil=True, _nrt=False, error_model="numpy")
def screen_row(h, inv_t, eye, focal, horizon):
    """The first row whose centre lies below height h seen at depth 1/inv_t."""
    v = (h - eye) * focal * inv_t
    if v != v:  # h == eye at t == 0
        v = 0.0
    y = horizon - v - 0.5
    if y < -BIG_ROW:
        return -BIG_ROW
    if y > BIG_ROW:
        return BIG_ROW
    return math.ceil(y)


@njit(cache=True, nogil=True, _nrt=False, error_model="numpy")
def shade_index(light, distance, falloff_inv):
    """Room light dimmed linearly with distance (down to MIN_BRIGHTNESS), as a LUT row."""
    brightness = 1.0 - distance * falloff_inv
    if brightness < MIN_BRIGHTNESS:
        brightness = MIN_BRIGHTNESS
    index = int(light * brightness * (SHADE_LEVELS - 1) + 0.5)
    return min(max(index, 0), SHADE_LEVELS - 1)


@njit(cache=True, nogil=True, _nrt=False, error_model="numpy")
def mip_level(first, count, footprint):
    """The mip level (index into the levels table) nearest `footprint` level-0 texels/pixel."""
    level = 0
    while footprint >= SQRT2 and level < count - 1:
        footprint *= 0.5
        level += 1
    return first + level


@njit(cache=True, nogil=True, _nrt=False, error_model="numpy")
def first_row(y0, phase):
    if phase < 0 or (y0 & 1) == phase:
        return y0
    return y0 + 1


@njit(cache=True, nogil=True, _nrt=False, error_model="numpy")
def clipped(top, bottom, clip_top, clip_bottom):
    return max(top, clip_top), min(bottom, clip_bottom)


@inlined
def draw_wall_span(out, c, y0, y1, step, phase, tex, s, v_at_row0, dv, footprint, shade,
                   atlas, lut, tpm):  # fmt: skip
    """Rows y0..y1 of column c from texture `tex`: u = s metres, v = v_at_row0 + y*dv metres."""
    texels, level_offset, level_width, level_height, tex_first, tex_count = atlas
    y = first_row(y0, phase)
    if tex < 0:
        value = lut[shade, MISSING_TEXEL]
        while y < y1:
            out[c, y, 0] = value
            out[c, y, 1] = value
            out[c, y, 2] = value
            y += step
        return
    base = tex_first[tex]
    level = mip_level(base, tex_count[tex], footprint)
    w = level_width[level]
    h = level_height[level]
    offset = level_offset[level]
    scale_u = tpm * w / level_width[base]
    scale_v = tpm * h / level_height[base]
    column = math.floor(s * scale_u) & (w - 1)
    v = (v_at_row0 + y * dv) * scale_v
    dv_texels = dv * scale_v * step
    for yy in range(y, y1, step):
        texel = offset + (math.floor(v) & (h - 1)) * w + column
        out[c, yy, 0] = lut[shade, texels[texel, 0]]
        out[c, yy, 1] = lut[shade, texels[texel, 1]]
        out[c, yy, 2] = lut[shade, texels[texel, 2]]
        v += dv_texels


@njit(cache=True, nogil=True, _nrt=False, error_model="numpy")
def draw_video_span(out, c, y0, y1, step, phase, frame, s_fraction, v_at_row0, dv, shade,
                    video, grey, lut):  # fmt: skip
    """A 4-bit video frame stretched over a span: u = s_fraction of its width, v in frame
    heights; transparent value 0 is drawn (a window has no cut-out). Frames are stored
    column-major, so a span reads one contiguous frame column."""
    buffer, frame_offset, frame_width, frame_height = video
    w = frame_width[frame]
    h = frame_height[frame]
    column = frame_offset[frame] + min(max(int(s_fraction * w), 0), w - 1) * h
    for yy in range(first_row(y0, phase), y1, step):
        row = min(max(int((v_at_row0 + yy * dv) * h), 0), h - 1)
        value = lut[shade, grey[buffer[column + row]]]
        out[c, yy, 0] = value
        out[c, yy, 1] = value
        out[c, yy, 2] = value


@inlined
def draw_flat_span(out, c, y0, y1, step, phase, tex, plane_h, light, cam, dx, dy, row_distance,
                   atlas, lut, tpm, falloff_inv):  # fmt: skip
    """A floor or ceiling: row y lies at distance (eye - h) * row_distance[y], the frame's
    one divide per row. Rows are walked near to far, so the mip level only ever steps up."""
    texels, level_offset, level_width, level_height, tex_first, tex_count = atlas
    cx, cy, eye, _, _, _, _, focal, _ = cam
    height = eye - plane_h
    y = first_row(y0, phase)
    if y >= y1:
        return
    last = y + (y1 - 1 - y) // step * step
    if height > 0:  # a floor: nearest at the bottom
        y, last, step = last, y, -step
    if tex < 0:
        for yy in range(y, last + step, step):
            value = lut[shade_index(light, height * row_distance[yy], falloff_inv), MISSING_TEXEL]
            out[c, yy, 0] = value
            out[c, yy, 1] = value
            out[c, yy, 2] = value
        return
    base = tex_first[tex]
    top_level = base + tex_count[tex] - 1
    level = base
    threshold = SQRT2
    w = level_width[level]
    h = level_height[level]
    offset = level_offset[level]
    shift = 0
    footprint_scale = tpm / focal
    # Texel coordinates at level 0, biased positive so truncation floors them.
    u_camera = cx * tpm + TEXEL_BIAS
    v_camera = cy * tpm + TEXEL_BIAS
    du = dx * tpm
    dv = dy * tpm
    for yy in range(y, last + step, step):
        distance = height * row_distance[yy]
        footprint = distance * footprint_scale
        if footprint >= threshold and level < top_level:
            while footprint >= threshold and level < top_level:
                level += 1
                shift += 1
                threshold *= 2.0
            w = level_width[level]
            h = level_height[level]
            offset = level_offset[level]
        shade = shade_index(light, distance, falloff_inv)
        iu = (int(u_camera + distance * du) >> shift) & (w - 1)
        iv = (int(v_camera + distance * dv) >> shift) & (h - 1)
        texel = offset + iv * w + iu
        out[c, yy, 0] = lut[shade, texels[texel, 0]]
        out[c, yy, 1] = lut[shade, texels[texel, 1]]
        out[c, yy, 2] = lut[shade, texels[texel, 2]]


@inlined
def draw_sprite_span(out, c, y0, y1, step, phase, j, s_fraction, t, sprites, video, atlas,
                     grey, lut, cam, falloff_inv):  # fmt: skip
    """One column of sprite j's plane: a 4-bit frame (value 0 transparent when segmented) or
    an atlas image, stretched over the plane's width and height."""
    z_bottom, z_top, kind, ref, seg, light = sprites[4:10]
    buffer, frame_offset, frame_width, frame_height = video
    texels, level_offset, level_width, level_height, tex_first, tex_count = atlas
    _, _, eye, _, _, _, _, focal, horizon = cam
    shade = shade_index(light[j], t, falloff_inv)
    plane_height = z_top[j] - z_bottom[j]
    # v (fraction of the plane's height from its top) at row y: (z_top - z(y)) / height.
    dv = t / focal / plane_height
    v_at_row0 = (z_top[j] - eye + (0.5 - horizon) * t / focal) / plane_height
    r = ref[j]
    y = first_row(y0, phase)
    if kind[j] == 0:
        w = frame_width[r]
        h = frame_height[r]
        column = frame_offset[r] + min(max(int(s_fraction * w), 0), w - 1) * h
        v = (v_at_row0 + y * dv) * h
        dv_rows = dv * h * step
        transparent = seg[j] != 0
        for yy in range(y, y1, step):
            value = buffer[column + min(max(int(v), 0), h - 1)]
            v += dv_rows
            if value == 0 and transparent:
                continue
            shaded = lut[shade, grey[value]]
            out[c, yy, 0] = shaded
            out[c, yy, 1] = shaded
            out[c, yy, 2] = shaded
        return
    level = mip_level(tex_first[r], tex_count[r], level_height[tex_first[r]] * dv)
    w = level_width[level]
    h = level_height[level]
    base = level_offset[level] + min(max(int(s_fraction * w), 0), w - 1)
    v = (v_at_row0 + y * dv) * h
    dv_rows = dv * h * step
    for yy in range(y, y1, step):
        texel = base + min(max(int(v), 0), h - 1) * w
        v += dv_rows
        out[c, yy, 0] = lut[shade, texels[texel, 0]]
        out[c, yy, 1] = lut[shade, texels[texel, 1]]
        out[c, yy, 2] = lut[shade, texels[texel, 2]]


@inlined
def classify_hit(w, denom, u, room_guess, geo, video):
    """(near room, far room or -1 when the wall stops the ray, seen from the front, metres
    along the seen side) for a ray crossing wall w; `denom` < 0: the ray comes from the front
    (right-hand) side. A window wall whose video source has a frame stops the ray."""
    length, front, back, flags, source = geo[4], geo[5], geo[6], geo[7], geo[10]
    from_front = denom < 0.0
    if from_front:
        near, far, s = front[w], back[w], u * length[w]
    else:
        near, far, s = back[w], front[w], (1.0 - u) * length[w]
    if near < 0:
        near = room_guess
    if (flags[w] & WINDOW) != 0 and source[w] >= 0 and video[1][source[w]] >= 0:
        far = -1
    return near, far, from_front, s


@inlined
def record(c, n, w, t, s, near, far, from_front, seg):
    seg_wall, seg_t, seg_s, seg_near, seg_far, seg_front = (
        seg[0],
        seg[1],
        seg[2],
        seg[3],
        seg[4],
        seg[5],
    )
    seg_wall[c, n] = w
    seg_t[c, n] = t
    seg_s[c, n] = s
    seg_near[c, n] = near
    seg_far[c, n] = far
    seg_front[c, n] = from_front


@njit(cache=True, nogil=True, _nrt=False, error_model="numpy")
def move(c, source, target, seg):
    for array in (seg[0], seg[3], seg[4]):
        array[c, target] = array[c, source]
    seg[1][c, target] = seg[1][c, source]
    seg[2][c, target] = seg[2][c, source]
    seg[5][c, target] = seg[5][c, source]


@njit(cache=True, nogil=True, _nrt=False, error_model="numpy")
def escape(c, n, room, seg):
    """Close a trace that left the world (or ran out of room) with an endless segment."""
    if n == seg[1].shape[1]:
        n -= 1
    record(c, n, -1, np.inf, 0.0, room, -1, True, seg)
    return n + 1


@inlined
def exit_candidate(w, t_enter, best_t, cx, cy, dx, dy, geo):
    """(t, u, denom) where the ray meets wall w past t_enter and nearer than best_t; t is
    inf when it does not."""
    x0, y0, ex, ey = geo[0], geo[1], geo[2], geo[3]
    denom = dx * ey[w] - dy * ex[w]
    if denom == 0.0:
        return np.inf, 0.0, 0.0
    qx = x0[w] - cx
    qy = y0[w] - cy
    t = (qx * ey[w] - qy * ex[w]) / denom
    if t <= t_enter - WALK_EPSILON or t >= best_t:
        return np.inf, 0.0, 0.0
    u = (qx * dy - qy * dx) / denom
    if u < -U_EPSILON or u > 1.0 + U_EPSILON:
        return np.inf, 0.0, 0.0
    return t, u, denom


@inlined
def nearest_wall_of_room(room, t_enter, previous, cx, cy, dx, dy, geo):
    """The wall of `room` the ray leaves it through: (wall, t, u, denom); wall -1 if none."""
    room_start, room_walls = geo[11], geo[12]
    best_t = np.inf
    best_w = -1
    best_u = 0.0
    best_denom = 0.0
    for k in range(room_start[room], room_start[room + 1]):
        w = room_walls[k]
        if w == previous:
            continue
        t, u, denom = exit_candidate(w, t_enter, best_t, cx, cy, dx, dy, geo)
        if t < best_t:
            best_t, best_w, best_u, best_denom = t, w, u, denom
    return best_w, best_t, best_u, best_denom


@njit(cache=True, nogil=True, _nrt=False, error_model="numpy")
def dda_start(px, py, cx, cy, dx, dy, blockmap):
    """Grid DDA (Amanatides & Woo) over the blockmap for the ray (cx, cy) + t*(dx, dy) from
    its point (px, py): cell, cell steps, t at the next x and y cell edges, t per cell."""
    ox, oy, cell = blockmap[0], blockmap[1], blockmap[2]
    gx = int((px - ox) // cell)
    gy = int((py - oy) // cell)
    step_x = 1 if dx > 0 else -1
    step_y = 1 if dy > 0 else -1
    t_next_x = ((ox + (gx + (1 if dx > 0 else 0)) * cell) - cx) / dx if dx != 0 else np.inf
    t_next_y = ((oy + (gy + (1 if dy > 0 else 0)) * cell) - cy) / dy if dy != 0 else np.inf
    t_step_x = cell / abs(dx) if dx != 0 else np.inf
    t_step_y = cell / abs(dy) if dy != 0 else np.inf
    return gx, gy, step_x, step_y, t_next_x, t_next_y, t_step_x, t_step_y


@njit(cache=True, nogil=True, _nrt=False, error_model="numpy")
def dda_step(gx, gy, step_x, step_y, t_next_x, t_next_y, t_step_x, t_step_y):
    """The DDA's next cell: (gx, gy, t_next_x, t_next_y)."""
    if t_next_x < t_next_y:
        return gx + step_x, gy, t_next_x + t_step_x, t_next_y
    return gx, gy + step_y, t_next_x, t_next_y + t_step_y


@inlined
def cell_hits(c, cell_id, slot, cx, cy, dx, dy, geo, blockmap, cells):
    """The walls of blockmap cell `cell_id` that column c's ray line crosses, with their t, in
    the column's cache slot `slot`: tested once per column, though the walk comes back to a
    cell for each room it holds. Returns their count, or -1 when more than CELL_HITS."""
    keys, counts, hit_wall, hit_t = cells
    if keys[c, slot] == cell_id:
        return counts[c, slot]
    x0, y0, ex, ey = geo[0], geo[1], geo[2], geo[3]
    cell_start, cell_walls = blockmap[5], blockmap[6]
    n = 0
    for k in range(cell_start[cell_id], cell_start[cell_id + 1]):
        w = cell_walls[k]
        denom = dx * ey[w] - dy * ex[w]
        if denom == 0.0:
            continue
        qx = x0[w] - cx
        qy = y0[w] - cy
        along = qx * dy - qy * dx  # u * denom
        # Most walls of a cell miss the ray's line by far: rejected without a divide, with a
        # margin so that only the divide below decides the close calls.
        scaled = along if denom > 0.0 else -along
        size = abs(denom)
        if scaled < -U_MARGIN * size or scaled > (1.0 + U_MARGIN) * size:
            continue
        u = along / denom
        if u < -U_EPSILON or u > 1.0 + U_EPSILON:
            continue
        if n == hit_wall.shape[2]:
            n = -1
            break
        hit_wall[c, slot, n] = w
        hit_t[c, slot, n] = (qx * ey[w] - qy * ex[w]) / denom
        n += 1
    keys[c, slot] = cell_id
    counts[c, slot] = n
    return n


@inlined
def blockmap_next_wall(c, room, t_enter, previous, cx, cy, dx, dy, geo, blockmap, cells):
    """`nearest_wall_of_room` for a room with many walls: a grid DDA over the blockmap from
    where the ray enters the room tests only the room's walls in the cells the ray crosses.
    `cells` caches column c's hits per cell (reset it with `forget_cells` per column)."""
    front, back = geo[5], geo[6]
    x0, y0, ex, ey = geo[0], geo[1], geo[2], geo[3]
    nx, ny, cell_start, cell_walls = blockmap[3], blockmap[4], blockmap[5], blockmap[6]
    hit_wall, hit_t = cells[2], cells[3]
    # Start where the room scan's tolerance starts, so vertex hits just behind count too.
    t_start = t_enter - WALK_EPSILON
    gx, gy, step_x, step_y, t_next_x, t_next_y, t_step_x, t_step_y = dda_start(
        cx + t_start * dx, cy + t_start * dy, cx, cy, dx, dy, blockmap
    )
    best_t = np.inf
    best_w = -1
    while 0 <= gx < nx and 0 <= gy < ny:
        cell_id = gy * nx + gx
        slot = (gx & 1) | ((gy & 1) << 1)  # cells the DDA visits in a row never share a slot
        count = cell_hits(c, cell_id, slot, cx, cy, dx, dy, geo, blockmap, cells)
        for k in range(count):
            w = hit_wall[c, slot, k]
            t = hit_t[c, slot, k]
            if t <= t_enter - WALK_EPSILON or t >= best_t:
                continue
            if w == previous or (front[w] != room and back[w] != room):
                continue
            best_t, best_w = t, w
        if count < 0:  # too many to cache: test the cell's walls in place
            for k in range(cell_start[cell_id], cell_start[cell_id + 1]):
                w = cell_walls[k]
                if w == previous or (front[w] != room and back[w] != room):
                    continue
                t, _, _ = exit_candidate(w, t_enter, best_t, cx, cy, dx, dy, geo)
                if t < best_t:
                    best_t, best_w = t, w
        # Every wall the ray meets before leaving this cell is listed in a cell crossed so
        # far; a nearer one than the best found may still lie in a later cell otherwise. The
        # best carries over, so rounding at a cell's edge cannot lose it.
        if best_t <= min(t_next_x, t_next_y):
            break
        gx, gy, t_next_x, t_next_y = dda_step(gx, gy, step_x, step_y, t_next_x, t_next_y,
                                              t_step_x, t_step_y)  # fmt: skip
    if best_w < 0:
        return -1, np.inf, 0.0, 0.0
    # u and denom as `exit_candidate` computes them, for the wall found.
    denom = dx * ey[best_w] - dy * ex[best_w]
    u = ((x0[best_w] - cx) * dy - (y0[best_w] - cy) * dx) / denom
    return best_w, best_t, u, denom


@njit(cache=True, nogil=True, _nrt=False, error_model="numpy")
def forget_cells(c, cells):
    for slot in range(cells[0].shape[1]):
        cells[0][c, slot] = -1


@njit(cache=True, nogil=True, _nrt=False, error_model="numpy")
def blockmap_hits(c, start_room, cx, cy, dx, dy, geo, blockmap, video, seg):
    """Painter's trace: every wall the ray crosses, nearest first, up to the first solid one,
    from a grid DDA over the blockmap. Returns the number of segments written."""
    x0, y0, ex, ey = geo[0], geo[1], geo[2], geo[3]
    nx, ny, cell_start, cell_walls = blockmap[3], blockmap[4], blockmap[5], blockmap[6]
    seg_t, seg_far = seg[1], seg[4]
    capacity = seg_t.shape[1]
    n = 0
    gx, gy, step_x, step_y, t_next_x, t_next_y, t_step_x, t_step_y = dda_start(
        cx, cy, cx, cy, dx, dy, blockmap
    )
    t_cell_in = 0.0
    room = start_room
    while 0 <= gx < nx and 0 <= gy < ny and n < capacity:
        t_cell_out = min(t_next_x, t_next_y)
        batch = n
        cell_id = gy * nx + gx
        for k in range(cell_start[cell_id], cell_start[cell_id + 1]):
            w = cell_walls[k]
            denom = dx * ey[w] - dy * ex[w]
            if denom == 0.0 or n == capacity:
                continue
            qx = x0[w] - cx
            qy = y0[w] - cy
            t = (qx * ey[w] - qy * ex[w]) / denom
            u = (qx * dy - qy * dx) / denom
            # A wall in several cells counts in the cell where the ray meets it.
            if t < t_cell_in or t >= t_cell_out or t <= 0.0:
                continue
            if u < -U_EPSILON or u > 1.0 + U_EPSILON:
                continue
            near, far, from_front, s = classify_hit(w, denom, u, room, geo, video)
            i = n  # insertion into this cell's batch, kept sorted by t
            while i > batch and seg_t[c, i - 1] > t:
                move(c, i - 1, i, seg)
                i -= 1
            record(c, i, w, t, s, near, far, from_front, seg)
            n += 1
        for i in range(batch, n):
            if seg_far[c, i] < 0:
                return i + 1
        if n > 0:
            room = seg_far[c, n - 1]
        t_cell_in = t_cell_out
        gx, gy, t_next_x, t_next_y = dda_step(gx, gy, step_x, step_y, t_next_x, t_next_y,
                                              t_step_x, t_step_y)  # fmt: skip
    return escape(c, n, room, seg)


@inlined
def draw_segment(out, c, i, t_prev, clip_top, clip_bottom, step, phase, cam, dx, dy, geo,
                 rooms, atlas, video, grey, lut, row_distance, params, seg):  # fmt: skip
    """Draw segment i of column c (its room's ceiling and floor from t_prev to the wall, then
    the wall or the portal's upper and lower parts) inside [clip_top, clip_bottom).
    Returns the open rows [top, bottom) the segment leaves for what lies behind it."""
    _, _, eye, _, _, _, _, focal, horizon = cam
    floor_h, ceiling_h, floor_tex, ceiling_tex, light = rooms
    tex, offsets, flags, source, length = geo[8], geo[9], geo[7], geo[10], geo[4]
    tpm, falloff_inv = params[3], params[4]
    t = seg[1][c, i]
    w = seg[0][c, i]
    room = seg[3][c, i]
    far = seg[4][c, i]
    inv_t = 1.0 / t
    inv_prev = 1.0 / t_prev if t_prev > 0.0 else np.inf
    near_ceiling = screen_row(ceiling_h[room], inv_t, eye, focal, horizon)
    near_floor = screen_row(floor_h[room], inv_t, eye, focal, horizon)
    top, bottom = clipped(screen_row(ceiling_h[room], inv_prev, eye, focal, horizon),
                          near_ceiling, clip_top, clip_bottom)  # fmt: skip
    draw_flat_span(out, c, top, bottom, step, phase, ceiling_tex[room], ceiling_h[room],
                   light[room], cam, dx, dy, row_distance, atlas, lut, tpm,
                   falloff_inv)  # fmt: skip
    top, bottom = clipped(near_floor, screen_row(floor_h[room], inv_prev, eye, focal, horizon),
                          clip_top, clip_bottom)  # fmt: skip
    draw_flat_span(out, c, top, bottom, step, phase, floor_tex[room], floor_h[room],
                   light[room], cam, dx, dy, row_distance, atlas, lut, tpm,
                   falloff_inv)  # fmt: skip
    if w < 0:
        return clip_top, clip_bottom
    side = 0 if seg[5][c, i] else 3
    shade = shade_index(light[room], t, falloff_inv)
    footprint = t / focal * tpm
    dv = t / focal  # metres of wall per row
    # v: metres below the near room's ceiling at row 0's centre, plus the side's offset.
    v_at_row0 = ceiling_h[room] - eye + (0.5 - horizon) * dv
    s = seg[2][c, i] + offsets[w, 0 if side == 0 else 2]
    y_offset = offsets[w, 1 if side == 0 else 3]
    if far < 0:
        top, bottom = clipped(near_ceiling, near_floor, clip_top, clip_bottom)
        frame = source[w] if (flags[w] & WINDOW) != 0 and source[w] >= 0 else -1
        if frame >= 0 and video[1][frame] >= 0:
            span = ceiling_h[room] - floor_h[room]
            draw_video_span(out, c, top, bottom, step, phase, frame, seg[2][c, i] / length[w],
                            v_at_row0 / span, dv / span, shade, video, grey, lut)  # fmt: skip
        else:
            draw_wall_span(out, c, top, bottom, step, phase, tex[w, side + 1], s,
                           v_at_row0 + y_offset, dv, footprint, shade, atlas, lut, tpm)  # fmt: skip
        return clip_bottom, clip_bottom
    far_ceiling = screen_row(ceiling_h[far], inv_t, eye, focal, horizon)
    far_floor = screen_row(floor_h[far], inv_t, eye, focal, horizon)
    if far_ceiling > near_ceiling:
        top, bottom = clipped(near_ceiling, far_ceiling, clip_top, clip_bottom)
        draw_wall_span(out, c, top, bottom, step, phase, tex[w, side], s, v_at_row0 + y_offset,
                       dv, footprint, shade, atlas, lut, tpm)  # fmt: skip
    if far_floor < near_floor:
        top, bottom = clipped(far_floor, near_floor, clip_top, clip_bottom)
        draw_wall_span(out, c, top, bottom, step, phase, tex[w, side + 2], s,
                       v_at_row0 + y_offset, dv, footprint, shade, atlas, lut, tpm)  # fmt: skip
    return clipped(max(near_ceiling, far_ceiling), min(near_floor, far_floor), clip_top,
                   clip_bottom)  # fmt: skip


@inlined
def walk_column(c, start_room, cam, dx, dy, geo, blockmap, rooms, atlas, video, grey, lut,
                row_distance, params, seg, clips, cells, out_height, step, phase,
                out):  # fmt: skip
    """Front to back: walk rooms from the camera's, drawing each segment inside the rows its
    nearer portals left open, until the column is closed. Returns the segment count."""
    cx, cy = cam[0], cam[1]
    room_start = geo[11]
    clip_top, clip_bottom = clips
    capacity = seg[1].shape[1]
    room = start_room
    t_enter = 0.0
    previous = -1
    top, bottom = 0, out_height
    n = 0
    forget_cells(c, cells)
    while True:
        if room_start[room + 1] - room_start[room] > ROOM_SCAN_LIMIT:
            w, t, u, denom = blockmap_next_wall(c, room, t_enter, previous, cx, cy, dx, dy, geo,
                                                blockmap, cells)  # fmt: skip
        else:
            w, t, u, denom = nearest_wall_of_room(room, t_enter, previous, cx, cy, dx, dy, geo)
        if w < 0 or n == capacity - 1:
            n = escape(c, n, room, seg)
        else:
            _, far, from_front, s = classify_hit(w, denom, u, room, geo, video)
            record(c, n, w, max(t, MIN_DEPTH), s, room, far, from_front, seg)
            n += 1
        i = n - 1
        t_prev = seg[1][c, i - 1] if i > 0 else 0.0
        top, bottom = draw_segment(out, c, i, t_prev, top, bottom, step, phase, cam, dx, dy,
                                   geo, rooms, atlas, video, grey, lut, row_distance, params,
                                   seg)  # fmt: skip
        clip_top[c, i] = top
        clip_bottom[c, i] = bottom
        if top >= bottom or seg[0][c, i] < 0 or seg[4][c, i] < 0:
            return n
        previous, t_enter, room = w, t, seg[4][c, i]


@njit(cache=True, nogil=True, error_model="numpy")
def pack_sprites(rows, cam_x, cam_y, default_row, world, light, floats, ints):
    """The sprite table from one row per sprite (x, y, yaw, width, z_bottom, height, frame
    row, exhibit texture or -1, segmented): plane ends as `Sprite.edge_points` puts them, the
    light of the room at the plane's centre, and what it shows: an exhibit's texture, its
    frame from the front, else the default bitmap (cut out)."""
    x0, y0, x1, y1, front, back, ox, oy, cell, nx, ny, cell_start, cell_walls = world
    for j in range(rows.shape[0]):
        x, y, yaw, width, z_bottom, height, ref, texture, segmented = rows[j]
        normal_x, normal_y = math.cos(yaw), math.sin(yaw)
        half = width / 2
        floats[0, j] = x + half * normal_y
        floats[1, j] = y - half * normal_x
        floats[2, j] = x - half * normal_y
        floats[3, j] = y + half * normal_x
        floats[4, j] = z_bottom
        floats[5, j] = z_bottom + height
        room = _room_at(x, y, x0, y0, x1, y1, front, back, ox, oy, cell, nx, ny, cell_start,
                        cell_walls)  # fmt: skip
        floats[6, j] = light[room] if room >= 0 else 1.0
        facing = normal_x * (cam_x - x) + normal_y * (cam_y - y) > 0
        if texture >= 0:
            ints[0, j], ints[1, j], ints[2, j] = 1, int(texture), 0
        elif facing and int(ref) != default_row:
            ints[0, j], ints[1, j], ints[2, j] = 0, int(ref), int(segmented)
        else:
            ints[0, j], ints[1, j], ints[2, j] = 0, default_row, 1


@njit(cache=True, nogil=True, _nrt=False, error_model="numpy")
def sprite_columns(sprites, cam, width):
    """Per sprite, the screen columns its plane may cover (a margin wide each side, all of
    them when an end is near or behind the eye), so that a column tests only those planes."""
    ax, ay, bx, by = sprites[:4]
    first, last = sprites[10:12]
    cx, cy, _, fx, fy, lx, ly, focal, _ = cam
    for j in range(ax.shape[0]):
        za = (ax[j] - cx) * fx + (ay[j] - cy) * fy
        zb = (bx[j] - cx) * fx + (by[j] - cy) * fy
        first[j], last[j] = 0, width - 1
        if za > NEAR_SPRITE and zb > NEAR_SPRITE:
            # Column c's ray has k = (width/2 - c - 0.5) / focal lateral metres per metre.
            ka = ((ax[j] - cx) * lx + (ay[j] - cy) * ly) / za
            kb = ((bx[j] - cx) * lx + (by[j] - cy) * ly) / zb
            lo = width * 0.5 - 0.5 - focal * max(ka, kb)
            hi = width * 0.5 - 0.5 - focal * min(ka, kb)
            first[j] = max(math.floor(max(lo, -1.0)) - COLUMN_MARGIN, 0)
            last[j] = min(math.ceil(min(hi, width)) + COLUMN_MARGIN, width - 1)


@inlined
def collect_sprites(c, cx, cy, dx, dy, t_limit, sprites, hits):
    """Sprites whose plane column c's ray meets nearer than t_limit, farthest first: returns
    their count."""
    ax, ay, bx, by = sprites[:4]
    first, last = sprites[10:12]
    hit_id, hit_t, hit_s = hits
    m = 0
    for j in range(ax.shape[0]):
        if c < first[j] or c > last[j]:
            continue
        ex = bx[j] - ax[j]
        ey = by[j] - ay[j]
        denom = dx * ey - dy * ex
        if denom == 0.0:
            continue
        qx = ax[j] - cx
        qy = ay[j] - cy
        t = (qx * ey - qy * ex) / denom
        if t <= NEAR_SPRITE or t > t_limit:
            continue
        u = (qx * dy - qy * dx) / denom
        if u < 0.0 or u >= 1.0:
            continue
        i = m
        while i > 0 and hit_t[c, i - 1] < t:
            hit_id[c, i] = hit_id[c, i - 1]
            hit_t[c, i] = hit_t[c, i - 1]
            hit_s[c, i] = hit_s[c, i - 1]
            i -= 1
        hit_id[c, i] = j
        hit_t[c, i] = t
        hit_s[c, i] = u
        m += 1
    return m


@inlined
def draw_sprite(out, c, p, clip_top, clip_bottom, step, phase, cam, sprites, hits, video,
                atlas, grey, lut, falloff_inv):  # fmt: skip
    _, _, eye, _, _, _, _, focal, horizon = cam
    j = hits[0][c, p]
    t = hits[1][c, p]
    inv_t = 1.0 / t
    top, bottom = clipped(screen_row(sprites[5][j], inv_t, eye, focal, horizon),
                          screen_row(sprites[4][j], inv_t, eye, focal, horizon), clip_top,
                          clip_bottom)  # fmt: skip
    if top < bottom:  # most planes in a busy room are hidden by walls: skip their set-up
        draw_sprite_span(out, c, top, bottom, step, phase, j, hits[2][c, p], t, sprites, video,
                         atlas, grey, lut, cam, falloff_inv)  # fmt: skip


@inlined
def eye_depth(c, n, eye, rooms, seg):
    """Depth of the first wall part the horizontal ray at eye height meets."""
    floor_h, ceiling_h = rooms[0], rooms[1]
    for i in range(n):
        far = seg[4][c, i]
        if seg[0][c, i] < 0 or far < 0:
            return seg[1][c, i]
        near = seg[3][c, i]
        if not max(floor_h[near], floor_h[far]) < eye < min(ceiling_h[near], ceiling_h[far]):
            return seg[1][c, i]
    return seg[1][c, n - 1]


@njit(cache=True, nogil=True, _nrt=False, error_model="numpy")
def render_column(c, out, depth, cam, geo, blockmap, rooms, atlas, video, sprites, grey, lut,
                  row_distance, params, seg, clips, cells, hits):  # fmt: skip
    cx, cy, eye, fx, fy, lx, ly, focal, _ = cam
    start_room, painter, phase, _, falloff_inv = params
    out_height = out.shape[1]
    step = 1 if phase < 0 else 2
    k = (out.shape[0] * 0.5 - (c + 0.5)) / focal
    dx = fx + k * lx
    dy = fy + k * ly
    if start_room < 0:
        for y in range(first_row(0, phase), out_height, step):
            out[c, y, 0] = out[c, y, 1] = out[c, y, 2] = 0
        depth[c] = np.inf
        return
    if painter:
        m = collect_sprites(c, cx, cy, dx, dy, np.inf, sprites, hits)
        n = blockmap_hits(c, start_room, cx, cy, dx, dy, geo, blockmap, video, seg)
        paint_column(c, n, m, out, cam, dx, dy, geo, rooms, atlas, video, sprites, grey, lut,
                     row_distance, params, seg, hits, step, phase)  # fmt: skip
    else:
        n = walk_column(c, start_room, cam, dx, dy, geo, blockmap, rooms, atlas, video, grey, lut,
                        row_distance, params, seg, clips, cells, out_height, step, phase,
                        out)  # fmt: skip
        clip_top, clip_bottom = clips
        # Planes behind the wall that closes the column would draw nothing.
        closed = clip_top[c, n - 1] >= clip_bottom[c, n - 1]
        m = collect_sprites(c, cx, cy, dx, dy, seg[1][c, n - 1] if closed else np.inf, sprites,
                            hits)  # fmt: skip
        for p in range(m):
            t = hits[1][c, p]
            top, bottom = 0, out_height
            for i in range(n - 1, -1, -1):
                if seg[1][c, i] < t:
                    top, bottom = clip_top[c, i], clip_bottom[c, i]
                    break
            if top < bottom:
                draw_sprite(out, c, p, top, bottom, step, phase, cam, sprites, hits, video,
                            atlas, grey, lut, falloff_inv)  # fmt: skip
    depth[c] = eye_depth(c, n, eye, rooms, seg)


@njit(cache=True, nogil=True, _nrt=False, error_model="numpy")
def paint_column(c, n, m, out, cam, dx, dy, geo, rooms, atlas, video, sprites, grey, lut,
                 row_distance, params, seg, hits, step, phase):  # fmt: skip
    """Back to front, unclipped: segments farthest first, each followed by the sprites that
    stand in its room segment."""
    out_height = out.shape[1]
    falloff_inv = params[4]
    p = 0
    while p < m and hits[1][c, p] > seg[1][c, n - 1]:
        p += 1  # behind the wall that ends the trace
    for i in range(n - 1, -1, -1):
        t_prev = seg[1][c, i - 1] if i > 0 else 0.0
        draw_segment(out, c, i, t_prev, 0, out_height, step, phase, cam, dx, dy, geo, rooms,
                     atlas, video, grey, lut, row_distance, params, seg)  # fmt: skip
        while p < m and hits[1][c, p] > t_prev:
            draw_sprite(out, c, p, 0, out_height, step, phase, cam, sprites, hits, video, atlas,
                        grey, lut, falloff_inv)  # fmt: skip
            p += 1


@njit(cache=True, nogil=True, _nrt=False, error_model="numpy")
def fill_row_distances(row_distance, focal, horizon):
    """Per row, the distance at which a plane 1 m below the eye shows on that row: the
    frame's only divide per row."""
    for y in range(row_distance.shape[0]):
        offset = y + 0.5 - horizon
        row_distance[y] = focal / offset if offset != 0.0 else 0.0


@njit(cache=True, nogil=True, _nrt=False, error_model="numpy")
def render_frame(out, depth, cam, geo, blockmap, rooms, atlas, video, sprites, grey, lut,
                 row_distance, params, seg, clips, cells, hits):  # fmt: skip
    """Every column on the calling thread."""
    fill_row_distances(row_distance, cam[7], cam[8])
    sprite_columns(sprites, cam, out.shape[0])
    for c in range(out.shape[0]):
        render_column(c, out, depth, cam, geo, blockmap, rooms, atlas, video, sprites, grey,
                      lut, row_distance, params, seg, clips, cells, hits)  # fmt: skip


@njit(cache=True, nogil=True, parallel=True, _nrt=False, error_model="numpy")
def render_frame_parallel(out, depth, cam, geo, blockmap, rooms, atlas, video, sprites, grey,
                          lut, row_distance, params, seg, clips, cells, hits):  # fmt: skip
    """Columns spread over numba's threads; each column owns its scratch rows."""
    fill_row_distances(row_distance, cam[7], cam[8])
    sprite_columns(sprites, cam, out.shape[0])
    for c in prange(out.shape[0]):
        render_column(c, out, depth, cam, geo, blockmap, rooms, atlas, video, sprites, grey,
                      lut, row_distance, params, seg, clips, cells, hits)  # fmt: skip
