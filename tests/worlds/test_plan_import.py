"""worlds.plan_import and `cuvr-world import-plan` on plans drawn here with OpenCV at known
geometry: clean, noisy, thin and thick walls, doors, a diagonal; the walls found must lie on
the drawn centrelines."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from tools.world_cli import main
from worlds import plan_import
from worlds.geometry import room_polygons
from worlds.model import NO_INDEX
from worlds.usd_store import load_world
from worlds.validate import has_errors

SCALE = 50.0  # pixels per metre
TOLERANCE = 0.06  # metres: a grid step and a pixel


@dataclass(frozen=True)
class Plan:
    image: np.ndarray
    walls: shapely.MultiLineString  # drawn centrelines, metres
    doors: list[shapely.LineString]  # the gaps left in them
    rooms: list[shapely.Polygon]  # the free space each room should have


def draw(walls, size, thickness, noise: float = 0.0, seed: int = 0) -> np.ndarray:
    """White paper, each wall a black bar of `thickness` metres (one for all, or a list) around
    its centreline (square ends), then Gaussian grain and salt-and-pepper specks of share
    `noise`."""
    width, height = size
    image = np.full((round(height * SCALE), round(width * SCALE)), 255, np.uint8)
    widths = thickness if isinstance(thickness, list) else [thickness] * len(walls)
    for (a, b), t in zip(walls, widths, strict=True):
        bar = shapely.LineString([a, b]).buffer(t / 2, cap_style="square", join_style=2)
        corners = np.asarray(bar.exterior.coords) * SCALE
        corners[:, 1] = image.shape[0] - corners[:, 1]
        cv2.fillPoly(image, [corners.round().astype(np.int32)], 0)
    if noise:
        rng = np.random.default_rng(seed)
        grain = image + rng.normal(0.0, 30.0, image.shape)
        image = np.clip(grain, 0, 255).astype(np.uint8)
        specks = rng.random(image.shape)
        image[specks < noise] = 0
        image[specks > 1 - noise] = 255
    return image


def three_rooms(thickness: float = 0.2, noise: float = 0.0) -> Plan:
    """A 12 x 8 m flat: a west room, and two east rooms above each other; a door from the west
    room to the south-east one and one between the east rooms."""
    outer = [((1, 1), (13, 1)), ((13, 1), (13, 9)), ((13, 9), (1, 9)), ((1, 9), (1, 1))]
    inner = [((6, 1), (6, 4)), ((6, 5), (6, 9)), ((6, 6), (9, 6)), ((10, 6), (13, 6))]
    walls = outer + inner
    half = thickness / 2
    rooms = [
        shapely.box(1 + half, 1 + half, 6 - half, 9 - half),
        shapely.box(6 + half, 1 + half, 13 - half, 6 - half),
        shapely.box(6 + half, 6 + half, 13 - half, 9 - half),
    ]
    doors = [shapely.LineString([(6, 4), (6, 5)]), shapely.LineString([(9, 6), (10, 6)])]
    return Plan(
        draw(walls, (14, 10), thickness, noise), shapely.MultiLineString(walls), doors, rooms
    )


def found_walls(result: plan_import.PlanImport) -> shapely.Geometry:
    return shapely.union_all([run.line() for run in result.walls])


def assert_walls_on_the_drawing(result: plan_import.PlanImport, plan: Plan) -> None:
    found = found_walls(result)
    assert shapely.hausdorff_distance(found, plan.walls) < TOLERANCE
    assert found.length == pytest.approx(plan.walls.length, abs=4 * TOLERANCE)
    doors = shapely.union_all([d.line() for d in result.doorways])
    assert shapely.hausdorff_distance(doors, shapely.union_all(plan.doors)) < TOLERANCE


def assert_rooms_as_drawn(result: plan_import.PlanImport, plan: Plan, thickness: float) -> None:
    world = result.world
    polygons = room_polygons(world)
    rooms = [p for p, n in zip(polygons, world.room_names, strict=True) if n.startswith("room")]
    assert len(rooms) == len(plan.rooms)
    for expected in plan.rooms:
        (match,) = [p for p in rooms if p.contains(expected.centroid)]
        # Within the wall thickness measurement error (a pixel each side) all round.
        assert shapely.symmetric_difference(match, expected).area < expected.length * 2 / SCALE
        assert result.thickness == pytest.approx(thickness, abs=2 / SCALE)


@pytest.mark.parametrize(
    ("thickness", "noise"),
    [(0.2, 0.0), (0.2, 0.01), (0.1, 0.005), (0.45, 0.0), (0.45, 0.01)],
    ids=["clean", "noisy", "thin-noisy", "thick", "thick-noisy"],
)
def test_walls_doors_and_rooms_come_back_from_the_drawing(thickness, noise):
    plan = three_rooms(thickness, noise)
    result = plan_import.import_plan(plan.image, SCALE)
    assert_walls_on_the_drawing(result, plan)
    assert_rooms_as_drawn(result, plan, thickness)
    ends = np.array([[*r.start, *r.end] for r in result.walls]) / plan_import.GRID
    np.testing.assert_allclose(ends, np.round(ends), atol=1e-6)  # snapped to the grid
    world = result.world
    doorways = [i for i, n in enumerate(world.room_names) if n.startswith("door")]
    assert len(doorways) == 2
    # Each doorway is a portal on both its faces, into the two rooms it joins.
    for door in doorways:
        portals = world.walls[(world.walls["back"] != NO_INDEX) & (
            (world.walls["front"] == door) | (world.walls["back"] == door))]  # fmt: skip
        assert len(portals) == 2
    assert not has_errors(result.findings)


def test_noise_and_repairs_are_reported():
    result = plan_import.import_plan(three_rooms(0.45, 0.01).image, SCALE)
    kinds = {n.kind for n in result.notes}
    assert plan_import.PlanNoteKind.SPECKS in kinds  # the pepper
    assert plan_import.PlanNoteKind.JUNCTION in kinds  # skeletons stop short of corners
    assert plan_import.PlanNoteKind.SPUR in kinds  # and branch at thick junctions


def test_a_diagonal_wall_is_snapped_to_45_degrees():
    walls = [((1, 1), (9, 1)), ((9, 1), (9, 7)), ((9, 7), (1, 7)), ((1, 7), (1, 1))]
    diagonal = [((1.02, 1.0), (7.0, 6.98))]  # a hair off 45 degrees
    plan = draw(walls + diagonal, (10, 8), 0.15, 0.003)
    result = plan_import.import_plan(plan, SCALE)
    (slanted,) = [r for r in result.walls if np.abs(np.subtract(r.end, r.start)).min() > 0.1]
    dx, dy = np.abs(np.subtract(slanted.end, slanted.start))
    assert dx == pytest.approx(dy, abs=1e-6)
    assert shapely.hausdorff_distance(slanted.line(), shapely.LineString(diagonal[0])) < TOLERANCE
    assert sum(n.startswith("room") for n in result.world.room_names) == 2


@settings(max_examples=10, deadline=None)
@given(
    width=st.floats(4.0, 12.0),
    depth=st.floats(4.0, 9.0),
    split=st.floats(0.3, 0.7),
    door_at=st.floats(0.0, 1.0),
    thickness_px=st.integers(5, 22),
)
def test_random_two_room_plans_come_back(width, depth, split, door_at, thickness_px):
    thickness = thickness_px / SCALE
    x = round(1 + width * split, 1)
    wall = max(0.5, 3 * thickness)  # beside the 0.9 m door: a stub shorter is hardly a wall
    y0 = round(1 + wall + door_at * (depth - 2 * wall - 0.9), 1)
    walls = [
        ((1, 1), (1 + width, 1)),
        ((1 + width, 1), (1 + width, 1 + depth)),
        ((1 + width, 1 + depth), (1, 1 + depth)),
        ((1, 1 + depth), (1, 1)),
        ((x, 1), (x, y0)),
        ((x, y0 + 0.9), (x, 1 + depth)),
    ]
    door = shapely.LineString([(x, y0), (x, y0 + 0.9)])
    image = draw(walls, (width + 2, depth + 2), thickness)
    result = plan_import.import_plan(image, SCALE)
    assert_walls_on_the_drawing(result, Plan(image, shapely.MultiLineString(walls), [door], []))
    assert sum(n.startswith("room") for n in result.world.room_names) == 2


def test_import_plan_command_writes_the_world_and_a_preview(tmp_path, capsys):
    plan = three_rooms(0.2, 0.005)
    path, output = tmp_path / "flat.png", tmp_path / "flat.usda"
    cv2.imwrite(str(path), plan.image)
    assert main(["import-plan", str(path), "--scale", str(SCALE), "-o", str(output)]) == 0
    out = capsys.readouterr().out
    assert "3 rooms, 2 doorways" in out
    world = load_world(output)
    assert len(world.rooms) == 5
    preview = cv2.imread(str(tmp_path / "flat.preview.png"))
    assert preview.shape[:2] == plan.image.shape
    # The walls found are drawn red over the plan: sample along the drawn centrelines.
    points = shapely.line_interpolate_point(plan.walls, np.arange(0.2, plan.walls.length, 0.5))
    xy = shapely.get_coordinates(points) * SCALE
    pixels = preview[(preview.shape[0] - xy[:, 1]).astype(int), xy[:, 0].astype(int)]
    red = (pixels[:, 2] > 180) & (pixels[:, 1] < 80) & (pixels[:, 0] < 80)
    assert red.mean() > 0.9


def test_progress_is_reported_for_each_step():
    steps = []
    plan_import.import_plan(three_rooms().image, SCALE, progress=lambda s, d, t: steps.append(s))
    assert steps == ["finding walls", "finding rooms", "building the world"]


def test_bad_plans_exit_2_with_one_line(tmp_path, capsys):
    junk, blank = tmp_path / "junk.png", tmp_path / "blank.png"
    junk.write_bytes(b"\x89PNG not really")
    cv2.imwrite(str(blank), np.full((200, 300), 255, np.uint8))
    out = str(tmp_path / "w.usda")
    assert main(["import-plan", str(junk), "--scale", "50", "-o", out]) == 2
    assert main(["import-plan", str(blank), "--scale", "50", "-o", out]) == 2
    assert main(["import-plan", str(tmp_path / "none.png"), "--scale", "50", "-o", out]) == 2
    assert main(["import-plan", str(blank), "--scale", "-1", "-o", out]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 4
    assert "junk.png" in lines[0] and "no enclosed room" in lines[1] and "none.png" in lines[2]
    assert "scale" in lines[3]


@pytest.mark.parametrize(
    ("option", "value", "low"),
    [
        ("--ceiling", plan_import.DOOR_HEAD, plan_import.DOOR_HEAD),  # no room under a door
        ("--ceiling", plan_import.MAX_METRES, plan_import.DOOR_HEAD),
        ("--grid", 0.0, 0.0),
        ("--grid", plan_import.MAX_METRES, 0.0),
    ],
)
def test_a_grid_or_ceiling_out_of_range_is_refused_with_its_range(
    tmp_path, capsys, option, value, low
):
    """The refusal said only 'grid must be positive and the ceiling above the door head'."""
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((200, 300), 255, np.uint8))
    output = tmp_path / "w.usda"
    argv = ["import-plan", str(blank), "--scale", "50", "-o", str(output), f"{option}={value:g}"]
    assert main(argv) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert f"{option} {value:g}: is out of range" in line, line
    assert f"above {low:g}" in line and f"below {plan_import.MAX_METRES:g} m" in line, line
    assert not output.exists()


@pytest.mark.parametrize(
    ("gap", "rooms", "kind"),
    [
        (0.3, 2, plan_import.PlanNoteKind.GAP_JOINED),  # too narrow to pass: closed
        (1.0, 2, plan_import.PlanNoteKind.DOORWAY),
        (2.5, 1, plan_import.PlanNoteKind.WIDE_GAP),  # an opening: one room
    ],
)
def test_a_gap_is_closed_a_door_or_an_opening_by_its_width(gap, rooms, kind):
    walls = [((1, 1), (9, 1)), ((9, 1), (9, 7)), ((9, 7), (1, 7)), ((1, 7), (1, 1))]
    walls += [((5, 1), (5, 3)), ((5, 3 + gap), (5, 7))]
    result = plan_import.import_plan(draw(walls, (10, 8), 0.15), SCALE)
    assert sum(n.startswith("room") for n in result.world.room_names) == rooms
    there = [n for n in result.notes if n.kind is kind and n.location is not None
             and np.hypot(n.location[0] - 5, n.location[1] - 3 - gap / 2) < TOLERANCE]  # fmt: skip
    assert len(there) == 1 and f"{gap:.2f} m" in there[0].detail


def test_walls_drawn_off_the_grid_snap_onto_it():
    shift = np.array([0.013, -0.017])  # under half a grid step, under a pixel
    plan = three_rooms()
    walls = [np.asarray(line.coords) + shift for line in plan.walls.geoms]
    result = plan_import.import_plan(draw(walls, (14, 10), 0.2), SCALE)
    # The nearest grid lines to the drawn ones are the unshifted ones.
    assert shapely.hausdorff_distance(found_walls(result), plan.walls) < 1e-6


@pytest.mark.filterwarnings("error")
@pytest.mark.parametrize("kind", ["tiny", "black", "static"])
def test_hostile_images_are_refused_in_one_line_without_warnings(kind, tmp_path, capsys):
    rng = np.random.default_rng(7)
    image = {
        "tiny": np.zeros((3, 3), np.uint8),
        "black": np.zeros((300, 300), np.uint8),
        "static": (rng.random((400, 400)) * 255).astype(np.uint8),
    }[kind]
    path = tmp_path / f"{kind}.png"
    cv2.imwrite(str(path), image)
    assert main(["import-plan", str(path), "--scale", "50", "-o", str(tmp_path / "w.usda")]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert kind in line


@pytest.mark.parametrize(
    ("width", "height", "said"),
    [(9000, 8000, "is 9000 x 8000 pixels"), (16000, 16000, "is over")],  # Pillow's own limit
)
def test_a_plan_too_large_to_import_is_refused_by_its_header(tmp_path, capsys, width, height, said):
    """Blank pages that compress to some 100-300 KB and would take 1.5-3.5 GB to import."""
    path = tmp_path / "huge.png"
    rle = [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]  # the quickest to write
    cv2.imwrite(str(path), np.full((height, width), 255, np.uint8), rle)
    assert main(["import-plan", str(path), "--scale", "50", "-o", str(tmp_path / "w.usda")]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert f"huge.png: {said}" in line and "64,000,000 at most" in line
    assert "scale the drawing down" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["huge.png"]


@pytest.mark.parametrize("suffix", [".jpg", ".png"])
def test_a_plan_cut_short_is_refused_as_damaged(tmp_path, capfd, suffix):
    """libjpeg only warned (on the terminal, past Python) and filled the rest grey, so the
    import went on and said no room was found."""
    path = tmp_path / f"cut{suffix}"
    path.write_bytes(cv2.imencode(suffix, three_rooms().image)[1].tobytes()[:3000])
    assert main(["import-plan", str(path), "--scale", "50", "-o", str(tmp_path / "w.usda")]) == 2
    (line,) = capfd.readouterr().err.strip().splitlines()
    assert f"cut{suffix}: is damaged or cut short" in line and "export the plan again" in line


def test_a_plan_on_transparent_paper_is_read_on_white(tmp_path):
    """Black walls on transparent black, as drawing programs export them: OpenCV's grey of
    that is all black."""
    plan = three_rooms()
    bgra = np.zeros((*plan.image.shape, 4), np.uint8)
    bgra[..., 3] = 255 - plan.image  # the walls opaque, the paper clear
    path = tmp_path / "clear.png"
    cv2.imwrite(str(path), bgra)
    grey = plan_import.read_plan(path)
    assert np.array_equal(grey, plan.image)
    result = plan_import.import_plan(grey, SCALE)
    assert sum(n.startswith("room") for n in result.world.room_names) == 3


def test_a_folder_given_as_the_plan_is_named_as_one(tmp_path, capsys):
    output = str(tmp_path / "w.usda")
    assert main(["import-plan", str(tmp_path), "--scale", "50", "-o", output]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert f"{tmp_path}: is a folder (give the plan image inside it)" in line


def test_thick_outer_walls_and_thin_partitions_keep_their_own_thickness():
    outer, inner = 0.4, 0.1
    plan = three_rooms()
    walls = [np.asarray(line.coords) for line in plan.walls.geoms]
    widths = [outer] * 4 + [inner] * 4  # three_rooms lists the outer walls first
    result = plan_import.import_plan(draw(walls, (14, 10), widths), SCALE)
    assert_walls_on_the_drawing(result, plan)
    shell = shapely.box(1, 1, 13, 9).boundary
    for run in result.walls:
        drawn = outer if shell.distance(run.line().centroid) < TOLERANCE else inner
        assert run.width == pytest.approx(drawn, abs=2 / SCALE), run
    # The west room: inset by half the outer wall on three sides, half a partition on one.
    west = shapely.box(1 + outer / 2, 1 + outer / 2, 6 - inner / 2, 9 - outer / 2)
    rooms = room_polygons(result.world)
    (match,) = [p for p in rooms if p.contains(west.centroid)]
    assert shapely.symmetric_difference(match, west).area < west.length * 2 / SCALE


def test_door_swings_and_labels_are_marks_not_walls():
    plan = three_rooms()
    image = plan.image.copy()

    def pixel(x: float, y: float) -> tuple[int, int]:
        return round(x * SCALE), round(image.shape[0] - y * SCALE)

    # Swings and leaves as architects draw them, in a 2-pixel pen, and the rooms' names.
    cv2.ellipse(image, pixel(6, 4), (50, 50), 0, -90, 0, 0, 2)
    cv2.line(image, pixel(6, 4), pixel(7, 4), 0, 2)
    cv2.ellipse(image, pixel(9, 6), (50, 50), 0, 0, 90, 0, 2)
    cv2.line(image, pixel(9, 6), pixel(9, 5), 0, 2)
    for (x, y), label in (((2.5, 5), "LIVING"), ((8.5, 3), "KITCHEN"), ((8.5, 7.5), "BED")):
        cv2.putText(image, label, pixel(x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.9, 0, 2)
    result = plan_import.import_plan(image, SCALE)
    assert_walls_on_the_drawing(result, plan)
    assert_rooms_as_drawn(result, plan, 0.2)
    assert any(n.kind is plan_import.PlanNoteKind.THIN for n in result.notes)
