"""worlds.mesh_import and `cuvr-world import-mesh` on buildings made here with manifold3d (the
expected rooms and walls come from the boxes that made them) and on a real scan nobody here
made."""

from __future__ import annotations

import os
import pty
import re
import subprocess
import sys
from pathlib import Path

import manifold3d
import numpy as np
import pytest
import shapely
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from tools.world_cli import main
from worlds import mesh_import
from worlds.errors import WorldError
from worlds.geometry import room_polygons
from worlds.mesh_import import NoteKind
from worlds.model import NO_INDEX, World
from worlds.usd_store import load_world
from worlds.validate import SAFE_COORDINATE, has_errors, validate

REPO = Path(__file__).parents[2]
WALL = 0.2  # metres of wall between and around rooms
SLAB = 0.3  # metres of floor between storeys
HEIGHT = 3.0  # metres from floor to ceiling
# Real models from Debian's opencv-doc: a range scan (open surfaces) and the Stanford bunny.
OPENCV_DATA = Path("/usr/share/doc/opencv-doc/examples")
SCAN = OPENCV_DATA / "surface_matching" / "data" / "rs1_normals.ply"
BUNNY = OPENCV_DATA / "viz" / "data" / "bunny.ply"


def box(x0: float, y0: float, z0: float, x1: float, y1: float, z1: float) -> manifold3d.Manifold:
    return manifold3d.Manifold.cube((x1 - x0, y1 - y0, z1 - z0)).translate((x0, y0, z0))


def cavity(plan: shapely.Polygon, z0: float, z1: float) -> manifold3d.Manifold:
    """The free space of a room: its plan extruded from its floor to its ceiling."""
    ring = shapely.orient_polygons(plan).exterior  # manifold3d wants outlines anticlockwise
    section = manifold3d.CrossSection([np.asarray(ring.coords)[:-1]])
    return section.extrude(z1 - z0).translate((0.0, 0.0, z0))


def building(storeys: list[list[shapely.Polygon]], cuts: list[manifold3d.Manifold]):
    """A block around the rooms of each storey (storey k's floor at k (HEIGHT + SLAB)), minus
    the rooms and the cut-outs, as a trimesh."""
    plans = shapely.union_all([p for rooms in storeys for p in rooms])
    x0, y0, x1, y1 = plans.bounds
    top = len(storeys) * (HEIGHT + SLAB)
    solid = box(x0 - WALL, y0 - WALL, -SLAB, x1 + WALL, y1 + WALL, top - SLAB + WALL)
    for k, rooms in enumerate(storeys):
        level = k * (HEIGHT + SLAB)
        for plan in rooms:
            solid = solid - cavity(plan, level, level + HEIGHT)
    for cut in cuts:
        solid = solid - cut
    mesh = solid.to_mesh()
    return trimesh.Trimesh(mesh.vert_properties[:, :3], mesh.tri_verts)


def rect(x0: float, y0: float, x1: float, y1: float) -> shapely.Polygon:
    return shapely.box(x0, y0, x1, y1)


def lines(world: World, which: np.ndarray) -> shapely.MultiLineString:
    start, end = world.wall_points()
    return shapely.union_all(shapely.linestrings(np.stack([start[which], end[which]], axis=1)))


def assert_same_lines(found: shapely.Geometry, expected: shapely.Geometry, tol=2e-3) -> None:
    assert found.length == pytest.approx(expected.length, abs=10 * tol)
    assert shapely.hausdorff_distance(found, expected) < tol


def assert_same_area(found: shapely.Geometry, expected: shapely.Geometry, tol=1e-3) -> None:
    assert shapely.symmetric_difference(found, expected).area < tol * max(expected.length, 1.0)


def rooms_named(world: World, part: str) -> list[int]:
    return [i for i, name in enumerate(world.room_names) if part in name]


def plan_of(world: World, rooms: list[int], offset: float = 0.0) -> shapely.Geometry:
    polygons = room_polygons(world)
    return shapely.affinity.translate(shapely.union_all([polygons[i] for i in rooms]), -offset)


def test_two_rooms_and_the_door_cut_between_them():
    left, right = rect(0, 0, 3.9, 4), rect(3.9 + WALL, 0, 8, 4)
    door = box(3.8, 1.5, 0, 4.2, 2.4, 2.0)
    result = mesh_import.import_model(mesh_import.model_of([building([[left, right]], [door])]))
    world = result.world
    assert not has_errors(result.findings)
    assert [s.rooms for s in result.storeys] == [2] and [s.doorways for s in result.storeys] == [1]
    rooms, doorways = rooms_named(world, "_room"), rooms_named(world, "_door")
    found = sorted((room_polygons(world)[i] for i in rooms), key=lambda p: p.bounds[0])
    for polygon, expected in zip(found, (left, right), strict=True):
        assert_same_area(polygon, expected)
    assert_same_area(plan_of(world, doorways), rect(3.9, 1.5, 3.9 + WALL, 2.4))
    np.testing.assert_allclose(world.rooms["floor"], 0.0, atol=1e-6)
    np.testing.assert_allclose(world.rooms["ceiling"][rooms], HEIGHT, atol=1e-6)
    np.testing.assert_allclose(world.rooms["ceiling"][doorways], 2.0, atol=1e-6)
    # The portals are the door's two faces; every other wall lies on the rooms' outline.
    portal = world.walls["back"] != NO_INDEX
    faces = shapely.MultiLineString([[(x, 1.5), (x, 2.4)] for x in (3.9, 3.9 + WALL)])
    assert_same_lines(lines(world, portal), faces)
    outline = shapely.union_all([left, right, rect(3.9, 1.5, 3.9 + WALL, 2.4)]).boundary
    assert_same_lines(lines(world, ~portal), outline)


def test_an_l_shaped_room_with_a_pillar_comes_back_with_its_hole():
    ell = shapely.union_all([rect(0, 0, 6, 2.5), rect(0, 0, 2.5, 5)])
    pillar = rect(1.0, 1.0, 1.4, 1.4)
    mesh = building([[ell]], [])
    mesh = trimesh.util.concatenate([mesh, trimesh.creation.box(bounds=[[1, 1, 0], [1.4, 1.4, 3]])])
    result = mesh_import.import_model(mesh_import.model_of([mesh]))
    (polygon,) = room_polygons(result.world)
    expected = ell.difference(pillar)
    assert_same_area(polygon, expected)
    assert len(polygon.interiors) == 1
    assert_same_lines(
        lines(result.world, np.ones(len(result.world.walls), bool)), expected.boundary
    )
    # Six sides of the L and four of the pillar, collinear cut pieces joined.
    assert len(result.world.walls) == 10


def test_storeys_are_found_and_laid_side_by_side():
    ground = [rect(0, 0, 3.9, 4), rect(3.9 + WALL, 0, 8, 4)]
    upper = [shapely.union_all([rect(0, 0, 8, 1.5), rect(0, 0, 1.5, 4)]), rect(1.7, 1.7, 8, 4)]
    stair_hall_door = box(1.2, 1.4, HEIGHT + SLAB, 1.8, 1.8, HEIGHT + SLAB + 2.0)
    result = mesh_import.import_model(
        mesh_import.model_of([building([ground, upper], [stair_hall_door])])
    )
    levels = [s.level for s in result.storeys]
    np.testing.assert_allclose(levels, [0.0, HEIGHT + SLAB], atol=1e-6)
    # The roof is a level too, with no room: dropped and said so.
    assert any(n.kind is NoteKind.STOREY_EMPTY for n in result.notes)
    world = result.world
    for k, (storey, plans) in enumerate(zip(result.storeys, (ground, upper), strict=True)):
        rooms = rooms_named(world, f"storey{k}_room")
        assert storey.rooms == len(plans) == len(rooms)
        assert_same_area(plan_of(world, rooms, storey.offset), shapely.union_all(plans))
        np.testing.assert_allclose(world.rooms["floor"][rooms], storey.level, atol=1e-6)
    assert result.storeys[1].offset >= 8 + mesh_import.STOREY_GAP
    assert [s.doorways for s in result.storeys] == [0, 1]
    offsets = [n for n in result.notes if n.kind is NoteKind.STOREY_OFFSET]
    assert [n.storey for n in offsets] == [1]


def test_exterior_doors_and_windows_are_told_apart_by_their_sill():
    room = rect(0, 0, 5, 4)
    door = box(1, -0.5, 0, 2, 0.5, 2.0)  # in the south wall, from the floor
    window = box(4.5, 1.5, 0.9, 5.5, 2.5, 2.0)  # in the east wall, 0.9 m up
    result = mesh_import.import_model(mesh_import.model_of([building([[room]], [door, window])]))
    kinds = [n.kind for n in result.notes]
    assert kinds.count(NoteKind.EXTERIOR_DOOR) == 1 and kinds.count(NoteKind.WINDOW) == 1
    window_note = next(n for n in result.notes if n.kind is NoteKind.WINDOW)
    assert window_note.location[0] == pytest.approx(5 + WALL / 2, abs=0.05)
    (doorway,) = rooms_named(result.world, "_door")
    assert_same_area(room_polygons(result.world)[doorway], rect(1, -WALL, 2, 0))


def test_an_open_body_is_dropped_and_reported_where_it_was():
    room = rect(0, 0, 5, 4)
    shelf = trimesh.creation.box(bounds=[[3, 2, 0], [4, 3, 2.5]])
    west = shelf.face_normals[:, 0] < -0.5
    shelf = trimesh.Trimesh(shelf.vertices, shelf.faces[~west])  # no west side: not closed
    result = mesh_import.import_model(mesh_import.model_of([building([[room]], []), shelf]))
    dropped = [n for n in result.notes if n.kind is NoteKind.OPEN_CUT]
    assert dropped, result.notes
    for note in dropped:
        assert shapely.Point(note.location).distance(rect(3, 2, 4, 3)) < 0.01
    # The room is still there, whole: the open shelf did not cut into it.
    (polygon,) = room_polygons(result.world)
    assert_same_area(polygon, room)


@settings(max_examples=8, deadline=None)
@given(
    width=st.floats(1.5, 8.0),
    depth=st.floats(1.5, 8.0),
    split=st.floats(0.3, 0.7),
    door_at=st.floats(0.1, 0.9),
)
def test_random_two_room_buildings_come_back(width, depth, split, door_at):
    middle = width * split
    left, right = rect(0, 0, middle, depth), rect(middle + WALL, 0, width + WALL, depth)
    y = 0.2 + door_at * (depth - 1.2)
    door = box(middle - 0.1, y, 0, middle + WALL + 0.1, y + 0.8, 2.0)
    result = mesh_import.import_model(mesh_import.model_of([building([[left, right]], [door])]))
    rooms = rooms_named(result.world, "_room")
    assert len(rooms) == 2 and len(rooms_named(result.world, "_door")) == 1
    assert_same_area(plan_of(result.world, rooms), shapely.union_all([left, right]))
    assert not has_errors(result.findings)


def test_import_mesh_command_reads_a_y_up_glb_and_writes_the_world(tmp_path, capsys):
    left, right = rect(0, 0, 3.9, 4), rect(3.9 + WALL, 0, 8, 4)
    mesh = building([[left, right]], [box(3.8, 1.5, 0, 4.2, 2.4, 2.0)])
    mesh.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))  # y up
    model, output = tmp_path / "house.glb", tmp_path / "house.usda"
    model.write_bytes(trimesh.Scene(mesh).export(file_type="glb"))
    assert main(["import-mesh", str(model), "-o", str(output)]) == 0
    out = capsys.readouterr().out
    assert "1 storeys, 3 rooms" in out
    world = load_world(output)
    rooms = rooms_named(world, "_room")
    assert_same_area(plan_of(world, rooms), shapely.union_all([left, right]))


def test_progress_is_reported_for_each_step(tmp_path):
    model = tmp_path / "house.stl"
    building([[rect(0, 0, 4, 4)]], []).export(model)
    steps = []
    mesh_import.import_mesh(model, progress=lambda step, done, total: steps.append(step))
    assert steps[0].startswith("reading") and steps[-1] == "building the world"
    assert any(step.startswith("cutting storey 0") for step in steps)


def test_bad_models_exit_2_with_one_line(tmp_path, capsys):
    (tmp_path / "junk.glb").write_bytes(b"not a model at all")
    solid = tmp_path / "solid.stl"
    trimesh.creation.box(extents=(2, 2, 2)).export(solid)
    assert main(["import-mesh", str(tmp_path / "junk.glb"), "-o", str(tmp_path / "a.usda")]) == 2
    assert main(["import-mesh", str(tmp_path / "none.obj"), "-o", str(tmp_path / "a.usda")]) == 2
    assert main(["import-mesh", str(solid), "-o", str(tmp_path / "a.usda")]) == 2
    assert main(["import-mesh", str(solid), "-o", str(tmp_path / "a.fbx")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 4
    assert "junk.glb" in lines[0] and "none.obj" in lines[1] and "no enclosed room" in lines[2]
    assert "a.fbx" in lines[3]


@pytest.mark.skipif(not SCAN.exists(), reason=f"{SCAN} is absent (Debian package opencv-doc)")
def test_a_real_open_scan_imports_as_far_as_it_can_and_says_what_it_dropped(tmp_path, capsys):
    """No package here ships a building; this range scan (read at one metre per unit) is the
    real model at hand: mostly open surfaces, which the import drops piece by piece."""
    output = tmp_path / "scan.usda"
    code = main(["import-mesh", str(SCAN), "-o", str(output), "-v"])
    out = capsys.readouterr().out
    assert code == 0, out
    world = load_world(output)
    assert len(world.rooms) >= 1
    notes = [line for line in out.splitlines() if line.strip().startswith("storey 0: ")]
    dropped = [line for line in notes if str(NoteKind.OPEN_CUT) in line]
    assert dropped and all(" at (" in line for line in dropped)
    assert str(NoteKind.STOREY_EMPTY) in out


@pytest.mark.skipif(not BUNNY.exists(), reason=f"{BUNNY} is absent (Debian package opencv-doc)")
def test_a_real_model_that_is_no_building_is_refused_in_one_line(tmp_path, capsys):
    assert main(["import-mesh", str(BUNNY), "-o", str(tmp_path / "bunny.usda")]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "bunny" in line and "no enclosed room" in line and "levels tried" in line


def run_on_a_terminal(argv: list[str]) -> str:
    """Run a cuvr-world command with a pseudo-terminal for its output; all it wrote."""
    leader, follower = pty.openpty()
    env = {**os.environ, "TERM": "xterm-256color", "COLUMNS": "100"}
    process = subprocess.Popen(
        [sys.executable, "-m", "tools.world_cli", *argv],
        stdin=subprocess.DEVNULL, stdout=follower, stderr=follower, cwd=REPO, env=env,
    )  # fmt: skip
    os.close(follower)
    chunks = []
    while True:
        try:
            chunk = os.read(leader, 65536)
        except OSError:  # the other side closed
            break
        if not chunk:
            break
        chunks.append(chunk)
    os.close(leader)
    assert process.wait(timeout=120) == 0, b"".join(chunks).decode(errors="replace")
    return b"".join(chunks).decode(errors="replace")


def test_progress_shows_on_a_terminal_and_not_in_a_pipe(tmp_path):
    model, output = tmp_path / "house.stl", tmp_path / "house.usda"
    building([[rect(0, 0, 4, 4)], [rect(0, 0, 4, 4)]], []).export(model)
    argv = ["import-mesh", str(model), "-o", str(output)]
    shown = run_on_a_terminal(argv)
    assert "━" in shown and any(s in shown for s in ("reading", "cutting storey", "saving"))
    assert "2 storeys" in shown
    piped = subprocess.run(
        [sys.executable, "-m", "tools.world_cli", *argv, "--force"],  # over the first run's
        capture_output=True, text=True, cwd=REPO, timeout=120, check=True,
    )  # fmt: skip
    assert piped.stderr == "" and "2 storeys" in piped.stdout


def test_the_summary_lists_dropped_parts_with_where_and_why(tmp_path, capsys):
    room = rect(0, 0, 5, 4)
    shelves = []
    for k in range(5):  # five open shelves: three listed, the rest counted
        shelf = trimesh.creation.box(bounds=[[0.5 + k * 0.8, 2, 0], [1.0 + k * 0.8, 3, 2.5]])
        shelves.append(
            trimesh.Trimesh(shelf.vertices, shelf.faces[shelf.face_normals[:, 0] > -0.5])
        )
    model = tmp_path / "room.stl"
    trimesh.util.concatenate([building([[room]], []), *shelves]).export(model)
    assert main(["import-mesh", str(model), "-o", str(tmp_path / "room.usda")]) == 0
    lines = capsys.readouterr().out.splitlines()
    listed = [line for line in lines if line.strip().startswith("storey 0: body whose cut")]
    assert len(listed) == 3 and all(" at (" in line for line in listed)
    assert any("more (-v lists them)" in line for line in lines)


CRACK_KINDS = {NoteKind.GAP_CLOSED, NoteKind.OPEN_CUT}


def quad(a, b, z0: float, z1: float) -> trimesh.Trimesh:
    """A vertical rectangle from plan point a to b, z0 to z1."""
    corners = [[*a, z0], [*b, z0], [*b, z1], [*a, z1]]
    return trimesh.Trimesh(corners, [[0, 1, 2], [0, 2, 3]], process=False)


@pytest.mark.parametrize("share", [0.5, 2.0], ids=["narrow", "wide"])
def test_a_crack_is_closed_within_the_tolerance_and_its_body_dropped_beyond(share):
    room = rect(0, 0, 5, 4)
    x0, y0, x1, y1 = 2.0, 1.5, 2.4, 1.9
    crack = mesh_import.GAP_TOLERANCE * share
    sides = [  # a pillar of four sides; the north one stops short of the north-east corner
        quad((x0, y0), (x1, y0), 0, 3),
        quad((x1, y0), (x1, y1), 0, 3),
        quad((x1 - crack, y1), (x0, y1), 0, 3),
        quad((x0, y1), (x0, y0), 0, 3),
    ]
    pillar = trimesh.util.concatenate(sides)
    result = mesh_import.import_model(mesh_import.model_of([building([[room]], []), pillar]))
    kind = NoteKind.GAP_CLOSED if share < 1 else NoteKind.OPEN_CUT
    notes = [n for n in result.notes if n.kind is kind]
    assert notes and not [n for n in result.notes if n.kind in CRACK_KINDS - {kind}]
    pillar_area = rect(x0, y0, x1, y1)
    for note in notes:
        assert shapely.Point(note.location).distance(pillar_area) < 2 * mesh_import.GRID
    (polygon,) = room_polygons(result.world)
    assert_same_area(polygon, room.difference(pillar_area) if share < 1 else room)


def test_lines_and_points_in_a_model_are_dropped_and_counted(tmp_path):
    scene = trimesh.Scene(building([[rect(0, 0, 4, 4)]], []))
    scene.add_geometry(trimesh.load_path(np.array([[[0, 0, 0], [4, 4, 0]]])))
    scene.add_geometry(trimesh.PointCloud(np.random.default_rng(0).random((20, 3))))
    model = tmp_path / "with_extras.glb"
    model.write_bytes(scene.export(file_type="glb"))
    result = mesh_import.import_mesh(model, up="z")
    skipped = {n.detail: n.count for n in result.notes if n.kind is NoteKind.NOT_TRIANGLES}
    assert skipped == {"Path3D": 1, "PointCloud": 1}
    assert len(result.world.rooms) == 1


@pytest.mark.parametrize(
    ("name", "data"),
    [("truncated.stl", bytes(80) + (1000).to_bytes(4, "little") + b"\x01" * 100),
     ("garbage.obj", b"v 0 0 0\n\xff\xfe\x00\x01 not text")],
)  # fmt: skip
def test_a_model_neither_binary_nor_text_says_so(tmp_path, name, data):
    """trimesh hands undecodable text to charset_normalizer, which we do not ship: the message
    was "No module named 'charset_normalizer'", as if the install were broken."""
    (tmp_path / name).write_bytes(data)
    with pytest.raises(WorldError) as refused:
        mesh_import.load_model(tmp_path / name)
    assert "neither a whole binary model nor UTF-8 text" in str(refused.value)
    assert "charset_normalizer" not in str(refused.value)


@pytest.mark.parametrize("levels", [[float("nan")], [float("inf")], [0.0, 0.0, 0.0], [3.0, 0.0]])
def test_given_levels_must_be_finite_storeys_lowest_first(levels):
    """NaN and inf were taken, and three equal levels imported one storey three times."""
    shell = box(0, 0, 0, 4, 4, 3) - box(0.2, 0.2, 0.1, 3.8, 3.8, 2.9)
    mesh = shell.to_mesh()
    model = mesh_import.model_of([trimesh.Trimesh(mesh.vert_properties[:, :3], mesh.tri_verts)])
    with pytest.raises(WorldError, match=r"--levels .* is not finite or not .* above the last"):
        mesh_import.import_model(model, levels=levels)


def _outcome(argv: list[str], capsys) -> tuple[int, str, str]:
    """Exit code, output and errors of a cuvr-world command (argparse's refusals included)."""
    try:
        code = main(argv)
    except SystemExit as stop:
        code = stop.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize(
    ("spelt", "plain", "code"),
    [
        (["--levels", "-1e-3"], ["--levels", "-0.001"], 0),
        (["--levels", "-5E-1", "3e0"], ["--levels", "-0.5", "3"], 0),
        (["--heights", "-1e-3", "2"], ["--heights", "-0.001", "2"], 2),  # refused by its check
    ],
)
def test_negative_values_in_exponent_notation_are_read_as_numbers(
    tmp_path, capsys, spelt, plain, code
):
    """argparse took `--levels -1e-3` for an unknown option and said only "expected at least
    one argument"; written -0.001 it was a number."""
    model = tmp_path / "house.stl"
    building([[rect(0, 0, 4, 4)]], []).export(model)
    argv = ["import-mesh", str(model), "-o", str(tmp_path / "h.usda"), "--force"]
    expected = _outcome(argv + plain, capsys)
    assert expected[0] == code, expected
    assert _outcome(argv + spelt, capsys) == expected


def test_a_scale_that_takes_the_world_out_of_range_is_refused_before_writing(tmp_path, capsys):
    """--scale 1e6 wrote a world every other command then refused as damaged."""
    model, output = tmp_path / "house.stl", tmp_path / "h.usda"
    building([[rect(0, 0, 4, 4)]], []).export(model)
    argv = ["import-mesh", str(model), "-o", str(output), "--scale"]
    assert main([*argv, "1e6"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert f"{SAFE_COORDINATE:g} m" in line and not output.exists(), line
    suggested = float(re.search(r"give --scale (\S+) or less", line).group(1))
    assert main([*argv, f"{suggested:g}"]) == 0
    assert not [f for f in validate(load_world(output)) if f.code == "coordinate-range"]
    # Rounded down to two figures, the suggestion is within a tenth of the largest that fits.
    assert main([*argv, f"{suggested * 1.1:g}", "--force"]) == 2
