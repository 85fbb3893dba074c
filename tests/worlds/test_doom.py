"""Doom map import on Freedoom's real maps, checked against the WAD's bytes read here with
`struct`, independently of the importer."""

from __future__ import annotations

import contextlib
import importlib.util
import struct
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from worlds.doom import (
    PLAYER_STARTS,
    RepairKind,
    import_map,
    texture_images,
    write_texture,
)
from worlds.errors import WorldError
from worlds.model import NO_INDEX, ThingKind, WallFlag
from worlds.usd_store import load_textures, load_world
from worlds.wad import (
    MAX_IMAGE_SIZE,
    combine_wads,
    decode_picture,
    parse_wad,
    read_wad,
    texture_library,
)

DOOM_DIR = Path("/usr/share/games/doom")
FREEDOOM2 = DOOM_DIR / "freedoom2.wad"
FREEDOOM1 = DOOM_DIR / "freedoom1.wad"
FREEDOOM2_MAPS = [f"MAP{n:02d}" for n in range(1, 33)]
REPO = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.skipif(
    not FREEDOOM2.exists(), reason=f"{FREEDOOM2} is absent (Debian package freedoom)"
)


@dataclass(frozen=True)
class Lump:
    index: int
    name: str
    offset: int
    size: int


class RawWad:
    """The WAD as bytes plus its directory, parsed with struct for the tests' own counts."""

    def __init__(self, path: Path) -> None:
        self.data = path.read_bytes()
        ident, count, offset = struct.unpack_from("<4sii", self.data, 0)
        assert ident in (b"IWAD", b"PWAD")
        self.lumps = []
        for i in range(count):
            position, size, name = struct.unpack_from("<ii8s", self.data, offset + 16 * i)
            name = name.split(b"\0")[0].decode()
            self.lumps.append(Lump(i, name, position, size))
        self.directory_offset = offset

    def find(self, name: str, after: int = 0) -> Lump:
        return next(lump for lump in self.lumps[after:] if lump.name == name)

    def map_lump(self, map_name: str, name: str) -> Lump:
        return self.find(name, self.find(map_name).index)

    def bytes_of(self, lump: Lump) -> bytes:
        return self.data[lump.offset : lump.offset + lump.size]

    def records(self, map_name: str, name: str, layout: str) -> list[tuple]:
        return list(struct.iter_unpack(layout, self.bytes_of(self.map_lump(map_name, name))))


LINEDEF, SIDEDEF, VERTEX, THING, SECTOR = "<7H", "<hh8s8s8sH", "<hh", "<5h", "<hh8s8shHH"


@pytest.fixture(scope="module")
def raw() -> RawWad:
    return RawWad(FREEDOOM2)


@pytest.fixture(scope="module")
def wad():
    return read_wad(FREEDOOM2)


@pytest.fixture(scope="module")
def imported(wad):
    """Each map imported once for the whole module."""
    cache = {}

    def get(map_name: str):
        if map_name not in cache:
            cache[map_name] = import_map(wad, map_name)
        return cache[map_name]

    return get


def _dropped_lines(doom_map) -> set[int]:
    return {r.elements[0] for r in doom_map.repairs if r.kind.drops_line}


@pytest.mark.parametrize("map_name", FREEDOOM2_MAPS)
def test_every_freedoom2_map_imports_with_lump_counts(map_name, raw, imported):
    doom_map = imported(map_name)
    world = doom_map.world
    sectors = raw.records(map_name, "SECTORS", SECTOR)
    linedefs = raw.records(map_name, "LINEDEFS", LINEDEF)
    sidedefs = raw.records(map_name, "SIDEDEFS", SIDEDEF)
    removed_sectors = {r.elements[0] for r in doom_map.repairs if r.kind.drops_sector}
    assert len(world.rooms) == len(sectors) - len(removed_sectors)
    # Freedoom2 has no empty or sliver sectors: only sectors without height go, and every
    # room has some.
    assert all(sectors[s][0] >= sectors[s][1] for s in removed_sectors)
    assert (world.rooms["floor"] < world.rooms["ceiling"]).all()
    dropped = _dropped_lines(doom_map)
    assert len(world.walls) == len(linedefs) - len(dropped)
    # The lines this test sees as self-referencing must be among those dropped.
    self_referencing = {
        i
        for i, (_, _, _, _, _, right, left) in enumerate(linedefs)
        if left != 0xFFFF and sidedefs[right][5] == sidedefs[left][5]
    }
    assert self_referencing <= dropped
    assert not [r for r in doom_map.repairs if r.kind.is_defect]
    assert set(doom_map.linedef_of_wall.tolist()) == set(range(len(linedefs))) - dropped


@pytest.mark.parametrize("map_name", FREEDOOM2_MAPS)
def test_player_starts_become_spawn_points(map_name, raw, imported):
    world = imported(map_name).world
    starts = [t for t in raw.records(map_name, "THINGS", THING) if t[3] in PLAYER_STARTS]
    assert any(t[3] == 1 for t in starts)  # player 1 can always enter
    assert len(world.things) == len(starts)
    assert (world.things["kind"] == ThingKind.SPAWN).all()
    player1 = next(t for t in starts if t[3] == 1)
    at = np.isclose(world.things["x"] * 32, player1[0]) & np.isclose(
        world.things["y"] * 32, player1[1]
    )
    row = int(np.flatnonzero(at)[0])
    assert np.degrees(world.things["angle"][row]) == pytest.approx(player1[2], abs=1e-4)
    assert world.things["z"][row] in world.rooms["floor"]


def test_walls_keep_doom_geometry_and_sides(raw, imported):
    doom_map = imported("MAP01")
    world = doom_map.world
    vertices = raw.records("MAP01", "VERTEXES", VERTEX)
    linedefs = raw.records("MAP01", "LINEDEFS", LINEDEF)
    sidedefs = raw.records("MAP01", "SIDEDEFS", SIDEDEF)
    sectors = raw.records("MAP01", "SECTORS", SECTOR)
    start, end = world.wall_points()
    for wall in range(0, len(world.walls), 7):
        v1, v2, *_, right, left = linedefs[doom_map.linedef_of_wall[wall]]
        if any(
            sectors[sidedefs[s][5]][0] >= sectors[sidedefs[s][5]][1]
            for s in (right, left)
            if s != 0xFFFF
        ):
            continue  # a door or a sealed sector: tested below
        assert tuple(start[wall] * 32) == vertices[v1]
        assert tuple(end[wall] * 32) == vertices[v2]
        room_sector = doom_map.sector_of_room
        assert room_sector[world.walls["front"][wall]] == sidedefs[right][5]
        if left == 0xFFFF:
            assert world.walls["back"][wall] == NO_INDEX
        else:
            assert room_sector[world.walls["back"][wall]] == sidedefs[left][5]
        middle = sidedefs[right][4].split(b"\0")[0].decode()
        index = world.walls["front_middle"][wall]
        assert (world.textures[index].name if index != NO_INDEX else "-") == middle
        assert world.walls["front_xoff"][wall] * 32 == pytest.approx(sidedefs[right][0])


def test_closed_doors_open_to_their_lowest_neighbour_ceiling(raw, imported):
    doom_map = imported("MAP01")
    linedefs = raw.records("MAP01", "LINEDEFS", LINEDEF)
    sidedefs = raw.records("MAP01", "SIDEDEFS", SIDEDEF)
    sectors = raw.records("MAP01", "SECTORS", SECTOR)
    room_of = {int(s): r for r, s in enumerate(doom_map.sector_of_room)}
    manual = (1, 26, 27, 28, 31, 32, 33, 34, 117, 118)  # the DR and D1 specials
    doors = {sidedefs[ld[6]][5] for ld in linedefs if ld[3] in manual and ld[6] != 0xFFFF}
    closed = [d for d in doors if sectors[d][0] == sectors[d][1]]
    assert closed
    for door in closed:
        neighbours = {
            sidedefs[ld[5] if sidedefs[ld[6]][5] == door else ld[6]][5]
            for ld in linedefs
            if ld[6] != 0xFFFF and door in (sidedefs[ld[5]][5], sidedefs[ld[6]][5])
        } - {door}
        expected = min(sectors[n][1] for n in neighbours) - 4
        assert doom_map.world.rooms["ceiling"][room_of[door]] * 32 == expected
    door_walls = doom_map.world.walls["flags"] & WallFlag.DOOR != 0
    door_lines = {i for i, ld in enumerate(linedefs) if ld[3] in manual}
    assert set(doom_map.linedef_of_wall[door_walls].tolist()) == door_lines


def test_sealed_sectors_leave_one_sided_walls_facing_rooms(raw, imported):
    doom_map = imported("MAP12")
    solid = {r.elements[0] for r in doom_map.repairs if r.kind is RepairKind.SOLID_SECTOR}
    assert solid
    linedefs = raw.records("MAP12", "LINEDEFS", LINEDEF)
    sidedefs = raw.records("MAP12", "SIDEDEFS", SIDEDEF)
    world = doom_map.world
    for wall, line in enumerate(doom_map.linedef_of_wall.tolist()):
        _, _, *_, right, left = linedefs[line]
        sides = {sidedefs[right][5]} | ({sidedefs[left][5]} if left != 0xFFFF else set())
        if sides & solid:
            assert world.walls["back"][wall] == NO_INDEX
            assert doom_map.sector_of_room[world.walls["front"][wall]] in sides - solid


def test_untextured_uppers_between_sky_sectors_show_sky(raw, imported):
    doom_map = imported("MAP06")
    linedefs = raw.records("MAP06", "LINEDEFS", LINEDEF)
    sidedefs = raw.records("MAP06", "SIDEDEFS", SIDEDEF)
    sectors = raw.records("MAP06", "SECTORS", SECTOR)
    wall_of = {line: w for w, line in enumerate(doom_map.linedef_of_wall.tolist())}
    world = doom_map.world
    checked = 0
    for line, (*_, right, left) in enumerate(linedefs):
        if left == 0xFFFF or line not in wall_of:
            continue
        front, back = (sectors[sidedefs[s][5]] for s in (right, left))
        open_rooms = front[0] < front[1] and back[0] < back[1]
        both_sky = front[3].rstrip(b"\0") == back[3].rstrip(b"\0") == b"F_SKY1"
        if open_rooms and both_sky and sidedefs[right][2].rstrip(b"\0") == b"-":
            upper = world.walls["front_upper"][wall_of[line]]
            assert world.textures[upper].name == "F_SKY1"
            checked += 1
    assert checked


def _texture_directory(raw: RawWad) -> dict[str, tuple[int, int, list[tuple]]]:
    """TEXTURE1 parsed here: name -> (width, height, [(x, y, patch number), ...])."""
    lump = raw.bytes_of(raw.find("TEXTURE1"))
    (count,) = struct.unpack_from("<i", lump, 0)
    textures = {}
    for (offset,) in struct.iter_unpack("<i", lump[4 : 4 + 4 * count]):
        name, _, width, height, _, patches = struct.unpack_from("<8sihhih", lump, offset)
        placements = [
            struct.unpack_from("<hhh", lump, offset + 22 + 10 * i)[:3] for i in range(patches)
        ]
        textures[name.split(b"\0")[0].decode()] = (width, height, placements)
    return textures


def _picture_rgb(raw: RawWad, patch: bytes) -> tuple[np.ndarray, np.ndarray]:
    """A patch decoded post by post from the format's description, through PLAYPAL."""
    palette = np.frombuffer(raw.bytes_of(raw.find("PLAYPAL"))[:768], np.uint8).reshape(256, 3)
    width, height = struct.unpack_from("<HH", patch, 0)
    image = np.zeros((height, width, 3), np.uint8)
    covered = np.zeros((height, width), bool)
    for x in range(width):
        (position,) = struct.unpack_from("<I", patch, 8 + 4 * x)
        while patch[position] != 0xFF:
            top, length = patch[position], patch[position + 1]
            column = patch[position + 3 : position + 3 + length]
            image[top : top + length, x] = palette[list(column)]
            covered[top : top + length, x] = True
            position += length + 4
    return image, covered


def test_single_patch_textures_equal_their_patch_through_playpal(raw, wad):
    textures = _texture_directory(raw)
    pnames = raw.bytes_of(raw.find("PNAMES"))
    checked = 0
    for name, (width, height, placements) in textures.items():
        if len(placements) != 1 or placements[0][:2] != (0, 0):
            continue
        patch_name = pnames[4 + 8 * placements[0][2] : 12 + 8 * placements[0][2]]
        patch = raw.bytes_of(raw.find(patch_name.split(b"\0")[0].decode().upper()))
        if struct.unpack_from("<HH", patch, 0) != (width, height):
            continue
        expected, covered = _picture_rgb(raw, patch)
        actual = wad.library.wall_texture(name)
        assert (actual[covered] == expected[covered]).all(), name
        assert (actual[~covered] == 0).all(), name  # uncovered texels are the black fill
        checked += 1
        if checked == 25:
            break
    assert checked == 25


def test_map_textures_have_declared_sizes_and_flats_are_palette_lookups(raw, wad, imported):
    doom_map = imported("MAP12")
    declared = _texture_directory(raw)
    palette = np.frombuffer(raw.bytes_of(raw.find("PLAYPAL"))[:768], np.uint8).reshape(256, 3)
    images = dict(texture_images(wad, doom_map))
    assert set(images) == set(doom_map.world.texture_names)
    for name in doom_map.wall_textures:
        if name in declared:  # the rest are TEXTURE2's
            assert images[name].shape == (declared[name][1], declared[name][0], 3)
    flats_start = raw.find("F_START").index
    for world_name, flat in zip(
        doom_map.world.texture_names[len(doom_map.wall_textures) :], doom_map.flats, strict=True
    ):
        pixels = np.frombuffer(raw.bytes_of(raw.find(flat, flats_start)), np.uint8)
        assert (images[world_name] == palette[pixels].reshape(64, 64, 3)).all()


def test_flat_sharing_a_wall_texture_name_is_renamed(imported):
    names = imported("MAP12").world.texture_names
    assert "STEP1" in names and "STEP1_FLAT" in names  # Freedoom has both, MAP12 uses both
    assert "F_SKY1" in names


def test_texture_png_round_trips(tmp_path, wad, imported):
    name, image = next(texture_images(wad, imported("MAP01")))
    path = write_texture(tmp_path, name, image)
    assert path == tmp_path / "textures" / f"{name}.png"
    assert (cv2.imread(str(path))[:, :, ::-1] == image).all()
    assert list(path.parent.iterdir()) == [path]  # written beside, renamed, nothing left over


def test_a_different_texture_of_the_same_name_is_never_overwritten(tmp_path, wad, imported):
    name, image = next(texture_images(wad, imported("MAP01")))
    theirs = tmp_path / "textures" / f"{name}.png"
    theirs.parent.mkdir()
    other = 255 - image  # another world's image of that name, written as the importer would
    cv2.imwrite(str(theirs), np.ascontiguousarray(other[:, :, ::-1]))
    before = theirs.read_bytes()
    ours = write_texture(tmp_path, name, image)
    assert ours == theirs.with_name(f"{name}-2.png") and theirs.read_bytes() == before
    assert (cv2.imread(str(ours))[:, :, ::-1] == image).all()
    assert write_texture(tmp_path, name, image) == ours  # identical: shared, not a third
    assert write_texture(tmp_path, name, other) == theirs  # theirs, identical: shared too
    assert sorted(theirs.parent.iterdir()) == sorted([theirs, ours])  # nothing left beside


def test_a_texture_the_wad_lacks_gets_a_placeholder_not_another_worlds_image(raw, tmp_path):
    data = bytearray(raw.data)
    sidedefs = raw.map_lump("MAP30", "SIDEDEFS").offset
    x, y, upper, lower, _, sector = struct.unpack_from(SIDEDEF, data, sidedefs)
    struct.pack_into(SIDEDEF, data, sidedefs, x, y, upper, lower, b"NOSUCHTX", sector)
    wad = tmp_path / "lacking.wad"
    wad.write_bytes(bytes(data))
    stranger = np.full((8, 8, 3), (0, 0, 255), np.uint8)  # another world's NOSUCHTX.png
    (tmp_path / "textures").mkdir()
    cv2.imwrite(str(tmp_path / "textures" / "NOSUCHTX.png"), stranger)
    out = tmp_path / "o.usda"
    result = _cli(str(wad), "MAP30", "-o", str(out))
    assert result.returncode == 0, result.stderr
    assert "wall texture NOSUCHTX" in result.stdout  # reported as a repair
    world = load_world(out)
    (texture,) = [t for t in world.textures if t.name == "NOSUCHTX"]
    assert texture.path == ""
    images = load_textures(world, out)
    assert "NOSUCHTX" not in images and len(images) == len(world.textures) - 1


def test_channels_are_sequential_admin_scoped_groups(imported):
    world = imported("MAP01").world
    assert len(world.channels) == len(world.rooms)
    assert world.channels[0].group == "239.255.1.1"
    assert world.channels[-1].group == f"239.255.1.{len(world.rooms)}"
    assert all(c.is_valid() for c in world.channels)


@pytest.mark.parametrize("map_name", FREEDOOM2_MAPS)
def test_every_freedoom2_map_validates(map_name, imported):
    if importlib.util.find_spec("worlds.validate") is None:
        pytest.skip("worlds.validate is not written yet")
    from worlds.validate import validate

    errors = [f for f in validate(imported(map_name).world) if f.severity.value == "error"]
    assert not errors, errors[:5]


def test_sliver_sector_between_coincident_lines_is_absorbed():
    """Freedoom1 E3M6: linedefs 845 and 863 join the same vertices and are sector 110's only
    sides, so 110 encloses nothing; 845 must come out joining 863's outer sector to 109."""
    if not FREEDOOM1.exists():
        pytest.skip(f"{FREEDOOM1} is absent")
    raw1 = RawWad(FREEDOOM1)
    linedefs = raw1.records("E3M6", "LINEDEFS", LINEDEF)
    sidedefs = raw1.records("E3M6", "SIDEDEFS", SIDEDEF)
    sector_sides = {
        i: {sidedefs[s][5] for s in ld[5:] if s != 0xFFFF} for i, ld in enumerate(linedefs)
    }
    sliver_lines = [i for i, sides in sector_sides.items() if 110 in sides]
    assert sliver_lines == [845, 863]
    doom_map = import_map(read_wad(FREEDOOM1), "E3M6")
    kinds = {r.kind: r.elements for r in doom_map.repairs}
    assert kinds[RepairKind.SLIVER_SECTOR] == (110,)
    assert kinds[RepairKind.DUPLICATE_LINE] == (863, 845)
    assert not [r for r in doom_map.repairs if r.kind.is_defect]
    wall = int(np.flatnonzero(doom_map.linedef_of_wall == 845)[0])
    world = doom_map.world
    joined = {doom_map.sector_of_room[world.walls[side][wall]] for side in ("front", "back")}
    assert joined == (sector_sides[845] | sector_sides[863]) - {110}


def test_every_freedoom1_map_validates():
    if not FREEDOOM1.exists() or importlib.util.find_spec("worlds.validate") is None:
        pytest.skip("needs freedoom1.wad and worlds.validate")
    from worlds.validate import validate

    wad = read_wad(FREEDOOM1)
    for map_name in wad.map_names():
        findings = validate(import_map(wad, map_name).world)
        assert not [f for f in findings if f.severity.value == "error"], map_name


def _pwad(lumps: list[tuple[str, bytes]]) -> bytes:
    """A PWAD holding `lumps`, built here from the format's description."""
    body = b"".join(data for _, data in lumps)
    directory, offset = b"", 12
    for name, data in lumps:
        directory += struct.pack("<ii8s", offset, len(data), name.encode())
        offset += len(data)
    return struct.pack("<4sii", b"PWAD", len(lumps), 12 + len(body)) + body + directory


def _overdrawn_texture_pwad(side: int, placements: int) -> bytes:
    """PNAMES, TEXTURE1 and one patch: a side x side texture made of `placements` copies of
    a side x side patch (each column one texel), as a WAD built to stall an importer is."""
    patch = struct.pack("<HHhh", side, side, 0, 0) + struct.pack(
        f"<{side}I", *[8 + 4 * side] * side
    )
    patch += bytes([0, 1, 0, 5, 0, 0xFF])  # every column: one post of one texel, then the end
    entry = b"OVERDRAW" + struct.pack("<ihhih", 0, side, side, 0, placements)
    entry += struct.pack("<hhhhh", 0, 0, 0, 1, 0) * placements
    texture1 = struct.pack("<ii", 1, 8) + entry
    pnames = struct.pack("<i", 1) + b"BIGP".ljust(8, b"\0")
    return _pwad([("PNAMES", pnames), ("TEXTURE1", texture1), ("P_START", b""),
                  ("BIGP", patch), ("P_END", b"")])  # fmt: skip


@pytest.mark.parametrize(("placements", "refused"), [(4, False), (5, True), (32767, True)])
def test_a_texture_painted_over_and_over_is_refused_before_it_stalls(tmp_path, placements, refused):
    """32,767 patches of 4096x4096 on one texture kept import-doom busy for hours."""
    pwad = tmp_path / "overdraw.wad"
    pwad.write_bytes(_overdrawn_texture_pwad(MAX_IMAGE_SIZE, placements))
    library = texture_library(combine_wads([read_wad(FREEDOOM2), read_wad(pwad)]))
    if not refused:  # four full overdraws of the largest canvas still composite
        assert library.wall_indices("OVERDRAW")[0, 0] == 5
        return
    with pytest.raises(WorldError, match=r"TEXTURE OVERDRAW: its \d+ patches paint over"):
        library.wall_indices("OVERDRAW")


def _map30_as_map01(raw: RawWad, path: Path, emptied: str = "") -> Path:
    """A PWAD of one map, MAP30's lumps under the name MAP01 (the one named `emptied` with
    no records), and nothing else."""
    marker = raw.find("MAP30").index
    map_lumps = [("MAP01", b"")] + [
        (lump.name, b"" if lump.name == emptied else raw.bytes_of(lump))
        for lump in raw.lumps[marker + 1 : marker + 11]
    ]
    path.write_bytes(_pwad(map_lumps))
    return path


def test_pwad_map_over_the_iwad_imports_like_the_original(raw, imported, tmp_path):
    pwad = _map30_as_map01(raw, tmp_path / "map30-as-map01.wad")
    combined = combine_wads([read_wad(FREEDOOM2), read_wad(pwad)])
    doom_map = import_map(combined, "MAP01")
    original = imported("MAP30")
    assert (doom_map.world.walls == original.world.walls).all()
    assert dict(texture_images(combined, doom_map)).keys() == set(original.world.texture_names)
    if importlib.util.find_spec("worlds.usd_store") is not None:  # the CLI can save
        out = tmp_path / "o.usda"
        result = _cli(str(pwad), "MAP01", "--iwad", str(FREEDOOM2), "-o", str(out))
        assert result.returncode == 0, result.stderr
        assert f"{len(original.world.walls)} walls" in result.stdout


def test_a_pwad_without_its_iwad_is_told_to_pass_one(raw, tmp_path):
    pwad = _map30_as_map01(raw, tmp_path / "map-only.wad")
    result = _cli(str(pwad), "MAP01", "-o", str(tmp_path / "w.usda"))
    assert result.returncode == 2 and "--iwad freedoom2.wad" in result.stderr, result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "w.usda").exists()


def test_a_map_without_lines_is_refused_not_imported_empty(raw, tmp_path):
    pwad = _map30_as_map01(raw, tmp_path / "no-lines.wad", emptied="LINEDEFS")
    result = _cli(str(pwad), "MAP01", "--iwad", str(FREEDOOM2), "-o", str(tmp_path / "w.usda"))
    assert result.returncode == 2 and "has no sector with walls (0 lines)" in result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "w.usda").exists()


def test_freedoom1_episode_names_import():
    if not FREEDOOM1.exists():
        pytest.skip(f"{FREEDOOM1} is absent")
    wad = read_wad(FREEDOOM1)
    assert wad.map_names()[:2] == ("E1M1", "E1M2")
    doom_map = import_map(wad, "E1M1")
    # Deathmatch start 162 sits level with a vertex where two walls meet: room lookup must
    # pick the wall nearer just above the ray, or the start falls outside every room.
    assert not [r for r in doom_map.repairs if r.kind.is_defect]
    things = RawWad(FREEDOOM1).records("E1M1", "THINGS", THING)
    assert len(doom_map.world.things) == sum(t[3] in PLAYER_STARTS for t in things)


# Repairs: edit MAP30's records in a copy of the WAD and check each is found.


def _edited_linedef(raw: RawWad, index: int, values) -> bytes:
    data = bytearray(raw.data)
    struct.pack_into(LINEDEF, data, raw.map_lump("MAP30", "LINEDEFS").offset + 14 * index, *values)
    return bytes(data)


def test_coincident_vertex_is_merged(raw, imported):
    vertices = raw.records("MAP30", "VERTEXES", VERTEX)
    linedefs = raw.records("MAP30", "LINEDEFS", LINEDEF)
    used = {v for line in linedefs for v in line[:2]}
    spare = next(i for i in range(len(vertices)) if i not in used)  # a node builder's vertex
    data = bytearray(raw.data)
    struct.pack_into("<hh", data, raw.map_lump("MAP30", "VERTEXES").offset + 4 * spare,
                     *vertices[linedefs[0][1]])  # fmt: skip
    struct.pack_into("<H", data, raw.map_lump("MAP30", "LINEDEFS").offset + 2, spare)
    doom_map = import_map(parse_wad(bytes(data), "edited"), "MAP30")
    merges = [r for r in doom_map.repairs if r.kind is RepairKind.MERGED_VERTICES]
    assert [set(r.elements) for r in merges] == [{linedefs[0][1], spare}]
    original = imported("MAP30").world
    assert len(doom_map.world.vertices) == len(original.vertices)
    assert (doom_map.world.walls == original.walls).all()


def test_zero_length_line_is_dropped_and_its_sectors_reported_open(raw):
    linedefs = raw.records("MAP30", "LINEDEFS", LINEDEF)
    sidedefs = raw.records("MAP30", "SIDEDEFS", SIDEDEF)
    line = next(i for i, ld in enumerate(linedefs) if ld[6] == 0xFFFF)
    v1, _, *rest = linedefs[line]
    data = _edited_linedef(raw, line, (v1, v1, *rest))
    doom_map = import_map(parse_wad(data, "edited"), "MAP30")
    assert _dropped_lines(doom_map) == {line}
    kinds = {r.kind for r in doom_map.repairs}
    assert RepairKind.ZERO_LENGTH_LINE in kinds
    unclosed = [r for r in doom_map.repairs if r.kind is RepairKind.UNCLOSED_SECTOR]
    assert [r.elements[0] for r in unclosed] == [sidedefs[linedefs[line][5]][5]]
    assert set(unclosed[0].elements[1:]) == set(linedefs[line][:2])


@settings(max_examples=25, deadline=None)
@given(st.data())
def test_collapsed_lines_are_dropped_and_exactly_their_sectors_reported_open(raw, data):
    """Collapse one-sided lines of a few open sectors (one line each, so no whole loop goes)
    to a point: those lines go, and exactly their sectors are reported unclosed at the lines'
    end vertices."""
    linedefs = raw.records("MAP30", "LINEDEFS", LINEDEF)
    sidedefs = raw.records("MAP30", "SIDEDEFS", SIDEDEF)
    sectors = raw.records("MAP30", "SECTORS", SECTOR)
    lines_of: dict[int, list[int]] = {}
    for i, ld in enumerate(linedefs):
        sector = sidedefs[ld[5]][5]
        if ld[6] == 0xFFFF and sectors[sector][0] < sectors[sector][1]:
            lines_of.setdefault(sector, []).append(i)
    picked = data.draw(st.sets(st.sampled_from(sorted(lines_of)), min_size=1, max_size=4))
    chosen = {data.draw(st.sampled_from(lines_of[sector])) for sector in sorted(picked)}
    edited = bytearray(raw.data)
    offset = raw.map_lump("MAP30", "LINEDEFS").offset
    for line in chosen:
        struct.pack_into("<H", edited, offset + 14 * line + 2, linedefs[line][0])
    doom_map = import_map(parse_wad(bytes(edited), "edited"), "MAP30")
    zero = {r.elements[0] for r in doom_map.repairs if r.kind is RepairKind.ZERO_LENGTH_LINE}
    assert zero == chosen
    unclosed = [r for r in doom_map.repairs if r.kind is RepairKind.UNCLOSED_SECTOR]
    assert {r.elements[0] for r in unclosed} == {sidedefs[linedefs[i][5]][5] for i in chosen}
    vertices = raw.records("MAP30", "VERTEXES", VERTEX)
    ends = {vertices[v] for i in chosen for v in linedefs[i][:2]}
    assert {vertices[v] for r in unclosed for v in r.elements[1:]} <= ends


def test_line_with_only_a_left_side_is_flipped(raw, imported):
    linedefs = raw.records("MAP30", "LINEDEFS", LINEDEF)
    line = next(i for i, ld in enumerate(linedefs) if ld[6] == 0xFFFF)
    v1, v2, flags, special, tag, right, _ = linedefs[line]
    data = _edited_linedef(raw, line,
                   (v2, v1, flags, special, tag, 0xFFFF, right))  # fmt: skip
    doom_map = import_map(parse_wad(data, "edited"), "MAP30")
    added = set(doom_map.repairs) - set(imported("MAP30").repairs)
    assert [(r.kind, r.elements) for r in added] == [(RepairKind.FLIPPED_LINE, (line,))]
    assert (doom_map.world.walls == imported("MAP30").world.walls).all()


def test_duplicate_line_is_dropped(raw):
    linedefs = raw.records("MAP30", "LINEDEFS", LINEDEF)
    data = _edited_linedef(raw, 1, linedefs[0])
    doom_map = import_map(parse_wad(data, "edited"), "MAP30")
    duplicates = [r for r in doom_map.repairs if r.kind is RepairKind.DUPLICATE_LINE]
    assert [r.elements for r in duplicates] == [(1, 0)]


# Broken WADs: always a WorldError that names the lump.


def _last_used_vertex(raw: RawWad) -> int:
    return max(v for line in raw.records("MAP30", "LINEDEFS", LINEDEF) for v in line[:2])


def _with_lump_size(raw: RawWad, lump: Lump, size: int) -> bytes:
    data = bytearray(raw.data)
    struct.pack_into("<i", data, raw.directory_offset + 16 * lump.index + 4, size)
    return bytes(data)


@pytest.mark.parametrize("length", [0, 7, 12, 5000, 28_485_760, -1])
def test_truncated_wad_is_a_world_error(raw, length):
    with pytest.raises(WorldError, match=r"too short|does not fit|truncated"):
        parse_wad(raw.data[:length], "cut.wad")


@pytest.mark.parametrize(
    ("lump", "size", "message"),
    [
        ("LINEDEFS", lambda raw, lump: lump.size - 3, "LINEDEFS.*whole number of 14-byte"),
        ("SIDEDEFS", lambda raw, lump: 10**9, "SIDEDEFS.*past the end"),
        ("VERTEXES", lambda raw, lump: 4 * _last_used_vertex(raw), "LINEDEFS.*refers to vertex"),
        ("SECTORS", lambda raw, lump: 26 * 10, "SIDEDEFS.*refers to sector"),
    ],
)
def test_damaged_map_lump_is_a_world_error(raw, lump, size, message):
    target = raw.map_lump("MAP30", lump)
    data = _with_lump_size(raw, target, size(raw, target))
    with pytest.raises(WorldError, match=message):
        import_map(parse_wad(data, "bad.wad"), "MAP30")


def test_damaged_texture_lumps_are_world_errors(raw):
    pnames = raw.find("PNAMES")
    data = bytearray(raw.data)
    struct.pack_into("<i", data, pnames.offset, 10**6)
    with pytest.raises(WorldError, match="PNAMES"):
        import_map(parse_wad(bytes(data), "bad.wad"), "MAP30")
    texture1 = raw.find("TEXTURE1")
    data = _with_lump_size(raw, texture1, 100)
    with pytest.raises(WorldError, match="TEXTURE1"):
        import_map(parse_wad(data, "bad.wad"), "MAP30")


def test_random_corruption_gives_a_map_or_a_world_error(raw):
    """Flip bytes inside the lumps a MAP30 import reads; never another exception type."""
    rng = np.random.default_rng(30)
    marker = raw.find("MAP30").index
    lumps = [raw.map_lump("MAP30", n) for n in ("THINGS", "LINEDEFS", "SIDEDEFS", "VERTEXES")]
    lumps += [raw.map_lump("MAP30", "SECTORS"), raw.find("PNAMES"), raw.find("TEXTURE1")]
    patches, flats = raw.find("P_START").index, raw.find("F_START").index
    lumps += raw.lumps[patches + 2 : patches + 22] + raw.lumps[flats + 2 : flats + 12]
    outcomes = {"map": 0, "error": 0}
    for _ in range(60):
        data = np.frombuffer(raw.data, np.uint8).copy()
        for lump in rng.choice(len(lumps), 3).tolist():
            target = lumps[lump]
            position = target.offset + rng.integers(0, max(target.size, 1), 8)
            data[position] = rng.integers(0, 256, 8)
        if rng.random() < 0.3:  # and sometimes a directory entry
            entry = raw.directory_offset + 16 * int(rng.integers(marker, marker + 11))
            data[entry + int(rng.integers(0, 8))] = int(rng.integers(0, 256))
        try:
            wad = parse_wad(data.tobytes(), "fuzzed.wad")
            doom_map = import_map(wad, "MAP30")
            dict(texture_images(wad, doom_map))
            outcomes["map"] += 1
        except WorldError:
            outcomes["error"] += 1
    assert outcomes["error"] > 0 and outcomes["map"] > 0, outcomes


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_picture_decoder_takes_any_bytes(data):
    try:
        pixels = decode_picture(data, "fuzz")
    except WorldError:
        return
    assert pixels.ndim == 2 and pixels.dtype == np.int16


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_wad_directory_parser_takes_any_bytes(data):
    try:
        wad = parse_wad(b"PWAD" + data, "fuzz")
    except WorldError:
        return
    for name in wad.map_names():
        with contextlib.suppress(WorldError):
            import_map(wad, name)


# The command line.


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "tools.world_cli", "import-doom", *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )


@pytest.mark.parametrize(
    "args",
    [
        (str(FREEDOOM2), "MAP99"),
        ("/nonexistent.wad", "MAP01"),
        (str(REPO / "pyproject.toml"), "MAP01"),
        (str(FREEDOOM2), "MAP01", "--scale", "-1"),
    ],
)
def test_cli_bad_input_exits_2_with_one_line(tmp_path, args):
    result = _cli(*args, "-o", str(tmp_path / "out.usda"))
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr


def test_cli_imports_a_map(tmp_path, raw):
    if importlib.util.find_spec("worlds.usd_store") is None:
        pytest.skip("worlds.usd_store is not written yet")
    from worlds.usd_store import load_world

    out = tmp_path / "map07.usda"
    result = _cli(str(FREEDOOM2), "MAP07", "-o", str(out))
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    world = load_world(out)
    sectors = raw.records("MAP07", "SECTORS", SECTOR)
    assert len(world.rooms) <= len(sectors)
    assert len(world.walls) <= raw.map_lump("MAP07", "LINEDEFS").size // 14
    assert f"{len(world.rooms)} rooms" in result.stdout
    pngs = {p.stem for p in (tmp_path / "textures").glob("*.png")}
    assert pngs == set(world.texture_names)
