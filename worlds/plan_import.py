"""Import a floor-plan drawing (PNG, JPEG, ...: dark walls on a light ground) as a world.

The steps, each of whose repairs is a `Note`:

1. **Threshold** (Otsu) the grey image into wall ink, then **morphology**: an opening drops
   specks and hairlines (text, dimension lines), a closing fills pinholes in thick walls;
   ink blobs smaller than a wall's square are dropped as noise.
2. **Thickness**: from the distance transform on the ink's skeleton (thinning).
3. **Segments**: `cv2.ximgproc.createFastLineDetector` fits segments to the skeleton, fed to
   it as an edge image, so each wall gives its centreline, and the ink's width along it
   its thickness; a segment thinner than MARK_PX pixels or MIN_WALL_WIDTH (a door swing, a
   leaf) is a drawing mark, not a wall.
4. **Snapping**: a segment within ANGLE_TOLERANCE of a multiple of ANGLE_STEP is turned to it;
   segments on one line (same angle, offsets within half a wall) are merged into runs, their
   offset snapped to `grid`; gaps along a run too narrow for a door are joined, gaps of
   door width become doorways, wider gaps stay open; a run end that stops short of (or
   overshoots) another run's line by up to a wall thickness is moved onto it.
5. **Rooms** are the enclosed regions of free space between the walls, each drawn at its
   own measured thickness, doorways closed; each doorway is a small room of its own between
   the rooms it joins (as `worlds.mesh_import` does), so its faces become portals.

Image rows run down and world y up: pixel (col, row) is (col, height - row) / px_per_m metres.
"""

from __future__ import annotations

import enum
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import cv2
import numpy as np
import shapely
from PIL import Image, UnidentifiedImageError

from worlds.builder import build_world
from worlds.errors import WorldError
from worlds.geometry import room_polygons
from worlds.mesh_import import (
    Note,
    Progress,
    enclosed_regions,
    location_of,
    room_spec,
    snapped_polygons,
)
from worlds.model import World
from worlds.validate import Finding, validate

ANGLE_STEP = 45.0  # degrees
ANGLE_TOLERANCE = 4.0  # degrees
GRID = 0.05  # metres
DOOR_WIDTHS = (0.5, 1.8)  # metres: a gap in a wall this wide is a doorway
CEILING = 3.0  # metres
DOOR_HEAD = 2.1  # metres: a doorway room's ceiling
MIN_WALL_LENGTH = 0.25  # metres: shorter segments are noise
MIN_SIDE_PX = 16
# 8000 x 8000: importing takes ~14 bytes a pixel (about 1 GB and 10 s there), and at 50 px/m
# that is a 160 m building; a larger image is a scan at a needless resolution, or an attack.
MAX_PIXELS = 64_000_000
PX_PER_M = (0.1, 100_000.0)  # a pixel of 10 m .. of 10 um: outside, a scanning mistake
MAX_METRES = 1000.0  # no grid step or ceiling is a kilometre
# Thinner lines are drawing marks (door swings, leaves, hatching), whatever the scale.
MARK_PX = 4.0  # pixels
MIN_WALL_WIDTH = 0.05  # metres
INKED = 0.8  # share of a gap's centreline on ink for the gap to be no opening


class PlanNoteKind(enum.StrEnum):
    SPECKS = "ink specks dropped as noise"
    SHORT = "segments too short for a wall dropped"
    THIN = "line too thin for a wall (a door swing, a mark) dropped"
    ANGLE_KEPT = "segment at no snapping angle kept as drawn"
    MERGED = "segments merged into one wall"
    GAP_JOINED = "gap in a wall joined"
    DOORWAY = "gap in a wall made a doorway"
    WIDE_GAP = "gap in a wall too wide for a door left open"
    JUNCTION = "wall end moved onto the wall it meets"
    SPUR = "skeleton branch inside other walls dropped"
    POCKET = "enclosed region too small for a room dropped"
    EXTERIOR_DOOR = "doorway to the outside closed at its outer side"
    LONE_DOORWAY = "doorway touching no room dropped"


# The kinds of note that say a part of the drawing was left out.
DROPPED = frozenset(
    {
        PlanNoteKind.SPECKS,
        PlanNoteKind.SHORT,
        PlanNoteKind.THIN,
        PlanNoteKind.SPUR,
        PlanNoteKind.WIDE_GAP,
        PlanNoteKind.POCKET,
        PlanNoteKind.LONE_DOORWAY,
    }
)


@dataclass(frozen=True)
class Run:
    """A wall centreline in metres: its ends, its thickness, and whether each end was moved
    onto another wall (there the wall's solid reaches past the end, to fill the corner)."""

    start: tuple[float, float]
    end: tuple[float, float]
    width: float  # metres
    joined: tuple[bool, bool] = (False, False)

    def line(self) -> shapely.LineString:
        return shapely.LineString([self.start, self.end])


@dataclass(frozen=True, eq=False)
class PlanImport:
    world: World
    walls: tuple[Run, ...]
    doorways: tuple[Run, ...]  # each gap's segment, along its wall
    thickness: float  # metres: the walls' median
    notes: tuple[Note, ...]
    findings: tuple[Finding, ...]


# ---------------------------------------------------------------------------------------------
# Ink


def read_plan(path: Path | str) -> np.ndarray:
    """The plan as a grey image on white paper, refused if it is too large, damaged or no
    image; Pillow checks it (the size from the header alone) before OpenCV decodes it."""
    path = Path(path)
    if path.is_dir():
        raise WorldError(str(path), "is a folder", "give the plan image inside it")
    if not path.is_file():
        raise WorldError(str(path), "no such file", "is the path right?")
    with path.open("rb") as file, _checked_image(file, path) as image:
        if image.has_transparency_data:
            return _on_white(image)
    grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if grey is None or grey.size == 0:
        raise _unreadable(path)
    return grey


def _checked_image(file: BinaryIO, path: Path) -> Image.Image:
    """The image read whole by Pillow, so that a damaged or cut short one is refused: OpenCV
    has libjpeg print a warning and fill the missing part grey."""
    with warnings.catch_warnings():
        # Pillow warns of images over its own limit (89 Mpx) and refuses twice that; ours is
        # lower, and our refusal says what to do.
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        try:
            image = Image.open(file)  # reads the header, not the pixels
        except Image.DecompressionBombError:
            raise _too_large(path, f"over {2 * Image.MAX_IMAGE_PIXELS:,} pixels") from None
        except UnidentifiedImageError:
            raise _unreadable(path) from None
        except (OSError, SyntaxError, ValueError) as error:  # Pillow's: the file opened
            raise _damaged(path, error) from None
    width, height = image.size
    if width * height > MAX_PIXELS:
        raise _too_large(path, f"{width} x {height} pixels")
    image.draft("L", (1, 1))  # a JPEG decodes at 1/8 scale, enough to find it cut short
    try:
        image.load()
    except (OSError, SyntaxError, ValueError) as error:
        raise _damaged(path, error) from None
    return image


def _on_white(image: Image.Image) -> np.ndarray:
    """Transparent paper made white: OpenCV reads the colour under it, black as often as not."""
    paper = Image.new("RGBA", image.size, "white")
    paper.alpha_composite(image.convert("RGBA"))
    return np.array(paper.convert("L"))


def _damaged(path: Path, error: Exception) -> WorldError:
    return WorldError(str(path), f"is damaged or cut short: {error}", "export the plan again")


def _unreadable(path: Path) -> WorldError:
    return WorldError(str(path), "is not a readable image", "give a PNG or JPEG plan")


def _too_large(path: Path, size: str) -> WorldError:
    return WorldError(str(path), f"is {size}; a plan may have {MAX_PIXELS:,} at most, since "
                      "importing takes ~14 bytes of memory a pixel",
                      "scale the drawing down: 50 pixels per metre is plenty")  # fmt: skip


def wall_ink(grey: np.ndarray, notes: list[Note]) -> np.ndarray:
    """The wall mask (uint8 0/255): Otsu threshold (walls dark), opening, closing, specks out."""
    blurred = cv2.GaussianBlur(grey, (3, 3), 0)
    _, raw = cv2.threshold(blurred, 0, 255, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (3, 3))
    ink = cv2.morphologyEx(raw, cv2.MORPH_OPEN, kernel)
    ink = cv2.morphologyEx(ink, cv2.MORPH_CLOSE, kernel)
    _, labels, stats, _ = cv2.connectedComponentsWithStats(ink, connectivity=8)
    small = np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] < 4 * wall_thickness_px(ink) ** 2) + 1
    ink[np.isin(labels, small)] = 0
    specks = cv2.connectedComponents(raw)[0] - cv2.connectedComponents(ink)[0]
    if specks > 0:
        notes.append(Note(PlanNoteKind.SPECKS, 0, "", specks))
    return ink


def skeleton(ink: np.ndarray) -> np.ndarray:
    return cv2.ximgproc.thinning(ink, thinningType=cv2.ximgproc.THINNING_GUOHALL)


def ink_depth(ink: np.ndarray) -> np.ndarray:
    """Each ink pixel's distance to the paper (float32 pixels)."""
    # Paper around the page, so that ink to the edge (or a black page) has a finite depth.
    framed = cv2.copyMakeBorder(ink, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    return cv2.distanceTransform(framed, cv2.DIST_L2, 5)[1:-1, 1:-1]


def _width(depths: np.ndarray) -> float:
    # A w-pixel line puts its ridge (w + 1) / 2 from the paper pixels either side.
    return max(1.0, 2.0 * float(np.median(depths)) - 1.0) if len(depths) else 1.0


def wall_thickness_px(ink: np.ndarray) -> float:
    """The median width of the ink along its skeleton: a wall's thickness."""
    if not ink.any():
        return 1.0
    return _width(ink_depth(ink)[skeleton(ink) > 0])


def line_widths(ink: np.ndarray, segments_px: np.ndarray) -> np.ndarray:
    """The ink's width along each (col, row) segment."""
    depth = ink_depth(ink)
    rows, cols = ink.shape
    widths = []
    for a, b in segments_px:
        xy = np.linspace(a, b, max(2, int(np.linalg.norm(b - a))))
        col = np.clip(xy[:, 0].round().astype(int), 0, cols - 1)
        row = np.clip(xy[:, 1].round().astype(int), 0, rows - 1)
        widths.append(_width(depth[row, col]))
    return np.array(widths)


def detect_segments(ink: np.ndarray, min_length_px: float) -> np.ndarray:
    """(n, 2, 2) centreline segments in pixels (col, row), from the skeleton."""
    detector = cv2.ximgproc.createFastLineDetector(
        length_threshold=max(2, int(min_length_px / 2)),
        distance_threshold=1.5,
        canny_aperture_size=0,  # the skeleton is the edge image
        do_merge=False,  # merging is ours, so that every join is reported
    )
    lines = detector.detect(skeleton(ink))
    return np.zeros((0, 2, 2)) if lines is None else lines.reshape(-1, 2, 2).astype(float)


# ---------------------------------------------------------------------------------------------
# Snapping and merging


@dataclass(frozen=True)
class _Line:
    angle: float  # radians in [0, pi)
    offset: float  # signed distance of the line from the origin, metres
    width: float  # metres
    intervals: tuple[tuple[float, float], ...]  # along the direction, metres


def _direction(angle: float) -> np.ndarray:
    return np.array([np.cos(angle), np.sin(angle)])


def _normal(angle: float) -> np.ndarray:
    return np.array([-np.sin(angle), np.cos(angle)])


def snapped_angles(segments: np.ndarray, notes: list[Note]) -> np.ndarray:
    """Each segment's angle in [0, pi), turned to a multiple of ANGLE_STEP where near one."""
    d = segments[:, 1] - segments[:, 0]
    angle = np.mod(np.arctan2(d[:, 1], d[:, 0]), np.pi)
    step = np.radians(ANGLE_STEP)
    nearest = np.round(angle / step) * step
    near = np.abs(angle - nearest) <= np.radians(ANGLE_TOLERANCE)
    kept = int((~near).sum())
    if kept:
        notes.append(Note(PlanNoteKind.ANGLE_KEPT, 0, "", kept))
    return np.where(near, np.mod(nearest, np.pi), angle)


def _group(segments: np.ndarray, angles: np.ndarray, tolerance: float) -> list[list[int]]:
    """Segments on one line: same angle and offsets within `tolerance` of the group's first."""
    offsets = np.einsum("ij,ij->i", segments.mean(axis=1), np.stack([_normal(a) for a in angles]))
    groups: list[list[int]] = []
    keys: list[tuple[float, float]] = []
    for i in np.argsort(-np.linalg.norm(segments[:, 1] - segments[:, 0], axis=1)):
        for group, (angle, offset) in zip(groups, keys, strict=True):
            same_angle = abs(np.angle(np.exp(2j * (angles[i] - angle)))) < 1e-6
            if same_angle and abs(offsets[i] - offset) <= tolerance:
                group.append(int(i))
                break
        else:
            groups.append([int(i)])
            keys.append((float(angles[i]), float(offsets[i])))
    return groups


def merge_lines(
    segments: np.ndarray, angles: np.ndarray, widths: np.ndarray, grid: float, notes: list[Note]
) -> list[_Line]:
    """Segments grouped into lines, each with its length-weighted offset (snapped to `grid`
    on axis-aligned lines) and width, and its covered intervals."""
    lines = []
    for group in _group(segments, angles, max(float(widths.max()), 2 * grid) / 2):
        angle = float(angles[group[0]])
        normal, direction = _normal(angle), _direction(angle)
        parts = segments[group]
        lengths = np.linalg.norm(parts[:, 1] - parts[:, 0], axis=1)
        offset = float(np.average(parts.mean(axis=1) @ normal, weights=lengths))
        if _axis_aligned(angle):
            offset = round(offset / grid) * grid
        along = np.sort(parts @ direction, axis=1)
        intervals = tuple(sorted((float(a), float(b)) for a, b in along))
        if len(group) > 1:
            notes.append(Note(PlanNoteKind.MERGED, 0, "", len(group)))
        width = float(np.average(widths[group], weights=lengths))
        lines.append(_Line(angle, offset, width, intervals))
    return lines


def _axis_aligned(angle: float) -> bool:
    return abs(np.sin(2 * angle)) < 1e-9


@dataclass(frozen=True)
class _Split:
    runs: list[tuple[float, float]]
    doors: list[tuple[float, float]]


Inked = Callable[[tuple[float, float], tuple[float, float]], float]


def split_runs(line: _Line, grid: float, inked: Inked, notes: list[Note]) -> _Split:
    """The line's covered intervals as runs: gaps too narrow for a door, or over ink (where
    the skeleton bends into a junction), joined; door-wide gaps made doorways (closed for the
    rooms, open between them), wider gaps left open; ends on the grid."""
    runs = [list(line.intervals[0])]
    doors: list[tuple[float, float]] = []
    for a, b in line.intervals[1:]:
        end = runs[-1][1]
        gap, where = a - end, _point(line, (end + a) / 2)
        narrow = gap < max(line.width, DOOR_WIDTHS[0])
        if narrow or inked(_point(line, end), _point(line, a)) > INKED:
            if gap > 0:
                notes.append(Note(PlanNoteKind.GAP_JOINED, 0, f"{gap:.2f} m", 1, where))
            runs[-1][1] = max(end, b)
            continue
        if gap <= DOOR_WIDTHS[1]:
            doors.append((end, a))
            notes.append(Note(PlanNoteKind.DOORWAY, 0, f"{gap:.2f} m wide", 1, where))
        else:
            notes.append(Note(PlanNoteKind.WIDE_GAP, 0, f"{gap:.2f} m", 1, where))
        runs.append([a, b])
    snap = grid if _axis_aligned(line.angle) else 1e-3
    runs = [[round(a / snap) * snap, round(b / snap) * snap] for a, b in runs]
    doors = [(round(a / snap) * snap, round(b / snap) * snap) for a, b in doors]
    return _Split([(a, b) for a, b in runs if b > a], doors)


def _point(line: _Line, t: float) -> tuple[float, float]:
    p = line.offset * _normal(line.angle) + t * _direction(line.angle)
    return (float(p[0]), float(p[1]))


def join_junctions(runs: list[Run], reach: float, notes: list[Note]) -> list[Run]:
    """Each run end within `reach` of another run's line (where that run is) moved onto it."""
    joined = []
    for i, run in enumerate(runs):
        ends, flags = [run.start, run.end], [False, False]
        for k, (end, other) in enumerate(((run.start, run.end), (run.end, run.start))):
            target = _nearest_crossing(runs, i, end, other, reach)
            if target is not None:
                moved = float(np.hypot(target[0] - end[0], target[1] - end[1]))
                ends[k], flags[k] = target, True
                if moved > 1e-6:
                    notes.append(Note(PlanNoteKind.JUNCTION, 0, f"{moved:.2f} m", 1, target))
        joined.append(Run(ends[0], ends[1], run.width, (flags[0], flags[1])))
    return joined


def _nearest_crossing(runs, i, end, other, reach) -> tuple[float, float] | None:
    """The nearest point within `reach` of `end` where run i's line, extended or cut there,
    crosses another run (within reach of that run's extent)."""
    end_xy = np.asarray(end)
    direction = (end_xy - np.asarray(other)) / np.linalg.norm(end_xy - np.asarray(other))
    best, best_distance = None, np.inf
    for j, run in enumerate(runs):
        if j == i or abs(_cross(direction, _unit(run))) < 0.1:
            continue  # itself, or (nearly) parallel
        point = _line_crossing(end_xy, direction, run)
        distance = float(np.linalg.norm(point - end_xy))
        on_run = shapely.Point(point).distance(run.line()) <= reach
        if on_run and distance <= reach and distance < best_distance:
            best, best_distance = (float(point[0]), float(point[1])), distance
    return best


def _cross(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def _unit(run: Run) -> np.ndarray:
    d = np.subtract(run.end, run.start)
    return d / np.linalg.norm(d)


def _line_crossing(origin: np.ndarray, direction: np.ndarray, run: Run) -> np.ndarray:
    """Where the line through `origin` along `direction` meets the run's (infinite) line."""
    p, d = np.asarray(run.start), _unit(run)
    t = _cross(p - origin, d) / _cross(direction, d)
    return origin + t * direction


# ---------------------------------------------------------------------------------------------
# Rooms


def _solid(run: Run) -> shapely.Polygon:
    """A wall's footprint: its centreline at its thickness, reaching past joined ends."""
    if run.start == run.end:  # both ends joined onto one point
        return shapely.Polygon()
    a, b, d = np.asarray(run.start), np.asarray(run.end), _unit(run)
    a = a - d * run.width / 2 if run.joined[0] else a
    b = b + d * run.width / 2 if run.joined[1] else b
    return shapely.LineString([a, b]).buffer(run.width / 2, cap_style="flat", join_style="mitre")


@dataclass(frozen=True, eq=False)
class _Rooms:
    rooms: list[shapely.Polygon]
    doorways: list[shapely.Polygon]


def find_rooms(walls: list[Run], doors: list[Run], notes: list[Note]) -> _Rooms:
    """Enclosed free regions between the walls (doors closed) and the doorways beside them."""
    solids = [_solid(r) for r in walls]
    openings = [_solid(d) for d in doors]
    ink = shapely.union_all([*solids, *openings])
    frame = shapely.box(*ink.bounds).buffer(1.0, join_style="mitre")
    rooms, pockets = enclosed_regions(frame, ink)
    for pocket in pockets:
        notes.append(Note(PlanNoteKind.POCKET, 0, f"{pocket.area:.3f} m²", 1, location_of(pocket)))
    doorways = []
    for opening in openings:
        free = opening.difference(shapely.union_all(solids))
        if free.is_empty:
            continue
        free = max(shapely.get_parts(free), key=lambda p: p.area)
        touching = sum(free.boundary.intersection(r.boundary).length > GRID / 2 for r in rooms)
        if not touching:
            notes.append(Note(PlanNoteKind.LONE_DOORWAY, 0, "", 1, location_of(free)))
            continue
        if touching == 1:
            notes.append(Note(PlanNoteKind.EXTERIOR_DOOR, 0, "", 1, location_of(free)))
        doorways.append(free)
    return _Rooms(rooms, doorways)


# ---------------------------------------------------------------------------------------------
# The whole import


def _to_metres(segments_px: np.ndarray, height_px: int, px_per_m: float) -> np.ndarray:
    metres = segments_px / px_per_m
    metres[..., 1] = height_px / px_per_m - metres[..., 1]
    return metres


def plan_walls(
    grey: np.ndarray, px_per_m: float, grid: float, notes: list[Note]
) -> tuple[list[Run], list[Run], float]:
    """The wall runs, the doorway gaps (as runs) and the wall thickness in metres."""
    ink = wall_ink(grey, notes)
    thickness_px = wall_thickness_px(ink)
    thickness = thickness_px / px_per_m
    raw = detect_segments(ink, MIN_WALL_LENGTH * px_per_m)
    segments = _to_metres(raw, grey.shape[0], px_per_m)
    long = np.linalg.norm(segments[:, 1] - segments[:, 0], axis=1) >= MIN_WALL_LENGTH
    if (~long).any():
        notes.append(Note(PlanNoteKind.SHORT, 0, "", int((~long).sum())))
    widths_px = line_widths(ink, raw)
    thick = widths_px >= max(MARK_PX, MIN_WALL_WIDTH * px_per_m)
    for a, _ in segments[long & ~thick]:
        notes.append(Note(PlanNoteKind.THIN, 0, "", 1, (float(a[0]), float(a[1]))))
    segments, widths = segments[long & thick], widths_px[long & thick] / px_per_m
    if not len(segments):
        return [], [], thickness
    angles = snapped_angles(segments, notes)
    inked = _ink_sampler(ink, px_per_m)
    walls, doors = [], []
    for line in merge_lines(segments, angles, widths, grid, notes):
        split = split_runs(line, grid, inked, notes)
        walls += [Run(_point(line, a), _point(line, b), line.width) for a, b in split.runs]
        doors += [Run(_point(line, a), _point(line, b), line.width) for a, b in split.doors]
    reach = float(widths.max()) + 2 * grid
    # Spurs show once the walls reach their junctions; the rest then join without them.
    spurs = spur_runs(join_junctions(walls, reach, []), notes)
    kept = [w for i, w in enumerate(walls) if i not in spurs]
    joined = join_junctions(kept, reach, notes)
    # Both ends moved onto one point: nothing of the wall is left.
    return [r for r in joined if r.line().length > grid / 2], doors, thickness


def _ink_sampler(ink: np.ndarray, px_per_m: float) -> Inked:
    """The share of points along a segment (metres) that lie on ink (or next to it)."""
    near = cv2.dilate(ink, np.ones((3, 3), np.uint8)) > 0
    rows, cols = ink.shape

    def inked(a: tuple[float, float], b: tuple[float, float]) -> float:
        count = max(2, int(np.hypot(b[0] - a[0], b[1] - a[1]) * px_per_m))
        xy = np.linspace(a, b, count) * px_per_m
        col = np.clip(xy[:, 0].round().astype(int), 0, cols - 1)
        row = np.clip((rows - xy[:, 1]).round().astype(int), 0, rows - 1)
        return float(near[row, col].mean())

    return inked


def spur_runs(runs: list[Run], notes: list[Note]) -> set[int]:
    """Runs lying wholly inside other walls' solids (skeleton branches at thick corners and
    junctions), shortest first."""
    solids = [_solid(r).buffer(1e-6) for r in runs]
    tree = shapely.STRtree(solids)
    spurs: set[int] = set()
    for i in sorted(range(len(runs)), key=lambda k: runs[k].line().length):
        line = runs[i].line()
        others = [solids[k] for k in tree.query(line) if k != i and k not in spurs]
        if others and shapely.union_all(others).covers(line):
            spurs.add(i)
            notes.append(Note(PlanNoteKind.SPUR, 0, "", 1, runs[i].start))
    return spurs


def import_plan(
    grey: np.ndarray,
    px_per_m: float,
    name: str = "plan",
    grid: float = GRID,
    ceiling: float = CEILING,
    progress: Progress | None = None,
) -> PlanImport:
    """Walls, rooms and doorways of a grey floor-plan image (see the module notes)."""
    if min(grey.shape[:2]) < MIN_SIDE_PX:
        raise WorldError(name, f"the image is {grey.shape[1]} x {grey.shape[0]} pixels",
                         f"a plan needs at least {MIN_SIDE_PX} pixels a side")  # fmt: skip
    if not PX_PER_M[0] <= px_per_m <= PX_PER_M[1]:
        raise WorldError(name, f"scale {px_per_m:g} is out of range",
                         f"give {PX_PER_M[0]:g}..{PX_PER_M[1]:g} pixels per metre")  # fmt: skip
    if not 0 < grid < MAX_METRES:
        raise WorldError(f"--grid {grid:g}", "is out of range",
                         f"give a step above 0 and below {MAX_METRES:g} m")  # fmt: skip
    if not DOOR_HEAD < ceiling < MAX_METRES:  # every room's ceiling must clear its doorways
        hint = f"give above {DOOR_HEAD:g} m, the doorways' height, and below {MAX_METRES:g} m"
        raise WorldError(f"--ceiling {ceiling:g}", "is out of range", hint)
    notes: list[Note] = []
    if progress:
        progress("finding walls", 0, 3)
    walls, doors, thickness = plan_walls(grey, px_per_m, grid, notes)
    if progress:
        progress("finding rooms", 1, 3)
    found = find_rooms(walls, doors, notes) if walls else _Rooms([], [])
    if not found.rooms:
        raise WorldError(
            name, "no enclosed room was found", "check --scale, and that walls are dark lines"
        )
    if progress:
        progress("building the world", 2, 3)
    polygons, _ = snapped_polygons(found.rooms + found.doorways)
    rooms, doorways = polygons[: len(found.rooms)], polygons[len(found.rooms) :]
    specs = [room_spec(f"room{i}", p, 0.0, ceiling) for i, p in enumerate(rooms)]
    specs += [room_spec(f"door{i}", p, 0.0, DOOR_HEAD) for i, p in enumerate(doorways)]
    world = build_world(specs, name=name)
    return PlanImport(world, tuple(walls), tuple(doors), thickness, tuple(notes), validate(world))


# ---------------------------------------------------------------------------------------------
# Preview


def preview(grey: np.ndarray, result: PlanImport, px_per_m: float) -> np.ndarray:
    """The plan (dimmed) with the rooms tinted, the walls' centrelines in red and the
    doorways in blue, as a BGR image."""
    height = grey.shape[0]
    image = cv2.cvtColor((128 + grey // 2).astype(np.uint8), cv2.COLOR_GRAY2BGR)

    def pixels(points) -> np.ndarray:
        xy = np.asarray(points, dtype=float) * px_per_m
        return np.column_stack([xy[:, 0], height - xy[:, 1]]).round().astype(np.int32)

    tint = image.copy()
    for room, polygon in zip(result.world.room_names, room_polygons(result.world), strict=True):
        colour = (255, 200, 120) if room.startswith("door") else (140, 230, 140)
        for part in shapely.get_parts(polygon):
            cv2.fillPoly(tint, [pixels(part.exterior.coords)], colour)
    image = cv2.addWeighted(tint, 0.5, image, 0.5, 0)
    width = max(1, round(px_per_m * 0.03))
    for run in result.walls:
        cv2.line(image, *map(tuple, pixels([run.start, run.end])), (0, 0, 220), width)
    for door in result.doorways:
        cv2.line(image, *map(tuple, pixels([door.start, door.end])), (220, 60, 0), width)
    return image
