"""The editor-grade validator: every way a world can be broken, found with ids and places.

The checks follow Ultimate Doom Builder's Map Analysis, SLADE's map checks and EDuke32's
corruption check, plus our own (channels, federation links, coordinate range).

Tolerances, in metres:

- EPSILON (1e-6 m) decides "the same point" and "on the wall". The builder snaps to the same
  grid, float64 rounding within SAFE_COORDINATE is below 1e-11 m, and no author means a
  micrometre. Topological decisions (do two walls cross?) use exact orientation predicates
  (`worlds.predicates`), so no tolerance can flip them.
- SAFE_COORDINATE (32768 m): the renderer works in float32, whose spacing at 32768 is
  2^15 * 2^-23 m = 3.9 mm; beyond that texture seams and collision start to shimmer.
- MIN_WALL_LENGTH (1 mm): shorter walls are glitches (glBSP drops them) and make the renderer's
  per-wall texture coordinates degenerate.

Broad-phase geometry runs over the blockmap of `worlds.compiled` in numba kernels, so a
100k-wall world validates in about half a second (benchmarks/validate.py).

Codes (stable; messages may change). Errors: coordinate-range, value-not-finite,
wall-vertex-missing, wall-no-front, wall-room-missing, portal-self, wall-too-short,
vertex-duplicate, vertex-on-wall, wall-crossing, wall-overlap, room-unclosed,
room-too-few-walls, room-zero-area, room-inside-out, room-hole-outside, room-overlap,
room-height, channel-missing, channel-invalid, link-without-url, link-bad-url,
thing-outside, thing-in-wall, cylinder-shape. Warnings: vertex-unused, window-without-source,
thing-without-media, texture-unknown, texture-unused, texture-missing, portal-closed,
room-fraction, and
(from `texture_file_findings`, which needs the world's place on disk) texture-file-missing.
"""

from __future__ import annotations

import enum
import functools
import socket
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
from numba import njit

from worlds.compiled import Blockmap, build_blockmap, compile_world
from worlds.errors import WorldError
from worlds.model import (
    MAX_CYLINDER_FACETS,
    NO_INDEX,
    SIDE_TEXTURES,
    Channel,
    ThingKind,
    WallFlag,
    World,
)
from worlds.predicates import UNCERTAIN, orient_filtered, segments_cross

EPSILON = 1e-6
SAFE_COORDINATE = 32768.0
MIN_WALL_LENGTH = 1e-3
MIN_ROOM_AREA = 1e-6  # m^2: a room smaller than a square millimetre encloses nothing
SPAWN_RADIUS = 0.2  # a person standing on a spawn point
EXHIBIT_CLEARANCE = 1e-3  # an exhibit plane closer to a wall than this is inside it
# How far inside a room its containment probe sits, off the middle of its longest wall.
PROBE_OFFSET = 1e-4


_CROSS, _OVERLAP = 1, 3  # pair kinds; 2 is UNCERTAIN, from the orientation filter


class Severity(enum.Enum):
    ERROR = "error"
    WARNING = "warning"


@dataclass(frozen=True)
class Finding:
    """One problem: a stable `code`, a message naming elements by id and room name, the ids
    of every element involved and where it is."""

    code: str
    severity: Severity
    message: str
    walls: tuple[int, ...] = ()
    rooms: tuple[int, ...] = ()
    vertices: tuple[int, ...] = ()
    things: tuple[int, ...] = ()
    location: tuple[float, float] | None = None


def validate(world: World) -> list[Finding]:
    """Every finding for `world`, errors first."""
    context = _Context.of(world)
    findings: list[Finding] = []
    for check in _CHECKS:
        findings += check(context)
    return sorted(findings, key=lambda f: f.severity != Severity.ERROR)


def has_errors(findings: Iterable[Finding]) -> bool:
    return any(f.severity == Severity.ERROR for f in findings)


# Errors after which the numbers themselves are unusable: compiling, meshing or drawing such a
# world fails inside numpy or GEOS, so those steps refuse it up front. Other errors (a room
# left open, a bad channel) still draw, which is what an author fixing them needs.
UNUSABLE = frozenset({"coordinate-range", "value-not-finite", "wall-vertex-missing",
                      "wall-no-front", "wall-room-missing", "room-height",
                      "cylinder-shape"})  # fmt: skip


def unusable_findings(world: World, codes: frozenset[str] = UNUSABLE) -> list[Finding]:
    return [f for f in validate(world) if f.code in codes]


def require_usable(world: World, where: str, codes: frozenset[str] = UNUSABLE) -> None:
    """Raise WorldError naming the first finding whose code is in `codes`, if there is one;
    a step that needs more than drawing does (see worlds.export) passes a larger set."""
    broken = unusable_findings(world, codes)
    if broken:
        raise WorldError(where, f"is damaged: {broken[0].message}",
                         "cuvr-world validate lists every problem")  # fmt: skip


# --- shared state -----------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Context:
    """The world plus the masks and indexes the checks share."""

    world: World
    xy: np.ndarray  # (vertices, 2) float64
    vertex_ok: np.ndarray  # finite and within SAFE_COORDINATE
    x0: np.ndarray
    y0: np.ndarray
    x1: np.ndarray
    y1: np.ndarray
    length: np.ndarray
    measurable: np.ndarray  # walls between real vertices within the safe range
    geometric: np.ndarray  # measurable walls of non-zero length
    sound: np.ndarray  # geometric walls whose room references are valid too
    blockmap: Blockmap  # over geometric walls, indexing into `geometric_ids`
    geometric_ids: np.ndarray

    @staticmethod
    def of(world: World) -> _Context:
        vertices, walls = world.vertices, world.walls
        xy = np.column_stack([vertices["x"], vertices["y"]]).astype(np.float64)
        vertex_ok = np.isfinite(xy).all(axis=1) & (np.abs(xy) <= SAFE_COORDINATE).all(axis=1)
        ids_ok = _in_range(walls["v0"], len(xy)) & _in_range(walls["v1"], len(xy))
        v0 = np.where(ids_ok, walls["v0"], 0)
        v1 = np.where(ids_ok, walls["v1"], 0)
        # A padding row at the end keeps indexing safe when there are no vertices at all.
        xy_safe = np.vstack([np.where(vertex_ok[:, None], xy, 0.0), np.zeros((1, 2))])
        ok_safe = np.append(vertex_ok, False)
        x0, y0 = xy_safe[v0, 0].copy(), xy_safe[v0, 1].copy()
        x1, y1 = xy_safe[v1, 0].copy(), xy_safe[v1, 1].copy()
        length = np.hypot(x1 - x0, y1 - y0)
        measurable = ids_ok & ok_safe[v0] & ok_safe[v1]
        geometric = measurable & (length >= EPSILON)
        rooms = len(world.rooms)
        front, back = walls["front"], walls["back"]
        sound = (
            geometric
            & _in_range(front, rooms)
            & (_in_range(back, rooms) | (back == NO_INDEX))
            & (back != front)
        )
        geometric_ids = np.flatnonzero(geometric)
        g = geometric_ids
        blockmap = build_blockmap(x0[g], y0[g], x1[g], y1[g])
        return _Context(
            world, xy, vertex_ok, x0, y0, x1, y1, length, measurable, geometric, sound,
            blockmap, g,
        )  # fmt: skip

    @functools.cached_property
    def room_wall(self) -> np.ndarray:
        """One measurable wall of each room, to point at (NO_INDEX for a room without)."""
        walls, rooms = self.world.walls, len(self.world.rooms)
        chosen = np.full(rooms, NO_INDEX, np.int64)
        for side in ("back", "front"):  # front walls, assigned last, win
            ids = np.flatnonzero(self.measurable & _in_range(walls[side], rooms))
            chosen[walls[side][ids]] = ids
        return chosen

    def room_place(self, room: int) -> tuple[float, float] | None:
        wall = int(self.room_wall[room])
        return _wall_middle(self, wall) if wall != NO_INDEX else None

    def blockmap_args(self) -> tuple:
        b = self.blockmap
        return (b.origin_x, b.origin_y, b.cell, b.nx, b.ny, b.cell_start, b.cell_walls)

    def geometric_columns(self) -> tuple[np.ndarray, ...]:
        g = self.geometric_ids
        return self.x0[g], self.y0[g], self.x1[g], self.y1[g]


def _in_range(index: np.ndarray, count: int) -> np.ndarray:
    return (index >= 0) & (index < count)


# --- naming -----------------------------------------------------------------------------


def _point(x: float, y: float) -> str:
    return f"({x:.2f}, {y:.2f})"


def _room(world: World, room: int) -> str:
    if 0 <= room < len(world.rooms):
        return f'room {room} "{world.room_names[room]}"'
    return f"room {room} (no such room)"


def _rooms_of_walls(world: World, walls: Sequence[int]) -> str:
    """'(room "hall")' or '(rooms "hall", "porch")': the rooms the walls bound."""
    rooms = []
    for w in walls:
        for side in ("front", "back"):
            r = int(world.walls[side][w])
            if 0 <= r < len(world.rooms) and r not in rooms:
                rooms.append(r)
    if not rooms:
        return "(no room)"
    names = ", ".join(f'"{world.room_names[r]}"' for r in rooms)
    return f"(room {names})" if len(rooms) == 1 else f"(rooms {names})"


def _walls(world: World, walls: Sequence[int]) -> str:
    ids = [str(w) for w in walls]
    listed = ids[0] if len(ids) == 1 else ", ".join(ids[:-1]) + " and " + ids[-1]
    return f"wall{'s' if len(ids) > 1 else ''} {listed} {_rooms_of_walls(world, walls)}"


def _error(code: str, message: str, **ids) -> Finding:
    return Finding(code, Severity.ERROR, message, **ids)


def _warning(code: str, message: str, **ids) -> Finding:
    return Finding(code, Severity.WARNING, message, **ids)


def _wall_middle(c: _Context, w: int) -> tuple[float, float]:
    return (float(c.x0[w] + c.x1[w]) / 2, float(c.y0[w] + c.y1[w]) / 2)


def _at_wall(c: _Context, w: int, severity: Severity, code: str, text: str) -> Finding:
    """A finding about one wall, placed at its middle."""
    where = _wall_middle(c, w)
    message = f"{_walls(c.world, [w])} at {_point(*where)} {text}"
    return Finding(code, severity, message, walls=(w,), location=where)


# --- references and ranges --------------------------------------------------------------


def _check_coordinates(c: _Context) -> list[Finding]:
    findings = []
    for v in np.flatnonzero(~c.vertex_ok):
        x, y = c.xy[v]
        findings.append(_error(
            "coordinate-range",
            f"vertex {v} at ({x:g}, {y:g}) is beyond the safe range |x|, |y| <= "
            f"{SAFE_COORDINATE:g} m (move the world towards the origin)",
            vertices=(int(v),),
        ))  # fmt: skip
    things = c.world.things
    txy = np.column_stack([things["x"], things["y"]])
    bad = ~(np.isfinite(txy).all(axis=1) & (np.abs(txy) <= SAFE_COORDINATE).all(axis=1))
    for t in np.flatnonzero(bad):
        findings.append(_error(
            "coordinate-range",
            f"thing {t} at ({txy[t, 0]:g}, {txy[t, 1]:g}) is beyond the safe range "
            f"|x|, |y| <= {SAFE_COORDINATE:g} m",
            things=(int(t),),
        ))  # fmt: skip
    return findings


# Numbers checked elsewhere: positions (coordinate-range) and heights (room-height).
_FLOAT_COLUMNS = (
    ("walls", "wall", ("front_xoff", "front_yoff", "back_xoff", "back_yoff")),
    ("rooms", "room", ("light", "absorption")),
    ("things", "thing", ("z", "angle", "width", "height", "radius", "speed")),
)


def _check_finite(c: _Context) -> list[Finding]:
    """NaN or infinite offsets, lights or thing sizes poison every sum they enter."""
    findings = []
    for table, kind, columns in _FLOAT_COLUMNS:
        rows = getattr(c.world, table)
        for column in columns:
            for i in np.flatnonzero(~np.isfinite(rows[column])):
                findings.append(_error(
                    "value-not-finite",
                    f"{kind} {i} has {column} = {rows[column][i]} (give it a finite number)",
                    **{f"{kind}s": (int(i),)},
                ))  # fmt: skip
    return findings


def _check_wall_references(c: _Context) -> list[Finding]:
    world, walls = c.world, c.world.walls
    rooms, vertices = len(world.rooms), len(world.vertices)
    v0, v1, front, back = (walls[k] for k in ("v0", "v1", "front", "back"))
    findings = []
    for w in np.flatnonzero(~(_in_range(v0, vertices) & _in_range(v1, vertices))):
        findings.append(_error(
            "wall-vertex-missing",
            f"wall {w} runs from vertex {v0[w]} to vertex {v1[w]}, but the world has "
            f"{vertices} vertices",
            walls=(int(w),),
        ))  # fmt: skip
    for w in np.flatnonzero(front == NO_INDEX):
        has_back = back[w] != NO_INDEX
        problem = f"has a back side (room {back[w]}) but no front" if has_back else (
            "belongs to no room")  # fmt: skip
        findings.append(_error(
            "wall-no-front",
            f"wall {w} {problem}: every wall needs a front room (swap v0 and v1 to turn the "
            "back into the front)",
            walls=(int(w),), rooms=(int(back[w]),) if has_back else (),
        ))  # fmt: skip
    for side, room in (("front", front), ("back", back)):
        for w in np.flatnonzero((room != NO_INDEX) & ~_in_range(room, rooms)):
            findings.append(_error(
                "wall-room-missing",
                f"wall {w}'s {side} side refers to room {room[w]}, but the world has {rooms} "
                "rooms",
                walls=(int(w),), rooms=(int(room[w]),),
            ))  # fmt: skip
    for w in np.flatnonzero((front != NO_INDEX) & (back == front)):
        findings.append(_error(
            "portal-self",
            f"wall {w} is a portal from {_room(world, front[w])} into itself (set its back to "
            "the neighbouring room, or to -1 for a solid wall)",
            walls=(int(w),), rooms=(int(front[w]),), location=_wall_middle(c, w),
        ))  # fmt: skip
    return findings


def _check_short_walls(c: _Context) -> list[Finding]:
    walls = c.world.walls
    findings = []
    for w in np.flatnonzero(c.measurable & (c.length < MIN_WALL_LENGTH)):
        w = int(w)
        size = "has zero length" if c.length[w] == 0 else f"is only {c.length[w] * 1e3:.3g} mm long"
        findings.append(_error(
            "wall-too-short",
            f"{_walls(c.world, [w])} at {_point(c.x0[w], c.y0[w])} {size} (shorter than "
            f"{MIN_WALL_LENGTH * 1e3:g} mm; merge its vertices)",
            walls=(w,), vertices=(int(walls["v0"][w]), int(walls["v1"][w])),
            location=(float(c.x0[w]), float(c.y0[w])),
        ))  # fmt: skip
    return findings


def _check_heights(c: _Context) -> list[Finding]:
    rooms = c.world.rooms
    floor, ceiling = rooms["floor"].astype(float), rooms["ceiling"].astype(float)
    bad = ~(np.isfinite(floor) & np.isfinite(ceiling) & (floor < ceiling))
    return [
        _error(
            "room-height",
            f"{_room(c.world, r)} has its floor at {floor[r]:g} m, not below its ceiling at "
            f"{ceiling[r]:g} m",
            rooms=(int(r),),
            location=c.room_place(r),
        )
        for r in np.flatnonzero(bad)
    ]


FRACTIONS = {"light": "0 is dark, 1 full light",
             "absorption": "0 lets all sound through a wall, 1 blocks it all"}  # fmt: skip


def _check_fractions(c: _Context) -> list[Finding]:
    """Light and absorption are fractions. The renderer and the mixer keep their results in
    range whatever the value, so one outside is a slip that draws or sounds wrong, not damage."""
    rooms = c.world.rooms
    return [
        _warning(
            "room-fraction",
            f"{_room(c.world, r)} has {column} {rooms[column][r]:g}, outside 0..1 ({meaning})",
            rooms=(int(r),),
            location=c.room_place(r),
        )
        for column, meaning in FRACTIONS.items()
        for r in np.flatnonzero((rooms[column] < 0) | (rooms[column] > 1))
    ]


def _check_channels(c: _Context) -> list[Finding]:
    world = c.world
    channel = world.rooms["channel"]
    findings = []
    for r in np.flatnonzero(~_in_range(channel, len(world.channels))):
        findings.append(_error(
            "channel-missing",
            f"{_room(world, r)} has no channel (index {channel[r]}; the world has "
            f"{len(world.channels)}): give it a multicast group and port",
            rooms=(int(r),), location=c.room_place(r),
        ))  # fmt: skip
    by_channel = np.argsort(channel, kind="stable")
    bounds = np.searchsorted(channel[by_channel], np.arange(len(world.channels) + 1))
    for index, chan in enumerate(world.channels):
        problem = _channel_problem(chan)
        users = tuple(int(r) for r in by_channel[bounds[index] : bounds[index + 1]])
        if users and problem:
            named = ", ".join(_room(world, r) for r in users)
            findings.append(_error(
                "channel-invalid",
                f"channel {index} ({chan.group} port {chan.port}) used by {named}: {problem}",
                rooms=users, location=c.room_place(users[0]),
            ))  # fmt: skip
    return findings


def _channel_problem(channel: Channel) -> str:
    # inet_pton takes strict dotted quads only, like ipaddress, at a tenth of its cost.
    try:
        first_octet = socket.inet_pton(socket.AF_INET, channel.group)[0]
    except (OSError, TypeError):
        return f"{channel.group!r} is not an IPv4 address"
    if not 224 <= first_octet <= 239:
        return f"{channel.group} is not a multicast group (use 239.255.0.0/16)"
    if not (1024 <= channel.port <= 65530 and channel.port % 2 == 0):
        return "the port must be even and within 1024..65530 (RTP uses port pairs)"
    return ""


def _check_wall_media(c: _Context) -> list[Finding]:
    world, walls = c.world, c.world.walls
    flags, link, source = walls["flags"], walls["link"], walls["source"]
    findings = []
    for w in np.flatnonzero(flags & WallFlag.LINK):
        w = int(w)
        url = world.links[link[w]].strip() if 0 <= link[w] < len(world.links) else ""
        if not url:
            findings.append(_at_wall(
                c, w, Severity.ERROR, "link-without-url",
                "is a federation link without a URL (set the URL of the room it leads to)",
            ))  # fmt: skip
        elif not (urlsplit(url).scheme and urlsplit(url).netloc):
            findings.append(_at_wall(
                c, w, Severity.ERROR, "link-bad-url",
                f"links to {url!r}, which is not an absolute URL",
            ))  # fmt: skip
    windows = (flags & WallFlag.WINDOW) != 0
    for w in np.flatnonzero(windows & ~_in_range(source, len(world.sources))):
        findings.append(_at_wall(
            c, int(w), Severity.WARNING, "window-without-source", "is a window with no video source"
        ))  # fmt: skip
    return findings


# --- vertices ---------------------------------------------------------------------------


def _check_vertices(c: _Context) -> list[Finding]:
    world, walls = c.world, c.world.walls
    used = np.zeros(len(c.xy), bool)
    for column in ("v0", "v1"):
        ids = walls[column]
        used[ids[_in_range(ids, len(c.xy))]] = True
    findings = [
        _warning(
            "vertex-unused",
            f"vertex {v} at {_point(*c.xy[v])} belongs to no wall",
            vertices=(int(v),),
            location=(float(c.xy[v, 0]), float(c.xy[v, 1])),
        )
        for v in np.flatnonzero(~used & c.vertex_ok)
    ]
    candidates = np.flatnonzero(c.vertex_ok)
    for a, b in _duplicate_vertices(c.xy[candidates], EPSILON):
        va, vb = int(candidates[a]), int(candidates[b])
        findings.append(_error(
            "vertex-duplicate",
            f"vertices {va} and {vb} are both at {_point(*c.xy[va])} (merge them)",
            vertices=(va, vb), location=(float(c.xy[va, 0]), float(c.xy[va, 1])),
        ))  # fmt: skip
    checked = np.flatnonzero(used & c.vertex_ok)
    pairs = _vertices_on_walls(
        c.xy[checked, 0], c.xy[checked, 1], checked, *c.geometric_columns(),
        walls["v0"][c.geometric_ids], walls["v1"][c.geometric_ids], EPSILON, *c.blockmap_args(),
    )  # fmt: skip
    for k, g in _unique_rows(pairs):
        v, w = int(checked[k]), int(c.geometric_ids[g])
        findings.append(_error(
            "vertex-on-wall",
            f"vertex {v} at {_point(*c.xy[v])} lies on {_walls(world, [w])} without "
            "splitting it (split the wall there or move the vertex)",
            vertices=(v,), walls=(w,), location=(float(c.xy[v, 0]), float(c.xy[v, 1])),
        ))  # fmt: skip
    return findings


def _duplicate_vertices(xy: np.ndarray, tolerance: float) -> np.ndarray:
    """Pairs (i, j), i < j, of points within `tolerance` of each other: points are bucketed
    into strips of that width, so only neighbouring strips are compared."""
    if len(xy) < 2:
        return np.empty((0, 2), np.int64)
    strip = np.floor(xy[:, 0] / tolerance).astype(np.int64)
    order = np.lexsort((xy[:, 1], strip))
    pairs = _close_pairs(xy[order, 0], xy[order, 1], strip[order], tolerance)
    pairs = order[pairs]
    return np.sort(pairs, axis=1)


@njit(cache=True, nogil=True)
def _close_pairs(x, y, strip, tolerance):
    n = len(x)
    out = np.empty((max(n // 8, 16), 2), np.int64)
    count = 0
    for i in range(n):
        # Later points of this strip, then the points of the next strip, in y order.
        lo = i + 1
        for neighbour in (strip[i], strip[i] + 1):
            if neighbour != strip[i]:
                lo = np.searchsorted(strip, neighbour, side="left")
            hi = np.searchsorted(strip, neighbour, side="right")
            if lo >= hi:
                continue
            first = lo + np.searchsorted(y[lo:hi], y[i] - tolerance, side="left")
            for j in range(first, hi):
                if y[j] - y[i] >= tolerance:
                    break
                if j != i and np.hypot(x[j] - x[i], y[j] - y[i]) < tolerance:
                    if count == out.shape[0]:
                        out = np.concatenate((out, np.empty_like(out)))
                    out[count, 0], out[count, 1] = i, j
                    count += 1
    return out[:count]


@njit(cache=True, nogil=True)
def _point_segment_distance(px, py, ax, ay, bx, by):
    dx, dy = bx - ax, by - ay
    squared = dx * dx + dy * dy
    t = 0.0 if squared == 0.0 else min(max(((px - ax) * dx + (py - ay) * dy) / squared, 0.0), 1.0)
    return np.hypot(ax + t * dx - px, ay + t * dy - py)


@njit(cache=True, nogil=True)
def _vertices_on_walls(px, py, vertex_ids, x0, y0, x1, y1, v0, v1, eps,
                       ox, oy, cell, nx, ny, start, cell_walls):  # fmt: skip
    """(point, wall) pairs where a point lies within eps of a wall's interior."""
    out = np.empty((16, 2), np.int64)
    count = 0
    for k in range(len(px)):
        x, y = px[k], py[k]
        cx_lo = max(int((x - eps - ox) // cell), 0)
        cx_hi = min(int((x + eps - ox) // cell), nx - 1)
        cy_lo = max(int((y - eps - oy) // cell), 0)
        cy_hi = min(int((y + eps - oy) // cell), ny - 1)
        for cy in range(cy_lo, cy_hi + 1):
            for cx in range(cx_lo, cx_hi + 1):
                c = cy * nx + cx
                for q in range(start[c], start[c + 1]):
                    w = cell_walls[q]
                    if v0[w] == vertex_ids[k] or v1[w] == vertex_ids[k]:
                        continue
                    if min(x0[w], x1[w]) - eps > x or max(x0[w], x1[w]) + eps < x:
                        continue
                    if min(y0[w], y1[w]) - eps > y or max(y0[w], y1[w]) + eps < y:
                        continue
                    if _point_segment_distance(x, y, x0[w], y0[w], x1[w], y1[w]) >= eps:
                        continue
                    if np.hypot(x - x0[w], y - y0[w]) < eps or np.hypot(x - x1[w], y - y1[w]) < eps:
                        continue  # at the wall's end: a duplicate vertex, reported as such
                    if count == out.shape[0]:
                        out = np.concatenate((out, np.empty_like(out)))
                    out[count, 0], out[count, 1] = k, w
                    count += 1
    return out[:count]


def _unique_rows(rows: np.ndarray) -> np.ndarray:
    """Rows once each, in first-seen order (a pair met in several blockmap cells)."""
    if len(rows) == 0:
        return rows
    _, first = np.unique(rows[:, :2], axis=0, return_index=True)
    return rows[np.sort(first)]


# --- wall against wall ------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _pair_kind(i, j, x0, y0, x1, y1, v0, v1, eps):
    """_CROSS, _OVERLAP, UNCERTAIN (float64 cannot tell whether they cross) or 0."""
    if min(x0[i], x1[i]) - eps > max(x0[j], x1[j]) or min(x0[j], x1[j]) - eps > max(x0[i], x1[i]):
        return 0
    if min(y0[i], y1[i]) - eps > max(y0[j], y1[j]) or min(y0[j], y1[j]) - eps > max(y0[i], y1[i]):
        return 0
    # Collinear overlap, measured along the longer wall (the reference line).
    r, o = (i, j) if np.hypot(x1[i] - x0[i], y1[i] - y0[i]) >= np.hypot(
        x1[j] - x0[j], y1[j] - y0[j]) else (j, i)  # fmt: skip
    dx, dy = x1[r] - x0[r], y1[r] - y0[r]
    length = np.hypot(dx, dy)
    ux, uy = dx / length, dy / length
    off0 = (x0[o] - x0[r]) * uy - (y0[o] - y0[r]) * ux
    off1 = (x1[o] - x0[r]) * uy - (y1[o] - y0[r]) * ux
    if abs(off0) < eps and abs(off1) < eps:
        t0 = (x0[o] - x0[r]) * ux + (y0[o] - y0[r]) * uy
        t1 = (x1[o] - x0[r]) * ux + (y1[o] - y0[r]) * uy
        shared = min(max(t0, t1), length) - max(min(t0, t1), 0.0)
        return _OVERLAP if shared > eps else 0
    if v0[i] == v0[j] or v0[i] == v1[j] or v1[i] == v0[j] or v1[i] == v1[j]:
        return 0  # walls meeting at a vertex can only conflict by overlapping
    # An end within eps of the other wall is a vertex-on-wall or duplicate-vertex finding.
    if (
        _point_segment_distance(x0[j], y0[j], x0[i], y0[i], x1[i], y1[i]) < eps
        or _point_segment_distance(x1[j], y1[j], x0[i], y0[i], x1[i], y1[i]) < eps
        or _point_segment_distance(x0[i], y0[i], x0[j], y0[j], x1[j], y1[j]) < eps
        or _point_segment_distance(x1[i], y1[i], x0[j], y0[j], x1[j], y1[j]) < eps
    ):
        return 0
    o1 = orient_filtered(x0[i], y0[i], x1[i], y1[i], x0[j], y0[j])
    o2 = orient_filtered(x0[i], y0[i], x1[i], y1[i], x1[j], y1[j])
    o3 = orient_filtered(x0[j], y0[j], x1[j], y1[j], x0[i], y0[i])
    o4 = orient_filtered(x0[j], y0[j], x1[j], y1[j], x1[i], y1[i])
    if o1 == UNCERTAIN or o2 == UNCERTAIN or o3 == UNCERTAIN or o4 == UNCERTAIN:
        return UNCERTAIN
    return _CROSS if o1 * o2 < 0 and o3 * o4 < 0 else 0


@njit(cache=True, nogil=True)
def _wall_conflicts(x0, y0, x1, y1, v0, v1, eps, start, cell_walls):
    """(i, j, kind) for every pair of walls sharing a blockmap cell that cross or overlap,
    i < j; a pair sharing several cells comes once per cell."""
    out = np.empty((64, 3), np.int64)
    count = 0
    for c in range(len(start) - 1):
        for p in range(start[c], start[c + 1]):
            for q in range(p + 1, start[c + 1]):
                i, j = cell_walls[p], cell_walls[q]
                if i > j:
                    i, j = j, i
                kind = _pair_kind(i, j, x0, y0, x1, y1, v0, v1, eps)
                if kind == 0:
                    continue
                if count == out.shape[0]:
                    out = np.concatenate((out, np.empty_like(out)))
                out[count, 0], out[count, 1], out[count, 2] = i, j, kind
                count += 1
    return out[:count]


def _conflicting_pairs(c: _Context) -> list[tuple[int, int, int]]:
    """(wall, wall, kind) in world wall ids, uncertain pairs settled exactly."""
    g = c.geometric_ids
    walls = c.world.walls
    found = _wall_conflicts(
        *c.geometric_columns(), walls["v0"][g], walls["v1"][g], EPSILON,
        c.blockmap.cell_start, c.blockmap.cell_walls,
    )  # fmt: skip
    pairs = []
    for i, j, kind in _unique_rows(found):
        a, b = int(g[i]), int(g[j])
        if kind == UNCERTAIN:
            ends = [((c.x0[w], c.y0[w]), (c.x1[w], c.y1[w])) for w in (a, b)]
            if not segments_cross(*ends[0], *ends[1]):
                continue
            kind = _CROSS
        pairs.append((a, b, int(kind)))
    return pairs


def _crossing_point(c: _Context, a: int, b: int) -> tuple[float, float]:
    dx, dy = c.x1[a] - c.x0[a], c.y1[a] - c.y0[a]
    ex, ey = c.x1[b] - c.x0[b], c.y1[b] - c.y0[b]
    denom = dx * ey - dy * ex
    t = ((c.x0[b] - c.x0[a]) * ey - (c.y0[b] - c.y0[a]) * ex) / denom if denom else 0.0
    return (float(c.x0[a] + t * dx), float(c.y0[a] + t * dy))


def _check_wall_pairs(c: _Context, pairs: list[tuple[int, int, int]]) -> list[Finding]:
    findings = []
    for a, b, kind in pairs:
        if kind == _CROSS:
            where = _crossing_point(c, a, b)
            findings.append(_error(
                "wall-crossing",
                f"{_walls(c.world, [a, b])} cross at {_point(*where)}",
                walls=(a, b), location=where,
            ))  # fmt: skip
        else:
            where = _wall_middle(c, b)
            findings.append(_error(
                "wall-overlap",
                f"{_walls(c.world, [a, b])} overlap along {_point(*where)} (merge them into "
                "one wall, a portal if they face different rooms)",
                walls=(a, b), location=where,
            ))  # fmt: skip
    return findings


# --- rooms ------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Loops:
    """Each room's walls as directed edges (room on the right), traced into closed loops."""

    edge_room: np.ndarray
    edge_wall: np.ndarray
    loop_of_edge: np.ndarray
    loop_room: np.ndarray
    loop_area: np.ndarray  # signed, counter-clockwise positive: a room's outer loops are < 0
    loop_probe: np.ndarray  # (loops, 2): a point just inside the room, off its longest wall


def _room_edges(c: _Context) -> tuple[np.ndarray, ...]:
    walls = c.world.walls
    ids = np.flatnonzero(c.sound)
    portals = ids[walls["back"][ids] != NO_INDEX]
    room = np.concatenate([walls["front"][ids], walls["back"][portals]]).astype(np.int64)
    wall = np.concatenate([ids, portals]).astype(np.int64)
    src = np.concatenate([walls["v0"][ids], walls["v1"][portals]]).astype(np.int64)
    dst = np.concatenate([walls["v1"][ids], walls["v0"][portals]]).astype(np.int64)
    return room, wall, src, dst


def _check_rooms(c: _Context, pairs: list[tuple[int, int, int]]) -> list[Finding]:
    world = c.world
    room, wall, src, dst = _room_edges(c)
    findings, unclosed = _check_closure(c, room, wall, src, dst)
    wall_count = np.bincount(room, minlength=len(world.rooms))
    for r in np.flatnonzero(wall_count < 3):
        findings.append(_error(
            "room-too-few-walls",
            f"{_room(world, r)} has {wall_count[r]} wall{'s' * int(wall_count[r] != 1)}; a room "
            "needs at least 3",
            rooms=(int(r),), walls=tuple(int(w) for w in wall[room == r]),
            location=c.room_place(r),
        ))  # fmt: skip
    closed_edges = ~np.isin(room, unclosed)
    loops = _trace_loops(c, *(a[closed_edges] for a in (room, wall, src, dst)))
    findings += _check_areas(c, loops, skip=set(unclosed) | set(np.flatnonzero(wall_count < 3)))
    findings += _check_containment(c, loops, pairs, unclosed)
    return findings


def _check_closure(c, room, wall, src, dst) -> tuple[list[Finding], np.ndarray]:
    """Each room's walls must form closed loops: at every vertex as many of the room's walls
    arrive as leave."""
    nv = max(len(c.xy), 1)
    keys = np.concatenate([room * nv + src, room * nv + dst])
    balance = np.concatenate([np.ones(len(src)), -np.ones(len(dst))])
    unique, inverse = np.unique(keys, return_inverse=True)
    net = np.bincount(inverse, weights=balance, minlength=len(unique))
    open_keys = unique[net != 0]
    open_room, open_vertex = open_keys // nv, open_keys % nv
    findings = []
    for r in np.unique(open_room):
        vertices = tuple(int(v) for v in open_vertex[open_room == r])
        touching = np.isin(src, vertices) | np.isin(dst, vertices)
        walls = tuple(sorted({int(w) for w in wall[(room == r) & touching]}))
        places = ", ".join(f"{v} {_point(*c.xy[v])}" for v in vertices[:6])
        more = f" and {len(vertices) - 6} more" if len(vertices) > 6 else ""
        findings.append(_error(
            "room-unclosed",
            f"{_room(c.world, r)} is not closed: its walls ({', '.join(map(str, walls))}) "
            f"end without a continuation at vertices {places}{more}",
            rooms=(int(r),), vertices=vertices, walls=walls,
            location=(float(c.xy[vertices[0], 0]), float(c.xy[vertices[0], 1])),
        ))  # fmt: skip
    return findings, np.unique(open_room)


def _trace_loops(c: _Context, room, wall, src, dst) -> _Loops:
    vx, vy = np.ascontiguousarray(c.xy[:, 0]), np.ascontiguousarray(c.xy[:, 1])
    following = _next_edges(room, src, dst, vx, vy)
    loop_of_edge, loop_count = _label_cycles(following)
    area, probe = _loop_geometry(src, dst, loop_of_edge, loop_count, vx, vy, PROBE_OFFSET)
    loop_room = np.full(loop_count, NO_INDEX, np.int64)
    loop_room[loop_of_edge] = room
    return _Loops(room, wall, loop_of_edge, loop_room, area, probe)


@njit(cache=True, nogil=True)
def _next_edges(room, src, dst, vx, vy):
    """For each directed edge, the room's edge that continues it. Where a room meets itself at
    a vertex, take the tightest turn with the room on the right (the next outgoing edge
    counter-clockwise from the way back), so loops never cross themselves."""
    n = len(room)
    nv = len(vx)
    out_key = room * nv + src
    order = np.argsort(out_key, kind="mergesort")
    sorted_keys = out_key[order]
    following = np.full(n, -1, np.int64)
    used = np.zeros(n, np.bool_)
    for e in range(n):
        key = room[e] * nv + dst[e]
        lo = np.searchsorted(sorted_keys, key, side="left")
        hi = np.searchsorted(sorted_keys, key, side="right")
        v = dst[e]
        back = np.arctan2(vy[src[e]] - vy[v], vx[src[e]] - vx[v])
        best, best_turn = -1, np.inf
        for p in range(lo, hi):
            f = order[p]
            if used[f]:
                continue
            turn = (np.arctan2(vy[dst[f]] - vy[v], vx[dst[f]] - vx[v]) - back) % (2 * np.pi)
            if turn <= 0.0:
                turn += 2 * np.pi
            if turn < best_turn:
                best, best_turn = f, turn
        if best >= 0:
            following[e] = best
            used[best] = True
    return following


@njit(cache=True, nogil=True)
def _label_cycles(following):
    loop = np.full(len(following), -1, np.int64)
    count = 0
    for e in range(len(following)):
        if loop[e] >= 0:
            continue
        f = e
        while f >= 0 and loop[f] < 0:
            loop[f] = count
            f = following[f]
        count += 1
    return loop, count


@njit(cache=True, nogil=True)
def _loop_geometry(src, dst, loop, loop_count, vx, vy, offset):
    """Signed area of each loop (about its first vertex, to keep precision) and a probe point
    `offset` to the right of the middle of its longest edge."""
    area = np.zeros(loop_count)
    origin = np.full(loop_count, -1, np.int64)
    longest = np.full(loop_count, -1.0)
    probe = np.zeros((loop_count, 2))
    for e in range(len(src)):
        k = loop[e]
        if origin[k] < 0:
            origin[k] = src[e]
        ax, ay = vx[src[e]] - vx[origin[k]], vy[src[e]] - vy[origin[k]]
        bx, by = vx[dst[e]] - vx[origin[k]], vy[dst[e]] - vy[origin[k]]
        area[k] += 0.5 * (ax * by - bx * ay)
        dx, dy = vx[dst[e]] - vx[src[e]], vy[dst[e]] - vy[src[e]]
        length = np.hypot(dx, dy)
        if length > longest[k]:
            longest[k] = length
            step = min(offset, 0.1 * length) / length
            probe[k, 0] = (vx[src[e]] + vx[dst[e]]) / 2 + dy * step
            probe[k, 1] = (vy[src[e]] + vy[dst[e]]) / 2 - dx * step
    return area, probe


def _check_areas(c: _Context, loops: _Loops, skip: set[int]) -> list[Finding]:
    rooms = len(c.world.rooms)
    enclosed = -np.bincount(loops.loop_room, weights=loops.loop_area, minlength=rooms)
    outer = np.bincount(loops.loop_room, weights=loops.loop_area < 0, minlength=rooms)
    findings = []
    for r in np.flatnonzero(enclosed < MIN_ROOM_AREA):
        if r in skip:
            continue
        walls = tuple(int(w) for w in np.unique(loops.edge_wall[loops.edge_room == r]))
        if outer[r] == 0 and enclosed[r] < 0:
            findings.append(_error(
                "room-inside-out",
                f"{_room(c.world, r)} lies outside its own walls: every wall faces away from "
                "it (swap v0 and v1 of its walls, or front and back of its portals)",
                rooms=(int(r),), walls=walls, location=c.room_place(r),
            ))  # fmt: skip
        else:
            findings.append(_error(
                "room-zero-area",
                f"{_room(c.world, r)} encloses {max(enclosed[r], 0.0):.3g} m^2: its walls "
                "cancel out",
                rooms=(int(r),), walls=walls, location=c.room_place(r),
            ))  # fmt: skip
    return findings


def _check_containment(c: _Context, loops: _Loops, pairs, unclosed) -> list[Finding]:
    """Each loop's probe must lie in its own room and no other; walls of two rooms that
    cross make those rooms overlap where they cross."""
    world = c.world
    rooms = len(world.rooms)
    compiled_columns = c.geometric_columns()
    g = c.geometric_ids
    counted = np.zeros(rooms, np.bool_)
    counted[np.unique(loops.edge_room)] = True
    counted[np.asarray(unclosed, np.int64)] = False
    front = np.where(c.sound[g], world.walls["front"][g], NO_INDEX).astype(np.int64)
    back = np.where(c.sound[g], world.walls["back"][g], NO_INDEX).astype(np.int64)
    starts, members = _rooms_containing(
        loops.loop_probe[:, 0], loops.loop_probe[:, 1], *compiled_columns, front, back,
        counted, *c.blockmap_args(),
    )  # fmt: skip
    findings: list[Finding] = []
    overlaps: dict[tuple[int, int], Finding] = {}
    for k in range(len(loops.loop_room)):
        r = int(loops.loop_room[k])
        inside = members[starts[k] : starts[k + 1]]
        if len(inside) == 1 and inside[0] == r:
            continue
        where = (float(loops.loop_probe[k, 0]), float(loops.loop_probe[k, 1]))
        loop_walls = tuple(int(w) for w in loops.edge_wall[loops.loop_of_edge == k])
        if r not in inside:
            findings.append(_misplaced_loop(world, r, loops.loop_area[k] > 0, loop_walls, where))
        for other in inside:
            if other != r:
                key = (min(r, int(other)), max(r, int(other)))
                overlaps.setdefault(key, _overlap(world, key, loop_walls, where))
    for a, b, kind in pairs:
        if kind != _CROSS:
            continue
        sides_a = {int(world.walls[s][a]) for s in ("front", "back")} if c.sound[a] else set()
        sides_b = {int(world.walls[s][b]) for s in ("front", "back")} if c.sound[b] else set()
        for ra in sides_a - {NO_INDEX}:
            for rb in sides_b - {NO_INDEX, ra}:
                key = (min(ra, rb), max(ra, rb))
                overlaps.setdefault(key, _overlap(world, key, (a, b), _crossing_point(c, a, b)))
    return findings + list(overlaps.values())


def _misplaced_loop(world, room, is_hole, walls, where) -> Finding:
    if is_hole:
        return _error(
            "room-hole-outside",
            f"{_room(world, room)} has an inner loop (walls {', '.join(map(str, walls))}) "
            f"outside its outer loop, near {_point(*where)}",
            rooms=(room,), walls=walls, location=where,
        )  # fmt: skip
    return _error(
        "room-overlap",
        f"{_room(world, room)} overlaps itself: the outer loop of walls "
        f"{', '.join(map(str, walls))} lies inside another of its loops, near {_point(*where)}",
        rooms=(room, room), walls=walls, location=where,
    )  # fmt: skip


def _overlap(world, rooms: tuple[int, int], walls, where) -> Finding:
    return _error(
        "room-overlap",
        f"{_room(world, rooms[0])} and {_room(world, rooms[1])} overlap near {_point(*where)}",
        rooms=rooms, walls=tuple(walls), location=where,
    )  # fmt: skip


@njit(cache=True, nogil=True)
def _rooms_containing(px, py, x0, y0, x1, y1, front, back, counted,
                      ox, oy, cell, nx, ny, start, cell_walls):  # fmt: skip
    """For each point, every counted room containing it (CSR): a horizontal ray crosses the
    walls of a room an odd number of times exactly when the point is inside it. Each ray
    runs towards the nearer side of the grid."""
    stamp = np.full(len(x0), -1, np.int64)
    parity = np.zeros(len(counted), np.bool_)
    touched = np.empty(2 * len(counted) + 4, np.int64)
    starts = np.zeros(len(px) + 1, np.int64)
    members = np.empty(max(len(px), 16), np.int64)
    count = 0
    for k in range(len(px)):
        x, y = px[k], py[k]
        cy = int((y - oy) // cell)
        n_touched = 0
        if 0 <= cy < ny:
            first = min(max(int((x - ox) // cell), 0), nx - 1)
            step = 1 if 2 * first >= nx else -1
            for cx in range(first, nx if step > 0 else -1, step):
                c = cy * nx + cx
                for q in range(start[c], start[c + 1]):
                    w = cell_walls[q]
                    if stamp[w] == k:
                        continue
                    stamp[w] = k
                    if (y0[w] <= y) == (y1[w] <= y):
                        continue  # half-open rule: a vertex on the ray counts once
                    xi = x0[w] + (y - y0[w]) * (x1[w] - x0[w]) / (y1[w] - y0[w])
                    if (xi - x) * step <= 0.0:
                        continue
                    if n_touched + 2 > len(touched):
                        n_touched = _compact(touched, n_touched)
                    for r in (front[w], back[w]):
                        if r >= 0 and counted[r]:
                            parity[r] = not parity[r]
                            touched[n_touched] = r
                            n_touched += 1
        for t in range(n_touched):
            r = touched[t]
            if parity[r]:
                if count == len(members):
                    members = np.concatenate((members, np.empty_like(members)))
                members[count] = r
                count += 1
                parity[r] = False
        starts[k + 1] = count
    return starts, members[:count]


@njit(cache=True, nogil=True)
def _compact(touched, n):
    """Drop repeated rooms from the touched list, keeping each once."""
    unique = np.unique(touched[:n])
    touched[: len(unique)] = unique
    return len(unique)


# --- things -----------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _segment_distance(ax, ay, bx, by, cx, cy, dx, dy):
    """Distance between segments ab and cd (either may be a single point)."""
    o1 = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
    o2 = (bx - ax) * (dy - ay) - (by - ay) * (dx - ax)
    o3 = (dx - cx) * (ay - cy) - (dy - cy) * (ax - cx)
    o4 = (dx - cx) * (by - cy) - (dy - cy) * (bx - cx)
    if o1 * o2 < 0 and o3 * o4 < 0:
        return 0.0
    return min(
        _point_segment_distance(cx, cy, ax, ay, bx, by),
        _point_segment_distance(dx, dy, ax, ay, bx, by),
        _point_segment_distance(ax, ay, cx, cy, dx, dy),
        _point_segment_distance(bx, by, cx, cy, dx, dy),
    )


@njit(cache=True, nogil=True)
def _nearest_blocking_wall(ax, ay, bx, by, radius, x0, y0, x1, y1, blocking,
                           ox, oy, cell, nx, ny, start, cell_walls):  # fmt: skip
    """The nearest blocking wall closer than `radius` to segment ab, or -1."""
    best, best_wall = radius, -1
    cx_lo = max(int((min(ax, bx) - radius - ox) // cell), 0)
    cx_hi = min(int((max(ax, bx) + radius - ox) // cell), nx - 1)
    cy_lo = max(int((min(ay, by) - radius - oy) // cell), 0)
    cy_hi = min(int((max(ay, by) + radius - oy) // cell), ny - 1)
    for cy in range(cy_lo, cy_hi + 1):
        for cx in range(cx_lo, cx_hi + 1):
            c = cy * nx + cx
            for q in range(start[c], start[c + 1]):
                w = cell_walls[q]
                if not blocking[w]:
                    continue
                d = _segment_distance(ax, ay, bx, by, x0[w], y0[w], x1[w], y1[w])
                if d < best:
                    best, best_wall = d, w
    return best_wall


def _check_things(c: _Context) -> list[Finding]:
    world, things = c.world, c.world.things
    if len(things) == 0:
        return []
    sound = np.flatnonzero(c.sound)
    compiled = compile_world(world.with_changes(walls=world.walls[sound], textures=()))
    blocking = _blocking_walls(c)[c.geometric_ids]
    columns = c.geometric_columns()
    findings = []
    for t in range(len(things)):
        x, y = float(things["x"][t]), float(things["y"][t])
        if not (np.isfinite([x, y]).all() and max(abs(x), abs(y)) <= SAFE_COORDINATE):
            continue  # reported as coordinate-range
        kind = int(things["kind"][t])
        label = f"{_kind_name(kind)} {t} at {_point(x, y)}"
        room = compiled.room_at(x, y)
        if room == NO_INDEX:
            findings.append(_error(
                "thing-outside",
                f"{label} is outside every room",
                things=(t,), location=(x, y),
            ))  # fmt: skip
            continue
        if not np.isfinite([things[k][t] for k in ("angle", "width", "radius")]).all():
            continue  # reported as value-not-finite
        a, b, radius = _thing_extent(things[t])
        g = _nearest_blocking_wall(*a, *b, radius, *columns, blocking, *c.blockmap_args())
        if g >= 0:
            w = int(c.geometric_ids[g])
            findings.append(_error(
                "thing-in-wall",
                f"{label} in {_room(world, room)} is stuck in {_walls(world, [w])}: closer "
                f"than {radius:g} m",
                things=(t,), walls=(w,), rooms=(room,), location=(x, y),
            ))  # fmt: skip
        if kind == ThingKind.EXHIBIT and not 0 <= things["ref"][t] < len(world.sources):
            findings.append(_warning(
                "thing-without-media",
                f"{label} in {_room(world, room)} is an exhibit with no image or video",
                things=(t,), rooms=(room,), location=(x, y),
            ))  # fmt: skip
    return findings


def _check_cylinders(c: _Context) -> list[Finding]:
    """A cylinder is drawn facet by facet: 2e9 facets is a map that fills all memory."""
    things = c.world.things
    facets, radius = things["facets"], things["radius"]
    misshapen = (things["kind"] == ThingKind.CYLINDER) & ~(
        (facets >= 3) & (facets <= MAX_CYLINDER_FACETS) & (radius > 0)
    )
    return [
        _error(
            "cylinder-shape",
            f"cylinder {t} has {facets[t]} facets and radius {radius[t]:g} (give it "
            f"3..{MAX_CYLINDER_FACETS} facets and a positive radius)",
            things=(int(t),),
        )
        for t in np.flatnonzero(misshapen)
    ]


def _kind_name(kind: int) -> str:
    try:
        return ThingKind(kind).name.lower()
    except ValueError:
        return "thing"


def _thing_extent(thing) -> tuple[tuple[float, float], tuple[float, float], float]:
    """The segment a thing occupies on the floor plan and the clearance it needs."""
    x, y = float(thing["x"]), float(thing["y"])
    if thing["kind"] == ThingKind.EXHIBIT:
        # The plane faces `angle`, so it spans the perpendicular direction.
        half = float(thing["width"]) / 2
        tx, ty = -np.sin(thing["angle"]) * half, np.cos(thing["angle"]) * half
        return (x - tx, y - ty), (x + tx, y + ty), EXHIBIT_CLEARANCE
    if thing["kind"] == ThingKind.CYLINDER:
        return (x, y), (x, y), max(float(thing["radius"]), EXHIBIT_CLEARANCE)
    return (x, y), (x, y), SPAWN_RADIUS


def _blocking_walls(c: _Context) -> np.ndarray:
    """Walls a person cannot walk through: solid, impassable or with no opening."""
    walls, rooms = c.world.walls, c.world.rooms
    back = walls["back"]
    solid = back == NO_INDEX
    impassable = (walls["flags"] & WallFlag.IMPASSABLE) != 0
    return solid | impassable | _closed_portals(c.sound, walls, rooms)


def _closed_portals(sound, walls, rooms) -> np.ndarray:
    portal = sound & (walls["back"] != NO_INDEX)
    front = np.where(portal, walls["front"], 0)
    back = np.where(portal, walls["back"], 0)
    lowest_ceiling = np.minimum(rooms["ceiling"][front], rooms["ceiling"][back])
    highest_floor = np.maximum(rooms["floor"][front], rooms["floor"][back])
    return portal & (lowest_ceiling <= highest_floor)


# --- textures and portals ---------------------------------------------------------------


def texture_file_findings(world: World, world_path: Path) -> list[Finding]:
    """A warning for each texture whose image file is not where the world says: it draws
    as a checkerboard (a world moved away from its textures, say)."""
    folder = world_path.parent
    return [
        _warning(
            "texture-file-missing",
            f"texture {i} {texture.name!r}: no file at {texture.path}, from the world's "
            "folder (it draws as a checkerboard)",
        )
        for i, texture in enumerate(world.textures)
        if texture.path and not (folder / texture.path).is_file()
    ]


def _check_textures(c: _Context) -> list[Finding]:
    world, walls, rooms = c.world, c.world.walls, c.world.rooms
    count = len(world.textures)
    findings = []
    referenced = np.zeros(count, bool)
    for table, columns, kind in (
        (walls, SIDE_TEXTURES, "wall"),
        (rooms, ("floor_tex", "ceiling_tex"), "room"),
    ):
        for column in columns:
            index = table[column]
            referenced[index[_in_range(index, count)]] = True
            for e in np.flatnonzero((index != NO_INDEX) & ~_in_range(index, count)):
                name = _walls(world, [e]) if kind == "wall" else _room(world, e)
                findings.append(_warning(
                    "texture-unknown",
                    f"{name}: {column} is texture {index[e]}, but the world has {count}",
                    **{f"{kind}s": (int(e),)},
                ))  # fmt: skip
    exhibit_refs = {world.sources[r] for r in world.things["ref"] if 0 <= r < len(world.sources)}
    for i, texture in enumerate(world.textures):
        if not referenced[i] and texture.name not in exhibit_refs:
            findings.append(_warning(
                "texture-unused", f"texture {i} {texture.name!r} is used by nothing"
            ))  # fmt: skip
    findings += _missing_wall_textures(c)
    for column in ("floor_tex", "ceiling_tex"):
        for r in np.flatnonzero(rooms[column] == NO_INDEX):
            findings.append(_warning(
                "texture-missing",
                f"{_room(world, r)} has no {column.split('_')[0]} texture",
                rooms=(int(r),), location=c.room_place(r),
            ))  # fmt: skip
    return findings


def _missing_wall_textures(c: _Context) -> list[Finding]:
    """A solid wall shows its middle; a portal shows an upper part where one ceiling is
    higher than the other and a lower part where one floor is lower."""
    walls, rooms = c.world.walls, c.world.rooms
    window = (walls["flags"] & WallFlag.WINDOW) != 0
    solid = c.sound & (walls["back"] == NO_INDEX)
    portal = c.sound & ~solid
    front = np.where(c.sound, walls["front"], 0)
    back = np.where(portal, walls["back"], 0)
    ceiling, floor = rooms["ceiling"].astype(float), rooms["floor"].astype(float)
    needs = {
        "front_middle": solid & ~window,
        "front_upper": portal & (ceiling[front] > ceiling[back]),
        "back_upper": portal & (ceiling[back] > ceiling[front]),
        "front_lower": portal & (floor[front] < floor[back]),
        "back_lower": portal & (floor[back] < floor[front]),
    }
    findings = []
    for column, needed in needs.items():
        side, part = column.split("_")
        for w in np.flatnonzero(needed & (walls[column] == NO_INDEX)):
            findings.append(_at_wall(
                c, int(w), Severity.WARNING, "texture-missing",
                f"shows its {side} {part} part but has no texture there",
            ))  # fmt: skip
    return findings


def _check_closed_portals(c: _Context) -> list[Finding]:
    closed = _closed_portals(c.sound, c.world.walls, c.world.rooms)
    return [
        _at_wall(
            c, int(w), Severity.WARNING, "portal-closed",
            "is a portal with no opening: the higher floor meets or passes the lower ceiling "
            "(a closed door)",
        )
        for w in np.flatnonzero(closed)
    ]  # fmt: skip


def _check_geometry(c: _Context) -> list[Finding]:
    pairs = _conflicting_pairs(c)
    return _check_wall_pairs(c, pairs) + _check_rooms(c, pairs)


_CHECKS = (
    _check_coordinates,
    _check_finite,
    _check_wall_references,
    _check_short_walls,
    _check_vertices,
    _check_geometry,
    _check_heights,
    _check_fractions,
    _check_channels,
    _check_wall_media,
    _check_things,
    _check_cylinders,
    _check_textures,
    _check_closed_portals,
)
