"""Import a building model (GLB, glTF, OBJ, STL, PLY) as a world by slicing it horizontally.

How a storey is read, at its floor level z:

- **Rooms** are the enclosed free space of the cut at z + `closed_height` (2.3 m by default),
  above door height, where doorways are closed: the cut of every closed body is its area,
  their union less the cavities (closed shells facing inwards) is wall material, a body
  standing inside a cavity being material again, and each region of free space that the
  outside does not reach is a room (holes are pillars). A region with nothing below it (a
  courtyard, the air over a roof) is dropped, and so is one on an upper storey whose floor
  lies below that storey (the upper part of a tall room of a storey below).
- **Doorways** are what is free at z + `door_height` (1.0 m) but material at the closed
  height: the footprint of a lintel. Each becomes a small room of its own, the way Doom
  models doors, whose shared edges with the rooms beside it become portals. Its floor and
  ceiling are found by casting rays down and up from inside it; an opening whose floor is a
  sill more than SILL_HEIGHT above the floors of the rooms beside it is a window, left
  closed.
- **Heights** of every room come from rays cast down to its floor and up to its ceiling
  from a few points inside it; points that disagree are reported and the median is used.

Storeys are the levels where large upward-facing areas lie (floors), at least
`closed_height` apart, unless `levels` gives them. The 2.5D model cannot stack rooms, so
storeys overlapping in plan are laid side by side: storey k is moved k times the plan's
width plus STOREY_GAP along +x, and the result says each storey's offset.

Clean-up of the cut, each counted in a `Note`: endpoints are snapped to GRID, zero-length
and duplicate segments dropped, collinear runs joined, and open ends closer than
GAP_TOLERANCE joined. Holes in a mesh are not filled (trimesh would, silently): a body
whose cut still does not close is dropped from that cut, and so are free regions smaller
than MIN_ROOM_AREA; every drop is a note with where it was (DROPPED lists those kinds).
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely
import trimesh

from worlds.builder import RoomSpec, build_world
from worlds.errors import WorldError
from worlds.model import World
from worlds.validate import SAFE_COORDINATE, Finding, validate

FORMATS = (".glb", ".gltf", ".obj", ".stl", ".ply")
DOOR_HEIGHT = 1.0  # metres above a storey's floor: doorways are open here
CLOSED_HEIGHT = 2.3  # metres above a storey's floor: doorways are closed here
MODEL_SCALES = (1e-6, 1e6)  # metres per unit: micrometres .. thousands of kilometres
GRID = 0.001  # metres
WELD = 1e-6  # metres: corners of one mesh this close are one
GAP_TOLERANCE = 0.02  # metres
MIN_ROOM_AREA = 0.25  # m²
MIN_DOORWAY_AREA = 0.005  # m²
SILL_HEIGHT = 0.3  # metres: an opening whose floor is higher above the storey is a window
HEIGHT_AGREEMENT = 0.05  # metres between samples of one room's floor or ceiling
LEVEL_SHARE = 0.05  # of the largest level's upward area, for a level to be a floor
STOREY_GAP = 2.0  # metres between storeys laid side by side
# A slice exactly at a vertex or face height is degenerate; cut this far above the asked one.
CUT_NUDGE = 1.37e-4

Progress = Callable[[str, int, int], None]


class NoteKind(enum.StrEnum):
    DUPLICATES = "duplicate or zero-length cut segments dropped"
    COLLINEAR = "collinear cut segments joined"
    GAP_CLOSED = "gap in a cut closed"
    OPEN_CUT = "body whose cut does not close dropped"
    POCKET = "free region too small for a room dropped"
    EXTERIOR_DOOR = "doorway to the outside closed at its outer side"
    WINDOW = "opening with a sill kept closed (window)"
    LONE_DOORWAY = "doorway touching no room dropped"
    HEIGHTS_DISAGREE = "floor or ceiling heights disagree inside a room"
    NO_FLOOR = "free region with no floor below dropped"
    TALL_ROOM = "upper part of a lower storey's room dropped"
    NO_CEILING = "no ceiling above a room"
    STOREY_EMPTY = "level without rooms dropped"
    STOREY_OFFSET = "storey laid beside the others"
    NOT_TRIANGLES = "geometry without triangles (lines, points) dropped"


# The kinds of note that say a part of the model was left out.
DROPPED = frozenset(
    {
        NoteKind.OPEN_CUT,
        NoteKind.POCKET,
        NoteKind.WINDOW,
        NoteKind.LONE_DOORWAY,
        NoteKind.NO_FLOOR,
        NoteKind.TALL_ROOM,
        NoteKind.STOREY_EMPTY,
        NoteKind.NOT_TRIANGLES,
    }
)


@dataclass(frozen=True)
class Note:
    """One repair or ambiguity: what, on which storey (-1: all), how many, and where (in the
    model's plan, before storey offsets)."""

    kind: enum.StrEnum  # NoteKind here, plan_import's kinds there
    storey: int
    detail: str = ""
    count: int = 1
    location: tuple[float, float] | None = None

    def __str__(self) -> str:
        where = f" at ({self.location[0]:.2f}, {self.location[1]:.2f})" if self.location else ""
        count = f"{self.count} x " if self.count != 1 else ""
        detail = f": {self.detail}" if self.detail else ""
        storey = f"storey {self.storey}" if self.storey >= 0 else "all storeys"
        return f"{storey}: {count}{self.kind}{where}{detail}"


@dataclass(frozen=True)
class Storey:
    level: float  # floor elevation, metres
    offset: float  # metres along +x in the world's plan
    rooms: int
    doorways: int


@dataclass(frozen=True, eq=False)
class MeshImport:
    world: World
    storeys: tuple[Storey, ...]
    notes: tuple[Note, ...]
    findings: tuple[Finding, ...]


@dataclass(frozen=True, eq=False)
class Model:
    """The model in metres, z up: all faces as one mesh and each face's body."""

    mesh: trimesh.Trimesh
    body: np.ndarray  # per face
    void: np.ndarray  # per body: a closed shell facing inwards, bounding a cavity
    skipped: tuple[str, ...] = ()  # what the file held besides triangles (lines, points)


# ---------------------------------------------------------------------------------------------
# Loading


def _parse_failure(error: Exception) -> str:
    """What trimesh's error means. Bytes it cannot parse as a binary format it decodes as
    text, and text that is not UTF-8 it hands to charset_normalizer, which we do not ship:
    "No module named 'charset_normalizer'" would read as a broken install."""
    if isinstance(error, ModuleNotFoundError) and error.name == "charset_normalizer":
        return "its bytes are neither a whole binary model nor UTF-8 text"
    return str(error)


def load_model(path: Path | str, scale: float = 1.0, up: str | None = None) -> Model:
    """Read a model file; `up` is the model's up axis ('y' for glTF by default, else 'z')."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise WorldError(str(path), f"unknown model format {suffix!r}", f"use {', '.join(FORMATS)}")
    if not path.is_file():
        raise WorldError(str(path), "no such file", "is the path right?")
    try:
        scene = trimesh.load(path, force="scene")
        geometry = scene.dump(concatenate=False)
    except Exception as error:  # trimesh raises anything from its many parsers
        raise WorldError(
            str(path), f"is not a readable model ({_parse_failure(error)})", "is it damaged?"
        ) from None
    meshes = [m for m in geometry if isinstance(m, trimesh.Trimesh) and len(m.faces)]
    if not meshes:
        raise WorldError(str(path), "holds no triangles", "export the model with its meshes")
    skipped = tuple(
        type(g).__name__ for g in geometry if not (isinstance(g, trimesh.Trimesh) and len(g.faces))
    )
    model = model_of(meshes, scale, up or ("y" if suffix in (".glb", ".gltf") else "z"))
    return dataclasses.replace(model, skipped=skipped)


def model_of(meshes: Sequence[trimesh.Trimesh], scale: float = 1.0, up: str = "z") -> Model:
    """Meshes (each split into its connected bodies) as one z-up mesh in metres."""
    if up not in ("y", "z"):
        raise WorldError("model", f"unknown up axis {up!r}", "use y or z")
    if not MODEL_SCALES[0] <= scale <= MODEL_SCALES[1]:
        low, high = MODEL_SCALES
        raise WorldError("model", f"scale {scale:g} is out of range",
                         f"give {low:g}..{high:g} metres per model unit")  # fmt: skip
    counts = [len(m.vertices) for m in meshes]
    points = np.concatenate([np.asarray(m.vertices, dtype=float) for m in meshes]) * scale
    starts = np.cumsum([0, *counts[:-1]])
    faces = np.concatenate([np.asarray(m.faces) + s for m, s in zip(meshes, starts, strict=True)])
    if up == "y":  # (x, y, z) y-up -> (x, -z, y) z-up, as glTF to Blender
        points = np.column_stack([points[:, 0], -points[:, 2], points[:, 1]])
    faces = faces[np.isfinite(points[faces]).all(axis=(1, 2))]
    points, faces = _welded(points, faces, np.repeat(np.arange(len(meshes)), counts))
    body = trimesh.graph.connected_component_labels(
        trimesh.graph.face_adjacency(faces), node_count=len(faces)
    )
    return Model(trimesh.Trimesh(points, faces, process=False), body, _voids(points, faces, body))


def _welded(points: np.ndarray, faces: np.ndarray, owner: np.ndarray):
    """Corners at one place within one mesh joined, so texture seams do not split a body;
    different meshes stay apart. Holes are not filled (trimesh's split would, silently)."""
    key = np.column_stack([owner, np.round(points / WELD)])
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return points[first], inverse.ravel()[faces]


def _voids(points: np.ndarray, faces: np.ndarray, body: np.ndarray) -> np.ndarray:
    """Per body: closed (every edge in two of its faces) and facing inwards (negative
    volume), a cavity."""
    count = int(body.max()) + 1 if len(body) else 0
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1)
    _, edge, uses = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    not_two = uses[edge.ravel()] != 2
    open_body = np.bincount(np.tile(body, 3), weights=not_two, minlength=count) > 0
    a, b, c = (points[faces[:, k]] for k in range(3))
    volume = np.bincount(body, weights=np.einsum("ij,ij->i", a, np.cross(b, c)), minlength=count)
    return ~open_body & (volume < 0)


# ---------------------------------------------------------------------------------------------
# Cutting


def cut_segments(model: Model, z: float) -> tuple[np.ndarray, np.ndarray]:
    """The (n, 2, 2) plan segments where the plane at height z cuts the model, and the body
    each comes from."""
    segments, faces = trimesh.intersections.mesh_plane(
        model.mesh, [0.0, 0.0, 1.0], [0.0, 0.0, z + CUT_NUDGE], return_faces=True
    )
    return segments[:, :, :2], model.body[faces]


@dataclass
class _Cleanup:
    """Counts of the repairs made while reading one cut."""

    duplicates: int = 0
    collinear: int = 0
    gaps: list[tuple[float, float]] = field(default_factory=list)
    open_bodies: list[tuple[int, tuple[float, float]]] = field(default_factory=list)


def _snap(segments: np.ndarray, cleanup: _Cleanup) -> np.ndarray:
    """Segments on the grid, each once (either direction), none of zero length."""
    snapped = np.round(segments / GRID) * GRID
    a, b = snapped[:, 0], snapped[:, 1]
    swap = (a[:, 0] > b[:, 0]) | ((a[:, 0] == b[:, 0]) & (a[:, 1] > b[:, 1]))
    canonical = np.where(swap[:, None, None], snapped[:, ::-1], snapped)
    canonical = canonical[np.any(canonical[:, 0] != canonical[:, 1], axis=1)]
    unique = np.unique(canonical.reshape(-1, 4), axis=0).reshape(-1, 2, 2)
    cleanup.duplicates += len(segments) - len(unique)
    return unique


def _close_gaps(lines: shapely.Geometry, cleanup: _Cleanup) -> shapely.Geometry:
    """Join open chain ends closer than GAP_TOLERANCE (nearest first)."""
    chains = shapely.get_parts(shapely.line_merge(lines))
    ends = [shapely.get_coordinates(c)[[0, -1]] for c in chains if not shapely.is_closed(c)]
    if not ends:
        return lines
    points = np.concatenate(ends)
    distance = np.linalg.norm(points[:, None] - points[None], axis=2)
    np.fill_diagonal(distance, np.inf)
    bridges, used = [], set()
    for flat in np.argsort(distance, axis=None):
        i, j = divmod(int(flat), len(points))
        if distance[i, j] > GAP_TOLERANCE:
            break
        if i in used or j in used:
            continue
        used.update((i, j))
        bridges.append(shapely.LineString([points[i], points[j]]))
        cleanup.gaps.append(tuple((points[i] + points[j]) / 2))
    return shapely.union_all([lines, *bridges]) if bridges else lines


def body_area(segments: np.ndarray, body: int, cleanup: _Cleanup) -> shapely.Geometry:
    """The area one closed body covers in a cut (even-odd over its rings)."""
    segments = _snap(segments, cleanup)
    if not len(segments):
        return shapely.Polygon()
    lines = shapely.union_all(shapely.linestrings(segments))  # noded, duplicates merged
    lines = _close_gaps(lines, cleanup)
    polygons, cuts, dangles, invalid = shapely.polygonize_full([lines])
    leftover = shapely.union_all([cuts, dangles, invalid])
    if not leftover.is_empty:
        where = shapely.get_coordinates(leftover)[0]
        cleanup.open_bodies.append((body, (float(where[0]), float(where[1]))))
        return shapely.Polygon()
    return shapely.build_area(polygons)


def material(model: Model, z: float, cleanup: _Cleanup) -> shapely.Geometry:
    """Everything solid in the cut at height z."""
    segments, bodies = cut_segments(model, z)
    order = np.argsort(bodies, kind="stable")
    segments, bodies = segments[order], bodies[order]
    if not len(bodies):
        return shapely.Polygon()
    starts = np.flatnonzero(np.r_[True, bodies[1:] != bodies[:-1]])
    areas = [
        (body_area(part, int(bodies[s]), cleanup), model.void[bodies[s]])
        for s, part in zip(starts, np.split(segments, starts[1:]), strict=True)
    ]
    solids = [area for area, void in areas if not void and not area.is_empty]
    cavities = shapely.union_all([area for area, void in areas if void])
    # A body standing inside a cavity (a pillar, furniture) is solid again.
    around = cavities.buffer(GRID)
    inside = [a for a in solids if around.covers(a)]
    solid = shapely.union_all([shapely.difference(shapely.union_all(solids), cavities), *inside])
    return shapely.set_precision(solid, GRID)


def _cleanup_notes(cleanup: _Cleanup, storey: int, z: float) -> list[Note]:
    at = f"cut at z = {z:.2f} m"
    notes = [Note(NoteKind.GAP_CLOSED, storey, at, 1, gap) for gap in cleanup.gaps]
    notes += [
        Note(NoteKind.OPEN_CUT, storey, f"body {body}, {at}", 1, where)
        for body, where in cleanup.open_bodies
    ]
    if cleanup.duplicates:
        notes.append(Note(NoteKind.DUPLICATES, storey, at, cleanup.duplicates))
    return notes


# ---------------------------------------------------------------------------------------------
# Storeys, rooms and doorways


def find_levels(model: Model, closed_height: float = CLOSED_HEIGHT) -> list[float]:
    """Floor elevations: levels of large upward-facing area, at least `closed_height` apart."""
    up = model.mesh.face_normals[:, 2] > 0.99
    z, area = model.mesh.triangles_center[up, 2], model.mesh.area_faces[up]
    if not len(z):
        return []
    _, index = np.unique(np.round(z / 0.05), return_inverse=True)
    totals = np.bincount(index, weights=area)
    heights = np.bincount(index, weights=area * z) / totals
    levels: list[float] = []
    for height in heights[totals >= LEVEL_SHARE * totals.max()]:
        if not levels or height - levels[-1] >= closed_height:
            levels.append(float(height))
    return levels


@dataclass(frozen=True, eq=False)
class _Region:
    name: str
    polygon: shapely.Polygon
    floor: float
    ceiling: float


def _sample_points(polygon: shapely.Polygon) -> np.ndarray:
    """A few points well inside `polygon`: its representative point and a 3 x 3 grid."""
    inner = polygon.buffer(-0.05)
    inner = inner if not inner.is_empty else polygon
    x0, y0, x1, y1 = inner.bounds
    grid = np.stack(np.meshgrid(np.linspace(x0, x1, 5)[1:-1], np.linspace(y0, y1, 5)[1:-1]), -1)
    grid = grid.reshape(-1, 2)
    inside = grid[shapely.contains_xy(inner, grid[:, 0], grid[:, 1])]
    return np.vstack([shapely.get_coordinates(inner.representative_point()), inside])


def _first_hits(model: Model, points: np.ndarray, z: float, direction: float) -> np.ndarray:
    """Height of the first surface above (direction 1) or below (-1) each point at z; nan for
    a miss."""
    origins = np.column_stack([points, np.full(len(points), z)])
    directions = np.tile([0.0, 0.0, direction], (len(points), 1))
    locations, rays, _ = model.mesh.ray.intersects_location(
        origins, directions, multiple_hits=False
    )
    heights = np.full(len(points), np.nan)
    heights[rays] = locations[:, 2]
    return heights


@dataclass(frozen=True)
class _Heights:
    floor: float | None
    ceiling: float | None
    spread: float


def _heights(model: Model, polygon: shapely.Polygon, z: float) -> _Heights:
    points = _sample_points(polygon)
    below, above = _first_hits(model, points, z, -1.0), _first_hits(model, points, z, 1.0)
    spread = max(float(np.nanmax(h) - np.nanmin(h)) if np.isfinite(h).any() else 0.0
                 for h in (below, above))  # fmt: skip
    floor = float(np.nanmedian(below)) if np.isfinite(below).any() else None
    ceiling = float(np.nanmedian(above)) if np.isfinite(above).any() else None
    return _Heights(floor, ceiling, spread)


@dataclass
class _StoreyCut:
    storey: int
    level: float
    door_z: float
    closed_z: float
    notes: list[Note] = field(default_factory=list)
    regions: list[_Region] = field(default_factory=list)  # rooms, then doorways
    rooms: int = 0
    extent: tuple[float, float, float, float] | None = None


def location_of(polygon: shapely.Geometry) -> tuple[float, float]:
    x, y = shapely.get_coordinates(polygon.representative_point())[0]
    return (float(x), float(y))


def _region(model: Model, cut: _StoreyCut, name: str, polygon, z: float) -> _Region | None:
    """The region with its heights, or None (noted) where there is no floor below it."""
    heights, where = _heights(model, polygon, z), location_of(polygon)
    if heights.floor is None:
        detail = f"{polygon.area:.2f} m² free"
        cut.notes.append(Note(NoteKind.NO_FLOOR, cut.storey, detail, 1, where))
        return None
    if heights.spread > HEIGHT_AGREEMENT:
        detail = f"{name}: samples span {heights.spread:.2f} m, the median is used"
        cut.notes.append(Note(NoteKind.HEIGHTS_DISAGREE, cut.storey, detail, 1, where))
    ceiling = heights.ceiling
    if ceiling is None:
        ceiling = cut.closed_z + 1.0
        cut.notes.append(Note(NoteKind.NO_CEILING, cut.storey, name, 1, where))
    return _Region(name, polygon, heights.floor, ceiling)


def enclosed_regions(
    frame: shapely.Polygon, solid: shapely.Geometry
) -> tuple[list[shapely.Polygon], list[shapely.Polygon]]:
    """The regions of `frame` free of `solid` that the frame's edge does not reach: those
    large enough for a room, and the smaller pockets."""
    free = shapely.get_parts(frame.difference(solid))
    free = [r for r in free if not r.intersects(frame.exterior)]
    return [r for r in free if r.area >= MIN_ROOM_AREA], [r for r in free if r.area < MIN_ROOM_AREA]


def _free_regions(cut: _StoreyCut, frame, high) -> list[shapely.Polygon]:
    """The enclosed free regions of the closed cut large enough for a room."""
    rooms, pockets = enclosed_regions(frame, high)
    for pocket in pockets:
        detail = f"{pocket.area:.3f} m²"
        cut.notes.append(Note(NoteKind.POCKET, cut.storey, detail, 1, location_of(pocket)))
    return rooms


def _cut_storey(model: Model, cut: _StoreyCut, lowest: bool) -> None:
    high_cleanup, low_cleanup = _Cleanup(), _Cleanup()
    high = material(model, cut.closed_z, high_cleanup)
    low = material(model, cut.door_z, low_cleanup)
    cut.notes += _cleanup_notes(high_cleanup, cut.storey, cut.closed_z)
    cut.notes += _cleanup_notes(low_cleanup, cut.storey, cut.door_z)
    if high.is_empty:
        return
    cut.extent = high.bounds
    frame = shapely.box(*high.bounds).buffer(1.0, join_style="mitre")
    for polygon in _free_regions(cut, frame, high):
        region = _region(model, cut, f"storey{cut.storey}_room{cut.rooms}", polygon, cut.closed_z)
        if region is None:
            continue
        if not lowest and region.floor < cut.level - SILL_HEIGHT:
            detail = f"{region.name}: its floor is at {region.floor:.2f} m"
            cut.notes.append(Note(NoteKind.TALL_ROOM, cut.storey, detail, 1, location_of(polygon)))
            continue
        cut.regions.append(region)
        cut.rooms += 1
    rooms = list(cut.regions)
    doorways = shapely.get_parts(shapely.intersection(frame.difference(low), high))
    for i, doorway in enumerate(d for d in doorways if d.area >= MIN_DOORWAY_AREA):
        _add_doorway(model, cut, f"storey{cut.storey}_door{i}", doorway, rooms)


def _add_doorway(model: Model, cut: _StoreyCut, name: str, doorway, rooms) -> None:
    touching = [
        r for r in rooms if doorway.boundary.intersection(r.polygon.boundary).length > 10 * GRID
    ]
    where = location_of(doorway)
    if not touching:
        cut.notes.append(Note(NoteKind.LONE_DOORWAY, cut.storey, name, 1, where))
        return
    region = _region(model, cut, name, doorway, cut.door_z)
    if region is None:
        return
    sill = region.floor - max(r.floor for r in touching)
    if sill > SILL_HEIGHT:
        detail = f"{name}: sill {sill:.2f} m above the floor beside it"
        cut.notes.append(Note(NoteKind.WINDOW, cut.storey, detail, 1, where))
        return
    if len(touching) == 1:
        cut.notes.append(Note(NoteKind.EXTERIOR_DOOR, cut.storey, name, 1, where))
    cut.regions.append(region)


# ---------------------------------------------------------------------------------------------
# Assembly


def snapped_polygons(polygons: list[shapely.Polygon]) -> tuple[list[shapely.Polygon], int]:
    """Polygons with collinear runs joined and every vertex of another polygon that lies on
    an edge inserted there, so shared edges match vertex for vertex; and how many collinear
    vertices went."""
    simple = [shapely.simplify(p, GRID / 2) for p in polygons]
    removed = sum(shapely.get_num_coordinates(p) - shapely.get_num_coordinates(s)
                  for p, s in zip(polygons, simple, strict=True))  # fmt: skip
    vertices = shapely.multipoints(np.concatenate([shapely.get_coordinates(p) for p in simple]))
    snapped = [shapely.snap(p, vertices, 2 * GRID) for p in simple]
    return [s if s.is_valid else p for s, p in zip(snapped, simple, strict=True)], int(removed)


def room_spec(name: str, polygon: shapely.Polygon, floor: float, ceiling: float) -> RoomSpec:
    return RoomSpec(
        name,
        [tuple(p) for p in np.asarray(polygon.exterior.coords)[:-1]],
        holes=[[tuple(p) for p in np.asarray(r.coords)[:-1]] for r in polygon.interiors],
        floor=floor,
        ceiling=ceiling,
    )


def _check_levels(levels: Sequence[float], closed_height: float) -> None:
    """Given storeys must be finite and each at least a storey's height above the last (three
    equal levels imported one storey three times)."""
    for below, level in itertools.pairwise([-math.inf, *levels]):
        if not math.isfinite(level) or level - below < closed_height:
            given = f"--levels {' '.join(f'{v:g}' for v in levels)}"
            problem = f"level {level:g} is not finite or not {closed_height:g} m above the last"
            raise WorldError(given, problem, "give finite floor heights, lowest first")


def import_model(
    model: Model,
    name: str = "world",
    door_height: float = DOOR_HEIGHT,
    closed_height: float = CLOSED_HEIGHT,
    levels: Sequence[float] | None = None,
    progress: Progress | None = None,
) -> MeshImport:
    """Rooms, doorways and heights of every storey of `model` as one world."""
    if not 0 < door_height < closed_height < math.inf:
        raise WorldError(
            "heights", f"door height {door_height} must be above 0 and below {closed_height}"
        )
    levels = list(levels) if levels is not None else find_levels(model, closed_height)
    _check_levels(levels, closed_height)
    cuts = [
        _StoreyCut(k, level, level + door_height, level + closed_height)
        for k, level in enumerate(levels)
    ]
    for cut in cuts:
        if progress:
            progress(f"cutting storey {cut.storey} at {cut.level:.2f} m", cut.storey, len(cuts))
        _cut_storey(model, cut, lowest=cut is cuts[0])
    kept = [c for c in cuts if c.rooms]
    notes = [
        Note(NoteKind.NOT_TRIANGLES, -1, kind, count)
        for kind, count in sorted(collections.Counter(model.skipped).items())
    ]
    notes += [n for c in cuts for n in c.notes]
    notes += [
        Note(NoteKind.STOREY_EMPTY, c.storey, f"level {c.level:.2f} m")
        for c in cuts
        if c not in kept
    ]
    if not kept:
        raise WorldError(name, "no enclosed room was found in any cut", _no_rooms_hint(levels))
    width = max(c.extent[2] for c in kept) - min(c.extent[0] for c in kept)
    offsets = [k * (width + STOREY_GAP) for k in range(len(kept))]
    regions = [(r, off) for c, off in zip(kept, offsets, strict=True) for r in c.regions]
    polygons, collinear = snapped_polygons([r.polygon for r, _ in regions])
    if collinear:
        notes.append(Note(NoteKind.COLLINEAR, -1, "vertices removed", collinear))
    notes += [
        Note(NoteKind.STOREY_OFFSET, c.storey, f"moved {off:.2f} m along +x")
        for c, off in zip(kept, offsets, strict=True)
        if off
    ]
    specs = [
        room_spec(r.name, shapely.affinity.translate(p, xoff=off), r.floor, r.ceiling)
        for (r, off), p in zip(regions, polygons, strict=True)
    ]
    if progress:
        progress("building the world", len(cuts), len(cuts))
    world = build_world(specs, name=name)
    storeys = tuple(
        Storey(c.level, off, c.rooms, len(c.regions) - c.rooms)
        for c, off in zip(kept, offsets, strict=True)
    )
    return MeshImport(world, storeys, tuple(notes), tuple(validate(world)))


def _no_rooms_hint(levels: Sequence[float]) -> str:
    if not levels:
        return "the model has no upward-facing floor; give --levels"
    return f"levels tried: {', '.join(f'{z:.2f}' for z in levels)} m; check --scale, --up, --levels"


def import_mesh(
    path: Path | str,
    scale: float = 1.0,
    up: str | None = None,
    door_height: float = DOOR_HEIGHT,
    closed_height: float = CLOSED_HEIGHT,
    levels: Sequence[float] | None = None,
    progress: Progress | None = None,
) -> MeshImport:
    """Read and import a model file (see the module notes)."""
    if progress:
        progress(f"reading {Path(path).name}", 0, 1)
    model = load_model(path, scale, up)
    result = import_model(model, Path(path).stem, door_height, closed_height, levels, progress)
    _check_in_range(result.world, scale, path)
    return result


def _check_in_range(world: World, scale: float, path: Path | str) -> None:
    """Refuse a world that reaches past SAFE_COORDINATE (a scale too large, or a model far
    from its origin): the validator calls it damaged, and every command that draws refuses it.
    The scale suggested is rounded down to two figures, since storeys are laid side by side
    with gaps that do not scale."""
    xy = np.concatenate([world.vertices["x"], world.vertices["y"]])
    far = float(np.abs(xy[np.isfinite(xy)]).max(initial=0.0))  # a NaN is the validator's
    if far <= SAFE_COORDINATE:
        return
    fits = scale * SAFE_COORDINATE / far
    step = 10.0 ** (math.floor(math.log10(fits)) - 1)
    raise WorldError(str(path), f"at --scale {scale:g} the world reaches {far:.3g} m from the "
                     f"origin, past the {SAFE_COORDINATE:g} m that cuvr draws exactly",
                     f"give --scale {math.floor(fits / step) * step:g} or less, or move the "
                     "model nearer its origin")  # fmt: skip
