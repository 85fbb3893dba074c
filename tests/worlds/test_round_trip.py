"""Export to GLB, import the GLB back with import-mesh: the walls come back where they were.

What the original says the cut should see, independently of both programs: at the cut height z
the free space is the union of the rooms open there (floor < z < ceiling), less pieces too small
for a room, and the walls are its outline. The import's rooms (its doorway rooms aside) must
have their walls on that outline and nowhere else: within a wall thickness, because a room
whose ceiling is below z leaves a pocket above it, inset by its neighbours' wall solids.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from tools.world_cli import main
from worlds import export, mesh_import
from worlds.doom import import_map
from worlds.errors import WorldError
from worlds.geometry import room_polygons
from worlds.model import NO_INDEX, World
from worlds.synthetic import lattice_world
from worlds.usd_store import load_world
from worlds.wad import read_wad

SAMPLES = Path(__file__).parents[2] / "worlds" / "samples"
SAMPLE_WORLDS = sorted(SAMPLES.glob("*/*[!s].usda"))
FREEDOOM2 = Path("/usr/share/games/doom/freedoom2.wad")
DOOM_MAPS = ("MAP01", "MAP07")  # two of the smallest
ON_THE_OUTLINE = 0.02  # metres
STEP = 0.05  # metres between the points compared along the walls


def main_level(world: World) -> float:
    """The floor height that most of the plan's area stands on."""
    areas = np.array([p.area for p in room_polygons(world)])
    floors, which = np.unique(np.round(world.rooms["floor"], 3), return_inverse=True)
    return float(floors[np.argmax(np.bincount(which, weights=areas))])


def expected_outline(world: World, z: float) -> shapely.Geometry:
    open_here = (world.rooms["floor"] < z) & (z < world.rooms["ceiling"])
    polygons = [p for p, o in zip(room_polygons(world), open_here, strict=True) if o]
    free = shapely.get_parts(shapely.union_all(polygons))
    return shapely.union_all([p.boundary for p in free if p.area >= mesh_import.MIN_ROOM_AREA])


def imported_walls(world: World) -> shapely.Geometry:
    """The walls of the import's rooms, on either side, doorway rooms left out."""
    room = np.array(["_door" not in name for name in world.room_names])
    front, back = world.walls["front"], world.walls["back"]
    mine = room[front] | ((back != NO_INDEX) & room[np.maximum(back, 0)])
    start, end = world.wall_points()
    return shapely.union_all(shapely.linestrings(np.stack([start[mine], end[mine]], axis=1)))


def distances(along: shapely.Geometry, to: shapely.Geometry) -> np.ndarray:
    points = shapely.line_interpolate_point(along, np.arange(0.0, along.length, STEP))
    return shapely.distance(points, to)


def export_glb(world: World, path: Path) -> Path:
    export.write_scene(export.export_scene(world, {}, export.world_solids(world)), path)
    return path


def assert_walls_come_back(original: World, glb: Path, level: float) -> None:
    result = mesh_import.import_mesh(glb, levels=[level])
    z = level + mesh_import.CLOSED_HEIGHT + mesh_import.CUT_NUDGE
    expected, found = expected_outline(original, z), imported_walls(result.world)
    assert expected.length > 0 and found.length > 0
    missed = distances(expected, found)
    assert missed.max() < ON_THE_OUTLINE, f"{(missed >= ON_THE_OUTLINE).mean():.1%} missed"
    stray = distances(found, expected)
    assert stray.max() < export.WALL_THICKNESS + ON_THE_OUTLINE
    assert np.median(stray) < ON_THE_OUTLINE


@pytest.mark.parametrize("sample", SAMPLE_WORLDS, ids=lambda p: p.stem)
def test_every_sample_world_survives_glb_and_import_mesh(sample, tmp_path):
    glb = tmp_path / f"{sample.stem}.glb"
    assert main(["export", str(sample), "-o", str(glb)]) == 0
    original = load_world(sample)
    assert_walls_come_back(original, glb, main_level(original))


@pytest.fixture(scope="module")
def freedoom():
    if not FREEDOOM2.exists():
        pytest.skip(f"{FREEDOOM2} is absent (Debian package freedoom)")
    return read_wad(FREEDOOM2)


@pytest.mark.parametrize("map_name", DOOM_MAPS)
def test_freedoom_maps_survive_glb_and_import_mesh(map_name, freedoom, tmp_path):
    world = import_map(freedoom, map_name).world
    glb = export_glb(world, tmp_path / f"{map_name}.glb")
    assert_walls_come_back(world, glb, main_level(world))


@settings(max_examples=10, deadline=None)
@given(
    columns=st.integers(1, 3),
    rows=st.integers(1, 3),
    size=st.floats(2.5, 6.0),
    heights=st.lists(
        st.tuples(st.sampled_from([0.0, 0.2, 0.5, 1.2]), st.sampled_from([1.9, 2.5, 3.0, 4.0])),
        min_size=9,
        max_size=9,
    ),
)
def test_lattices_of_rooms_at_random_heights_survive(
    columns, rows, size, heights, tmp_path_factory
):
    """Steps up, low ceilings under the cut, rooms the cut passes over: the outline holds."""
    world = lattice_world(columns, rows, size=size)
    rooms = world.rooms.copy()
    floors, spans = np.array(heights[: len(rooms)]).T
    rooms["floor"], rooms["ceiling"] = floors, floors + spans
    world = world.with_changes(rooms=rooms)
    glb = export_glb(world, tmp_path_factory.mktemp("lattice") / "lattice.glb")
    level = main_level(world)
    z = level + mesh_import.CLOSED_HEIGHT + mesh_import.CUT_NUDGE
    if expected_outline(world, z).is_empty:  # every room is closed at the cut
        with pytest.raises(WorldError, match="no enclosed room"):
            mesh_import.import_mesh(glb, levels=[level])
    else:
        assert_walls_come_back(world, glb, level)
