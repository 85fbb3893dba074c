"""Import a Doom-format map (Doom, Doom II, Freedoom, PWADs) as a cuvr `World`.

Mapping:

- **Scale.** `UNITS_PER_METRE = 32`: Doom's player is 56 units tall, so 32 units/m makes it
  1.75 m, an adult's height; its 64-unit-wide doors become 2 m and its 128-unit rooms 4 m,
  both plausible. (The community's "1 unit = 3.2 cm" is the same choice, rounded.) `scale`
  overrides it.
- **Sectors -> rooms.** Floor and ceiling heights, floor and ceiling flats as textures, light
  level / 255, `DEFAULT_ABSORPTION`, and one channel per room: sequential administratively
  scoped groups from `BASE_GROUP` + 1 (239.255.1.1, 239.255.1.2, ...) on port `BASE_PORT`.
  Room names are `sector<N>` with the Doom sector number.
- **Linedefs -> walls.** v0/v1 are the linedef's vertices; front is the right sidedef's
  sector, back the left sidedef's (two-sided lines become portals). Upper/middle/lower textures
  and x/y offsets come from the sidedefs (offsets in metres, Doom's sign conventions); "-"
  means none. One-sided lines keep only their middle texture, the only one Doom draws there.
  Flags: a two-sided line with ML_BLOCKING gets `IMPASSABLE` (one-sided walls are solid
  anyway). `DOOR` marks the lines that open the door behind them when used, `DOOR_SPECIALS`:
  1 (DR open-wait-close), 26/27/28 (DR blue/yellow/red key), 31 (D1 open-stay), 32/33/34 (D1
  blue/red/yellow key), 117 (DR blazing), 118 (D1 blazing). Switch, walk-over and shot
  triggers (`REMOTE_DOOR_SPECIALS`, 46 "GR open" among them) open a tagged sector elsewhere,
  so their lines are not doors. Unpegging flags, other specials and tags are not modelled.
- **Doors open.** A closed Doom door is a sector whose ceiling rests on its floor, and our
  rooms need height (the validator's rule). Every door sector (behind a `DOOR_SPECIALS` line,
  or tagged by a `REMOTE_DOOR_SPECIALS` line) that starts closed is imported open, at
  `DOOR_GAP` below its lowest neighbouring ceiling, where Doom's door stops.
- **Sectors with no height are solid.** Any other sector whose ceiling is at or below its
  floor (lifts at the top, crushers, closets opened by floor or ceiling specials, sky-line
  tricks) is solid in the map's initial state, so it is sealed: it becomes no room, its lines
  to a room become one-sided walls of that room showing the part that faced it (the lower
  texture if more of the lower part showed, else the upper, else the middle), and lines with
  no room on either side are dropped.
- **Sky.** The sky flat keeps its name, `SKY_FLAT` = "F_SKY1" (with the flat's own pixels), as
  a ceiling texture: renderers that draw skies recognise it by name. Doom does not draw the
  upper part of a line between two sky-ceilinged sectors, and mappers leave it untextured; we
  put F_SKY1 there (and on sealed faces between two sky sectors), meaning "sky here".
- **Things.** Player starts (types 1-4) and deathmatch starts (11) become spawn points with
  their facing; z is the floor of the room they stand in. Monsters and items are not imported.
- **Textures.** Wall textures are composited from PNAMES/TEXTURE1/TEXTURE2 patches and flats
  read from F_START..F_END, both through PLAYPAL palette 0, as RGB arrays; texels no patch
  covers are black. Only textures the map uses are produced. A flat whose name is also a wall
  texture's (Freedoom's STEP1, STEP2) is named `NAME_FLAT`: Doom keeps the two in separate
  namespaces, ours is one. Images are written as `textures/NAME.png` beside the world.

Repairs, as node builders (glBSP, ZDBSP) make them, each reported as a `Repair` record:

- vertices at the same point are merged: VERTEXES holds integers, so `VERTEX_MERGE_DISTANCE`
  (half a unit) merges exactly the coincident ones and never two distinct points;
- zero-length linedefs (after merging) are dropped, and so are exact duplicates of another
  linedef; when the two were a sector's only sides (a sliver sector with no area), the sector
  is dropped and the kept line joins the sectors on either side of the pair;
- a linedef with only a left sidedef is flipped, one with no sidedef at all is dropped;
- a two-sided linedef with the same sector on both sides (a self-referencing line: walk-over
  triggers, or a grate's mid-texture inside one sector) is dropped. Our model allows no portal
  from a room to itself, and as a one-sided wall it would leave its room unclosed; its
  mid-texture and trigger are lost, and the record says which it carried;
- sectors no remaining linedef touches are dropped; door opening and sealing are reported too.

Defects that cannot be repaired are reported but left as they are (`RepairKind.is_defect`):
an unclosed sector (a vertex where the sector's boundary does not continue), a texture the WAD
lacks, and a player start outside every sector. `worlds/DOOM_NOTES.md` lists what Freedoom's
maps contain.
"""

from __future__ import annotations

import enum
import ipaddress
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, fields
from pathlib import Path

import cv2
import numpy as np

from worlds.compiled import compile_world
from worlds.errors import WorldError
from worlds.model import (
    NO_INDEX,
    ROOM_DTYPE,
    THING_DTYPE,
    VERTEX_DTYPE,
    WALL_DTYPE,
    Channel,
    Texture,
    ThingKind,
    WallFlag,
    World,
    empty,
)
from worlds.staged import write_by_content
from worlds.wad import NO_SIDEDEF, MapLumps, Wad, lump_name

UNITS_PER_METRE = 32.0
# Beyond these a map's +-32768 units is a world of tens of kilometres, or of millimetres.
SCALES = (1.0, 1024.0)
VERTEX_MERGE_DISTANCE = 0.5  # map units
# Line specials that open the sector behind the line when used (EV_VerticalDoor).
DOOR_SPECIALS = frozenset({1, 26, 27, 28, 31, 32, 33, 34, 117, 118})
# Line specials that open or raise the doors of the sectors tagged like the line.
REMOTE_DOOR_SPECIALS = frozenset(
    {2, 4, 29, 46, 61, 63, 86, 90, 99, 103, 105, 106, 108, 109, 111, 112, 114, 115}
    | {133, 134, 135, 136, 137}
)
DOOR_GAP = 4  # map units: an open Doom door stops this far below its lowest neighbour ceiling
PLAYER_STARTS = frozenset({1, 2, 3, 4, 11})
ML_BLOCKING = 0x0001
SKY_FLAT = "F_SKY1"
NO_TEXTURE = "-"
FLAT_SUFFIX = "_FLAT"
DEFAULT_ABSORPTION = 0.6  # as the builder's rooms
SIDE_NAME_DTYPE = np.dtype(
    [
        (f"{side}_{part}", "S8")
        for side in ("front", "back")
        for part in ("upper", "middle", "lower")
    ]
)
BASE_GROUP = "239.255.1.0"
BASE_PORT = 50000


class RepairKind(enum.StrEnum):
    MERGED_VERTICES = "merged vertices"  # elements: the Doom vertices merged
    ZERO_LENGTH_LINE = "zero-length linedef dropped"  # elements: the linedef
    DUPLICATE_LINE = "duplicate linedef dropped"  # elements: dropped, kept linedef
    SELF_REFERENCING_LINE = "self-referencing linedef dropped"  # elements: the linedef
    FLIPPED_LINE = "linedef with only a left side flipped"  # elements: the linedef
    NO_SIDEDEF_LINE = "linedef without sidedefs dropped"  # elements: the linedef
    EMPTY_SECTOR = "sector without linedefs dropped"  # elements: the sector
    SLIVER_SECTOR = "sector with no area between coincident linedefs dropped"  # sector
    OPENED_DOOR = "closed door opened"  # elements: the sector
    SOLID_SECTOR = "sector with no height made solid"  # elements: the sector
    LINE_IN_SOLID = "linedef between solid sectors dropped"  # elements: the linedef
    UNCLOSED_SECTOR = "unclosed sector (not repaired)"  # elements: sector, open vertices
    MISSING_TEXTURE = "texture missing from the WAD (not repaired)"  # elements: none
    START_OUTSIDE = "player start outside every sector (not repaired)"  # elements: thing

    @property
    def drops_line(self) -> bool:
        return self in _LINE_DROPS

    @property
    def drops_sector(self) -> bool:
        return self in _SECTOR_DROPS

    @property
    def is_defect(self) -> bool:
        """Reported but not repaired: the map itself is wrong here."""
        return self in _DEFECTS


_SECTOR_DROPS = frozenset(
    {RepairKind.EMPTY_SECTOR, RepairKind.SLIVER_SECTOR, RepairKind.SOLID_SECTOR}
)
_LINE_DROPS = frozenset(
    {
        RepairKind.ZERO_LENGTH_LINE,
        RepairKind.DUPLICATE_LINE,
        RepairKind.SELF_REFERENCING_LINE,
        RepairKind.NO_SIDEDEF_LINE,
        RepairKind.LINE_IN_SOLID,
    }
)

_DEFECTS = frozenset(
    {RepairKind.UNCLOSED_SECTOR, RepairKind.MISSING_TEXTURE, RepairKind.START_OUTSIDE}
)


@dataclass(frozen=True)
class Repair:
    kind: RepairKind
    elements: tuple[int, ...]  # Doom ids (vertices, linedefs, sectors or things, per kind)
    location: tuple[float, float]  # metres, world coordinates
    note: str = ""

    def __str__(self) -> str:
        ids = ", ".join(map(str, self.elements))
        x, y = self.location
        text = f"{self.kind} [{ids}] at ({x:.2f}, {y:.2f}) m"
        return f"{text}: {self.note}" if self.note else text


@dataclass(frozen=True, eq=False)
class DoomMap:
    world: World
    repairs: tuple[Repair, ...]
    linedef_of_wall: np.ndarray  # Doom linedef id of each wall
    sector_of_room: np.ndarray  # Doom sector id of each room
    wall_textures: tuple[str, ...]  # Doom names of world.textures[:len(wall_textures)]
    flats: tuple[str, ...]  # Doom names of the rest of world.textures


@dataclass(frozen=True, eq=False)
class _Lines:
    """The linedefs that survive repair, oriented so that `right` is a real sidedef."""

    ids: np.ndarray
    v0: np.ndarray  # merged vertex ids (Doom numbering of each merge group's first vertex)
    v1: np.ndarray
    right: np.ndarray
    left: np.ndarray  # NO_SIDEDEF for one-sided lines
    front: np.ndarray  # Doom sector of the right side
    back: np.ndarray  # Doom sector of the left side, or -1
    middle: np.ndarray  # S8 name of the front middle texture

    def subset(self, rows: np.ndarray) -> _Lines:
        return _Lines(*(getattr(self, f.name)[rows] for f in fields(self)))


class _Report:
    def __init__(self, lumps: MapLumps, scale: float) -> None:
        self.lumps, self.scale = lumps, scale
        self.repairs: list[Repair] = []

    def at_vertex(self, vertex: int) -> tuple[float, float]:
        v = self.lumps.vertexes[vertex]
        return (float(v["x"]) / self.scale, float(v["y"]) / self.scale)

    def at_line(self, line: int) -> tuple[float, float]:
        linedef = self.lumps.linedefs[line]
        (ax, ay), (bx, by) = self.at_vertex(linedef["v1"]), self.at_vertex(linedef["v2"])
        return ((ax + bx) / 2, (ay + by) / 2)

    def lines(self, kind: RepairKind, ids: Iterable[int], note: str = "") -> None:
        self.repairs += [Repair(kind, (int(i),), self.at_line(int(i)), note) for i in ids]

    def add(self, repair: Repair) -> None:
        self.repairs.append(repair)


def import_map(wad: Wad, map_name: str, scale: float = UNITS_PER_METRE) -> DoomMap:
    """The map as a World (textures referenced, not yet decoded) plus its repairs.
    `scale` is map units per metre."""
    if not SCALES[0] <= scale <= SCALES[1]:
        raise WorldError(f"{wad.where} {map_name}", f"scale {scale:g} is out of range",
                         f"give {SCALES[0]:g}..{SCALES[1]:g} map units per metre")  # fmt: skip
    lumps = wad.map_lumps(map_name)
    where = f"{wad.where} {lumps.name}"
    _check_references(lumps, where)
    report = _Report(lumps, scale)
    lines, slivers = _repaired_lines(lumps, report)
    ceiling, solid = _sector_heights(lumps, lines, report)
    lines = _seal_solid_sectors(lines, lumps, ceiling, solid, report)
    sector_of_room, room_of_sector = _kept_sectors(lumps, lines, solid | slivers, report)
    if len(sector_of_room) == 0:  # an empty world would import "fine" and show nothing
        raise WorldError(where, f"has no sector with walls ({len(lumps.linedefs)} lines)",
                         "the map is empty or damaged; pick another")  # fmt: skip
    vertex_ids, inverse = np.unique(np.concatenate([lines.v0, lines.v1]), return_inverse=True)
    vertices = np.zeros(len(vertex_ids), VERTEX_DTYPE)
    vertices["x"] = lumps.vertexes["x"][vertex_ids] / scale
    vertices["y"] = lumps.vertexes["y"][vertex_ids] / scale
    side_names = _side_names(lumps, lines)
    names = _TextureNames.of(wad, lumps, side_names, sector_of_room, report)
    walls = _wall_table(lumps, lines, inverse, room_of_sector, side_names, names, scale)
    sectors = lumps.sectors[sector_of_room]
    rooms, channels = _rooms(sectors, ceiling[sector_of_room], names, scale, where)
    _report_unclosed(walls, vertex_ids, sector_of_room, report)
    world = World(
        vertices=vertices,
        walls=walls,
        rooms=rooms,
        things=empty(THING_DTYPE),
        room_names=tuple(f"sector{s}" for s in sector_of_room.tolist()),
        textures=names.textures(),
        channels=channels,
        name=f"{Path(wad.where).stem}-{lumps.name}",
    )
    world = world.with_changes(things=_spawns(lumps, world, scale, report))
    return DoomMap(
        world, tuple(report.repairs), lines.ids, sector_of_room, names.walls, names.flats
    )


def _wall_table(
    lumps: MapLumps,
    lines: _Lines,
    vertex_of_end: np.ndarray,  # compact vertex index of every v0, then every v1
    room_of_sector: np.ndarray,
    side_names: np.ndarray,
    names: _TextureNames,
    scale: float,
) -> np.ndarray:
    two_sided = lines.left != NO_SIDEDEF
    walls = empty(WALL_DTYPE, len(lines.ids))
    walls["v0"], walls["v1"] = np.split(vertex_of_end, 2)
    walls["front"] = room_of_sector[lines.front]
    walls["back"] = np.where(two_sided, room_of_sector[np.maximum(lines.back, 0)], NO_INDEX)
    walls["flags"] = _wall_flags(lumps.linedefs[lines.ids], two_sided)
    for column in SIDE_NAME_DTYPE.names:
        walls[column] = names.wall_indices(side_names[column])
    _side_offsets(walls, "front", lumps.sidedefs[lines.right], scale, np.ones_like(two_sided))
    _side_offsets(walls, "back", lumps.sidedefs[_present(lines.left)], scale, two_sided)
    return walls


def _check_references(lumps: MapLumps, where: str) -> None:
    """Indices between lumps must be in range: the WAD is corrupt otherwise."""
    linedefs, sidedefs = lumps.linedefs, lumps.sidedefs
    checks = (
        ("LINEDEFS", "vertex", linedefs["v1"], len(lumps.vertexes)),
        ("LINEDEFS", "vertex", linedefs["v2"], len(lumps.vertexes)),
        ("LINEDEFS", "sidedef", _present(linedefs["right"]), len(sidedefs)),
        ("LINEDEFS", "sidedef", _present(linedefs["left"]), len(sidedefs)),
        ("SIDEDEFS", "sector", sidedefs["sector"], len(lumps.sectors)),
    )
    for lump, target, values, count in checks:
        bad = np.flatnonzero(values >= count)
        if len(bad):
            record = "linedef" if lump == "LINEDEFS" else "sidedef"
            raise WorldError(
                f"{where} {lump}",
                f"{record} {bad[0]} refers to {target} {values[bad[0]]} of {count}",
                "the map is corrupt; rebuild it with a map editor",
            )


def _present(sidedefs: np.ndarray) -> np.ndarray:
    return np.where(sidedefs == NO_SIDEDEF, 0, sidedefs)


def _merged_vertices(lumps: MapLumps, report: _Report) -> np.ndarray:
    """Each Doom vertex's merge group, named by its lowest vertex id. Coordinates are
    integers, so within VERTEX_MERGE_DISTANCE means identical."""
    cell = 2 * VERTEX_MERGE_DISTANCE
    grid_x, grid_y = (np.round(lumps.vertexes[c] / cell).astype(np.int64) for c in "xy")
    xy = grid_x * (1 << 32) + grid_y
    _, first, group = np.unique(xy, return_index=True, return_inverse=True)
    canonical = first[group]
    used = np.zeros(len(xy), bool)
    used[lumps.linedefs["v1"]] = used[lumps.linedefs["v2"]] = True
    merged = used & (canonical != np.arange(len(xy)))
    for keeper in np.unique(canonical[merged]).tolist():
        members = np.flatnonzero(used & (canonical == keeper))
        if len(members) > 1:
            ids = tuple(members.tolist())
            report.add(Repair(RepairKind.MERGED_VERTICES, ids, report.at_vertex(keeper)))
    return canonical


def _repaired_lines(lumps: MapLumps, report: _Report) -> tuple[_Lines, np.ndarray]:
    """The lines that survive repair, and the sliver sectors their repair removed."""
    canonical = _merged_vertices(lumps, report)
    linedefs, sidedefs = lumps.linedefs, lumps.sidedefs
    ids = np.arange(len(linedefs))
    v0, v1 = canonical[linedefs["v1"]], canonical[linedefs["v2"]]
    right, left = linedefs["right"].copy(), linedefs["left"].copy()

    no_side = (right == NO_SIDEDEF) & (left == NO_SIDEDEF)
    report.lines(RepairKind.NO_SIDEDEF_LINE, np.flatnonzero(no_side))
    flip = (right == NO_SIDEDEF) & ~no_side
    report.lines(RepairKind.FLIPPED_LINE, np.flatnonzero(flip))
    v0, v1 = np.where(flip, v1, v0), np.where(flip, v0, v1)
    right, left = np.where(flip, left, right), np.where(flip, NO_SIDEDEF, left)

    zero = (v0 == v1) & ~no_side
    report.lines(RepairKind.ZERO_LENGTH_LINE, np.flatnonzero(zero))
    two_sided = left != NO_SIDEDEF
    self_ref = two_sided & ~no_side & ~zero
    self_ref &= sidedefs["sector"][_present(right)] == sidedefs["sector"][_present(left)]
    _report_self_referencing(np.flatnonzero(self_ref), lumps, report)
    keep = ~(no_side | zero | self_ref)
    duplicates = _duplicates(v0, v1, keep, report)
    slivers = _absorb_slivers(duplicates, keep, v0, v1, right, left, lumps, report)
    keep[duplicates[:, 0]] = False
    right, left = right[keep], left[keep]
    front = sidedefs["sector"][right].astype(np.int64)
    back = np.where(left != NO_SIDEDEF, sidedefs["sector"][_present(left)].astype(np.int64), -1)
    middle = sidedefs["middle"][right]
    return _Lines(ids[keep], v0[keep], v1[keep], right, left, front, back, middle), slivers


def _sector_heights(
    lumps: MapLumps, lines: _Lines, report: _Report
) -> tuple[np.ndarray, np.ndarray]:
    """(each sector's ceiling with its closed doors open, the sectors still without height).

    A door sector starts with its ceiling on its floor; used, it rises to DOOR_GAP below the
    lowest ceiling around it (P_FindLowestCeilingSurrounding). We open every door, manual or
    remote, so that the world can be walked."""
    floor = lumps.sectors["floor"].astype(np.int64)
    ceiling = lumps.sectors["ceiling"].astype(np.int64)
    portal = lines.back >= 0
    lowest = np.full(len(ceiling), np.iinfo(np.int64).max)
    np.minimum.at(lowest, lines.front[portal], ceiling[lines.back[portal]])
    np.minimum.at(lowest, lines.back[portal], ceiling[lines.front[portal]])
    specials = lumps.linedefs["special"][lines.ids]
    door = np.zeros(len(ceiling), bool)
    door[lines.back[portal & np.isin(specials, list(DOOR_SPECIALS))]] = True
    tags = lumps.linedefs["tag"][lines.ids][np.isin(specials, list(REMOTE_DOOR_SPECIALS))]
    door |= np.isin(lumps.sectors["tag"], tags[tags != 0])
    opened = door & (floor >= ceiling) & (lowest - DOOR_GAP > floor)
    ceiling = np.where(opened, lowest - DOOR_GAP, ceiling)
    touched = np.zeros(len(ceiling), bool)
    touched[lines.front] = touched[lines.back[portal]] = True
    solid = touched & (floor >= ceiling)
    for kind, sectors in ((RepairKind.OPENED_DOOR, opened), (RepairKind.SOLID_SECTOR, solid)):
        for sector in np.flatnonzero(sectors).tolist():
            line = int(np.flatnonzero((lines.front == sector) | (lines.back == sector))[0])
            note = f"floor {floor[sector]}, ceiling {lumps.sectors['ceiling'][sector]} units"
            report.add(Repair(kind, (sector,), report.at_line(int(lines.ids[line])), note))
    return ceiling, solid


def _seal_solid_sectors(
    lines: _Lines, lumps: MapLumps, ceiling: np.ndarray, solid: np.ndarray, report: _Report
) -> _Lines:
    """Remove solid sectors: a line between one and a room becomes a one-sided wall of the
    room, showing the part of the room's side that faced it; a line with no room is dropped.
    """
    front_solid = solid[lines.front]
    back_solid = np.where(lines.back >= 0, solid[np.maximum(lines.back, 0)], True)
    dropped = front_solid & back_solid
    report.lines(RepairKind.LINE_IN_SOLID, lines.ids[dropped])
    flip = front_solid & ~back_solid
    sealed = flip | (~front_solid & (lines.back >= 0) & back_solid)
    room = np.where(flip, lines.back, lines.front)
    wall = np.where(flip, lines.front, np.maximum(lines.back, 0))
    floor = lumps.sectors["floor"].astype(np.int64)
    right = np.where(flip, lines.left, lines.right)
    side = lumps.sidedefs[right]
    # The solid sector hides the room's lower part up to its floor and upper part down
    # from its ceiling; the larger one's texture becomes the wall's face.
    lower_shown = np.clip(floor[wall] - floor[room], 0, None)
    upper_shown = np.clip(ceiling[room] - ceiling[wall], 0, None)
    first, second = (np.where(lower_shown >= upper_shown, side[a], side[b]) for a, b in
                     (("lower", "upper"), ("upper", "lower")))  # fmt: skip
    sky = _sky_sectors(lumps)
    fallback = np.where(sky[room] & sky[wall], SKY_FLAT.encode(), side["middle"])
    face = np.where(_named(first), first, np.where(_named(second), second, fallback))
    sealed_lines = _Lines(
        lines.ids,
        np.where(flip, lines.v1, lines.v0),
        np.where(flip, lines.v0, lines.v1),
        right,
        np.where(sealed, NO_SIDEDEF, lines.left),
        room,
        np.where(sealed, -1, lines.back),
        np.where(sealed, face, lines.middle),
    )
    return sealed_lines.subset(~dropped)


def _sky_sectors(lumps: MapLumps) -> np.ndarray:
    return np.char.upper(lumps.sectors["ceiling_flat"]) == SKY_FLAT.encode()


def _named(raw_names: np.ndarray) -> np.ndarray:
    return (raw_names != b"") & (raw_names != NO_TEXTURE.encode())


def _report_self_referencing(lines: np.ndarray, lumps: MapLumps, report: _Report) -> None:
    for line in lines.tolist():
        linedef = lumps.linedefs[line]
        sector = int(lumps.sidedefs["sector"][linedef["right"]])
        middle = lump_name(bytes(lumps.sidedefs["middle"][linedef["right"]]))
        lost = [f"mid-texture {middle}"] if middle not in ("", NO_TEXTURE) else []
        lost += [f"special {linedef['special']}"] if linedef["special"] else []
        note = f"both sides in sector {sector}" + (f"; lost {', '.join(lost)}" if lost else "")
        report.lines(RepairKind.SELF_REFERENCING_LINE, (line,), note)


def _duplicates(v0: np.ndarray, v1: np.ndarray, keep: np.ndarray, report: _Report) -> np.ndarray:
    """(duplicate, original) rows: kept lines joining the same two vertices as an earlier
    kept line."""
    key = np.minimum(v0, v1) * (1 << 32) + np.maximum(v0, v1)
    key = np.where(keep, key, -1 - np.arange(len(key)))  # dropped lines match nothing
    _, first, group = np.unique(key, return_index=True, return_inverse=True)
    duplicate = np.flatnonzero(first[group] != np.arange(len(key)))
    pairs = np.column_stack([duplicate, first[group[duplicate]]])
    for line, kept in pairs.tolist():
        report.add(Repair(RepairKind.DUPLICATE_LINE, (line, kept), report.at_line(line)))
    return pairs


def _absorb_slivers(
    pairs: np.ndarray,
    keep: np.ndarray,
    v0: np.ndarray,
    v1: np.ndarray,
    right: np.ndarray,
    left: np.ndarray,
    lumps: MapLumps,
    report: _Report,
) -> np.ndarray:
    """Two coincident lines that are a sector's only lines enclose no area: drop the sector
    and let the kept line join the sectors outside it, taking the duplicate's outer side
    where the sliver was (in place, on v0, v1, right and left)."""
    sector = lumps.sidedefs["sector"].astype(np.int64)
    side_sectors = np.where(np.column_stack([right, left]) == NO_SIDEDEF, -1,
                            sector[_present(np.column_stack([right, left]))])  # fmt: skip
    counted = side_sectors[keep]
    lines_of = np.bincount(counted[counted >= 0], minlength=len(lumps.sectors))
    slivers = np.zeros(len(lumps.sectors), bool)
    for line, kept in pairs.tolist():
        common = set(side_sectors[line].tolist()) & set(side_sectors[kept].tolist()) - {-1}
        sliver = next((s for s in sorted(common) if lines_of[s] == 2), None)
        if sliver is None:
            continue
        outer = left[line] if side_sectors[line, 0] == sliver else right[line]
        if side_sectors[kept, 0] == sliver:
            right[kept] = outer
        else:
            left[kept] = outer
        if right[kept] == NO_SIDEDEF:
            right[kept], left[kept] = left[kept], NO_SIDEDEF
            v0[kept], v1[kept] = v1[kept], v0[kept]
        slivers[sliver] = True
        note = f"linedefs {line} and {kept} were its only sides; {kept} now replaces both"
        report.add(Repair(RepairKind.SLIVER_SECTOR, (sliver,), report.at_line(kept), note))
    return slivers


def _kept_sectors(
    lumps: MapLumps, lines: _Lines, accounted: np.ndarray, report: _Report
) -> tuple[np.ndarray, np.ndarray]:
    """(Doom sector of each room, room of each Doom sector or NO_INDEX). Sectors left without
    lines, other than those `accounted` for by earlier repairs, are reported empty."""
    touched = np.zeros(len(lumps.sectors), bool)
    touched[lines.front] = True
    touched[lines.back[lines.back >= 0]] = True
    for sector in np.flatnonzero(~touched & ~accounted).tolist():
        report.add(Repair(RepairKind.EMPTY_SECTOR, (sector,), (0.0, 0.0), "no location"))
    sector_of_room = np.flatnonzero(touched)
    room_of_sector = np.full(len(lumps.sectors), NO_INDEX, np.int32)
    room_of_sector[sector_of_room] = np.arange(len(sector_of_room))
    return sector_of_room, room_of_sector


def _wall_flags(linedefs: np.ndarray, two_sided: np.ndarray) -> np.ndarray:
    flags = np.where(np.isin(linedefs["special"], list(DOOR_SPECIALS)), int(WallFlag.DOOR), 0)
    blocking = two_sided & (linedefs["flags"] & ML_BLOCKING != 0)
    return flags | np.where(blocking, int(WallFlag.IMPASSABLE), 0)


@dataclass(frozen=True, eq=False)
class _TextureNames:
    """World texture indices for the map's wall textures (first) and flats (after them)."""

    walls: tuple[str, ...]
    flats: tuple[str, ...]
    flat_names: tuple[str, ...]  # the world's names for `flats`

    @classmethod
    def of(
        cls,
        wad: Wad,
        lumps: MapLumps,
        side_names: np.ndarray,
        sector_of_room: np.ndarray,
        report: _Report,
    ) -> _TextureNames:
        library = wad.library
        wall_names = _names(np.concatenate([side_names[c] for c in SIDE_NAME_DTYPE.names]))
        sectors = lumps.sectors[sector_of_room]
        flats = _names(np.concatenate([sectors["floor_flat"], sectors["ceiling_flat"]]))
        walls = tuple(n for n in wall_names if n not in ("", NO_TEXTURE, SKY_FLAT))
        if SKY_FLAT in wall_names and SKY_FLAT not in flats:
            flats = tuple(sorted((*flats, SKY_FLAT)))
        for name in [n for n in walls if n not in library.textures]:
            report.add(Repair(RepairKind.MISSING_TEXTURE, (), (0.0, 0.0), f"wall texture {name}"))
        for name in [n for n in flats if n not in wad.flats]:
            report.add(Repair(RepairKind.MISSING_TEXTURE, (), (0.0, 0.0), f"flat {name}"))
        renamed = tuple(n + FLAT_SUFFIX if n in library.textures else n for n in flats)
        return cls(walls, flats, renamed)

    def textures(self) -> tuple[Texture, ...]:
        return tuple(
            Texture(n, f"textures/{file_stem(n)}.png") for n in self.walls + self.flat_names
        )

    def wall_indices(self, raw_names: np.ndarray) -> np.ndarray:
        """Wall texture names to indices; the sky flat's name on a wall means sky."""
        positions = {name: i for i, name in enumerate(self.walls)}
        if SKY_FLAT in self.flats:
            positions[SKY_FLAT] = len(self.walls) + self.flats.index(SKY_FLAT)
        return _indices(raw_names, positions)

    def flat_indices(self, raw_names: np.ndarray) -> np.ndarray:
        return _indices(raw_names, {n: len(self.walls) + i for i, n in enumerate(self.flats)})


def _indices(raw_names: np.ndarray, positions: dict[str, int]) -> np.ndarray:
    unique, inverse = np.unique(raw_names, return_inverse=True)
    lookup = np.array([positions.get(lump_name(bytes(n)), NO_INDEX) for n in unique], np.int32)
    return lookup[inverse]


def _names(raw: np.ndarray) -> tuple[str, ...]:
    return tuple(sorted({lump_name(bytes(n)) for n in np.unique(raw)}))


def _side_names(lumps: MapLumps, lines: _Lines) -> np.ndarray:
    """The texture name each wall side shows (S8, "-" for none). One-sided walls show only
    their middle, as in Doom."""
    two_sided = lines.left != NO_SIDEDEF
    front, back = lumps.sidedefs[lines.right], lumps.sidedefs[_present(lines.left)]
    names = np.full(len(lines.ids), NO_TEXTURE.encode(), SIDE_NAME_DTYPE)
    names["front_middle"] = lines.middle
    for part in ("upper", "lower"):
        names[f"front_{part}"] = np.where(two_sided, front[part], names[f"front_{part}"])
    for part in ("upper", "middle", "lower"):
        names[f"back_{part}"] = np.where(two_sided, back[part], names[f"back_{part}"])
    sky = _sky_sectors(lumps)
    sky_hack = two_sided & sky[lines.front] & sky[np.maximum(lines.back, 0)]
    for column in ("front_upper", "back_upper"):
        untextured = sky_hack & ~_named(names[column])
        names[column] = np.where(untextured, SKY_FLAT.encode(), names[column])
    return names


def _side_offsets(
    walls: np.ndarray, side: str, sidedefs: np.ndarray, scale: float, present: np.ndarray
) -> None:
    walls[f"{side}_xoff"] = np.where(present, sidedefs["xoff"] / scale, 0.0)
    walls[f"{side}_yoff"] = np.where(present, sidedefs["yoff"] / scale, 0.0)


def _rooms(
    sectors: np.ndarray, ceiling: np.ndarray, names: _TextureNames, scale: float, where: str
) -> tuple[np.ndarray, tuple[Channel, ...]]:
    first_group = int(ipaddress.IPv4Address(BASE_GROUP)) + 1
    if first_group + len(sectors) > int(ipaddress.IPv4Address("239.255.255.255")):
        raise WorldError(where, f"has {len(sectors)} sectors, more than 239.255/16 has groups")
    rooms = empty(ROOM_DTYPE, len(sectors))
    rooms["floor"] = sectors["floor"] / scale
    rooms["ceiling"] = ceiling / scale
    rooms["floor_tex"] = names.flat_indices(sectors["floor_flat"])
    rooms["ceiling_tex"] = names.flat_indices(sectors["ceiling_flat"])
    rooms["light"] = np.clip(sectors["light"] / 255.0, 0.0, 1.0)
    rooms["absorption"] = DEFAULT_ABSORPTION
    rooms["channel"] = np.arange(len(sectors))
    channels = tuple(
        Channel(str(ipaddress.IPv4Address(first_group + i)), BASE_PORT) for i in range(len(sectors))
    )
    return rooms, channels


def _report_unclosed(
    walls: np.ndarray, vertex_ids: np.ndarray, sector_of_room: np.ndarray, report: _Report
) -> None:
    """A closed room enters each of its vertices as often as it leaves it, counting front
    sides v0 -> v1 and back sides v1 -> v0."""
    portal = walls["back"] != NO_INDEX
    rooms = np.concatenate([walls["front"], walls["back"][portal]]).astype(np.int64)
    tails = np.concatenate([walls["v0"], walls["v1"][portal]]).astype(np.int64)
    heads = np.concatenate([walls["v1"], walls["v0"][portal]]).astype(np.int64)
    count = len(vertex_ids)
    keys = np.concatenate([rooms * count + tails, rooms * count + heads])
    weights = np.concatenate([np.ones(len(rooms)), -np.ones(len(rooms))])
    unique, inverse = np.unique(keys, return_inverse=True)
    open_keys = unique[np.bincount(inverse, weights) != 0]
    for room in np.unique(open_keys // count).tolist():
        open_vertices = vertex_ids[open_keys[open_keys // count == room] % count]
        sector = int(sector_of_room[room])
        report.add(
            Repair(
                RepairKind.UNCLOSED_SECTOR,
                (sector, *open_vertices.tolist()),
                report.at_vertex(int(open_vertices[0])),
                f"sector {sector}'s boundary breaks off at Doom vertices "
                + ", ".join(map(str, open_vertices.tolist())),
            )
        )


def _spawns(lumps: MapLumps, world: World, scale: float, report: _Report) -> np.ndarray:
    starts = np.flatnonzero(np.isin(lumps.things["type"], list(PLAYER_STARTS)))
    things = empty(THING_DTYPE, len(starts))
    chosen = lumps.things[starts]
    things["kind"] = ThingKind.SPAWN
    things["x"], things["y"] = chosen["x"] / scale, chosen["y"] / scale
    things["angle"] = np.radians(chosen["angle"].astype(np.float64))
    if len(starts) == 0:
        return things
    compiled = compile_world(world.with_changes(textures=()))  # geometry only: no mips
    for row, thing in enumerate(starts.tolist()):
        room = compiled.room_at(float(things["x"][row]), float(things["y"][row]))
        if room == NO_INDEX:
            location = (float(things["x"][row]), float(things["y"][row]))
            report.add(Repair(RepairKind.START_OUTSIDE, (thing,), location))
        else:
            things["z"][row] = world.rooms["floor"][room]
    return things


def file_stem(name: str) -> str:
    """A file name for a texture: Doom names may hold characters file systems dislike."""
    return re.sub(r"[^A-Za-z0-9_-]", lambda m: f"^{ord(m.group()):02X}", name)


def texture_images(wad: Wad, doom_map: DoomMap) -> Iterator[tuple[str, np.ndarray]]:
    """(world texture name, RGB image) for every texture the map uses that the WAD has."""
    library = wad.library
    names = doom_map.world.texture_names
    for name in doom_map.wall_textures:
        if name in library.textures:
            yield name, library.wall_texture(name)
    for world_name, name in zip(names[len(doom_map.wall_textures) :], doom_map.flats, strict=True):
        if name in wad.flats:
            yield world_name, library.flat(name)


def write_texture(directory: Path, name: str, image: np.ndarray) -> Path:
    """`textures/NAME.png` under `directory`, or NAME-2.png (and so on) where another world's
    different NAME.png is (Freedoom's two IWADs both have a SHAWN1, not alike); an identical
    one is shared. Renamed into place whole: a killed process leaves no truncated image."""
    encoded, png = cv2.imencode(".png", np.ascontiguousarray(image[:, :, ::-1]))
    if not encoded:
        raise WorldError(f"texture {name}", "could not be encoded as PNG", "report this map")
    return write_by_content(directory / "textures", file_stem(name), ".png", png.tobytes())
