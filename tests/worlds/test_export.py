"""worlds.export and `cuvr-world export`: watertight solids, openings, materials, formats, the
Khronos glTF-Validator and agreement with the USD geometry layer."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import shapely
import trimesh
from PIL import Image

from tools.world_cli import main
from worlds import export
from worlds.builder import RoomSpec, WallOverride, build_world
from worlds.geometry import room_polygons
from worlds.model import NO_INDEX, WallFlag
from worlds.usd_store import load_world, open_stage, room_prim_names, save_world

SAMPLES = Path(__file__).parents[2] / "worlds" / "samples"
SAMPLE_WORLDS = sorted(SAMPLES.glob("*/*[!s].usda"))
VALIDATOR_SCRIPT = Path(__file__).with_name("gltf_validate.js")
NODE_MODULES = Path(
    os.environ.get("CUVR_NODE_MODULES", Path.home() / ".cache" / "cuvr-node" / "node_modules")
)
THICKNESS = 0.1


def two_rooms():
    """A 4 x 4 m room with a door in its south wall, beside a raised, lower room with a window."""
    return build_world(
        [
            RoomSpec("hall", [(0, 0), (4, 0), (4, 4), (0, 4)]),
            RoomSpec("annex", [(4, 0), (8, 0), (8, 4), (4, 4)], floor=0.3, ceiling=2.5),
        ],
        overrides=[WallOverride((2, 0), WallFlag.DOOR), WallOverride((8, 2), WallFlag.WINDOW)],
    )


def welded(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The mesh with corners at one point joined whatever their texture coordinates: a solid
    is watertight as positions, texture seams aside."""
    return trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)


def validate_glb(path: Path) -> dict:
    if shutil.which("node") is None or not (NODE_MODULES / "gltf-validator").is_dir():
        pytest.skip("the glTF-Validator is not installed (make node-tools)")
    result = subprocess.run(
        ["node", str(VALIDATOR_SCRIPT), str(path)],
        env={**os.environ, "NODE_PATH": str(NODE_MODULES)},
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    return json.loads(result.stdout)


def test_every_solid_is_watertight_with_the_volume_of_its_box():
    world = two_rooms()
    result = export.world_solids(world, THICKNESS)
    for solid in result.solids:
        assert solid.mesh.is_watertight and solid.mesh.is_winding_consistent, solid.name
        assert solid.mesh.volume > 0, solid.name
    by_name = {(s.room, s.name): s.mesh for s in result.solids}
    # The hall's west wall (x = 0, 4 m long, 3 m high) is a plain box.
    west = next(m for (room, _), m in by_name.items() if room == 0 and m.bounds[1][0] <= 0)
    assert west.volume == pytest.approx(4 * 3 * THICKNESS)
    np.testing.assert_allclose(west.bounds, [[-THICKNESS, 0, 0], [0, 4, 3]], atol=1e-9)
    # The floor slab of the hall: 16 m² times the thickness, below z = 0.
    floor = by_name[(0, "floor")]
    assert floor.volume == pytest.approx(16 * THICKNESS)
    np.testing.assert_allclose(floor.bounds[:, 2], [-THICKNESS, 0])


def test_door_and_window_walls_lose_exactly_their_opening():
    world = two_rooms()
    result = export.world_solids(world, THICKNESS)
    assert result.openings == 2 and not result.skipped
    volumes = {s.mesh.bounds.round(6).tobytes(): s.mesh.volume for s in result.solids}
    door_wall = 4 * 3 - export.DOOR_WIDTH * export.DOOR_HEIGHT
    window_wall = 4 * 2.2 - export.WINDOW_WIDTH * (export.WINDOW_HEAD - export.WINDOW_SILL)
    found = sorted(volumes.values())
    assert any(v == pytest.approx(door_wall * THICKNESS) for v in found)
    assert any(v == pytest.approx(window_wall * THICKNESS) for v in found)
    # A ray through the door's middle at 1 m passes the wall; one at 2.5 m is stopped.
    south = next(s.mesh for s in result.solids if s.mesh.bounds[0][1] < -THICKNESS / 2)
    through = south.ray.intersects_any([[2, 1, 1], [2, 1, 2.5]], [[0, -1, 0], [0, -1, 0]])
    assert through.tolist() == [False, True]


def test_an_opening_that_does_not_fit_is_reported_not_cut():
    world = build_world(
        [RoomSpec("closet", [(0, 0), (0.3, 0), (0.3, 3), (0, 3)])],
        overrides=[WallOverride((0.15, 0), WallFlag.DOOR)],
    )
    result = export.world_solids(world, THICKNESS)
    assert result.openings == 0
    assert [s.kind for s in result.skipped] == [WallFlag.DOOR]
    assert "0.30 m long" in str(result.skipped[0])


@pytest.mark.parametrize("sample", SAMPLE_WORLDS, ids=lambda p: p.stem)
def test_sample_glb_passes_the_khronos_validator_and_matches_the_usd_layer(sample, tmp_path):
    output = tmp_path / f"{sample.stem}.glb"
    assert main(["export", str(sample), "-o", str(output)]) == 0
    report = validate_glb(output)
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"][:5]

    world = load_world(sample)
    scene = export.load_export(output.read_bytes(), "glb")
    stage = open_stage(sample)
    # glTF's +y is up: the scene's y extent is the world's heights, slabs included.
    low, high = world.rooms["floor"].min(), world.rooms["ceiling"].max()
    np.testing.assert_allclose(scene.bounds[:, 1], [low - THICKNESS, high + THICKNESS], atol=1e-5)
    assert export.ROOT in scene.graph.nodes
    for room, prim in enumerate(room_prim_names(world.room_names)):
        geometry = stage.GetPrimAtPath(f"/World/Rooms/{prim}/Geometry")
        usd_faces = {
            part: len(geometry.GetChild(part).GetAttribute("faceVertexCounts").Get())
            for part in ("Walls", "Floor", "Ceiling")
        }
        nodes = [n for n in scene.graph.nodes_geometry if n.startswith(f"{prim}/")]
        walls = [n for n in nodes if n.split("/")[1].startswith("wall")]
        assert len(walls) == usd_faces["Walls"], prim
        for part, facing in (("Floor", 1.0), ("Ceiling", -1.0)):
            height = world.rooms[part.lower()][room]
            node = f"{prim}/{part.lower()}"
            mesh = scene.geometry[scene.graph[node][1]]
            on_plane = np.isclose(mesh.triangles_center[:, 2], height, atol=1e-5)
            inner = on_plane & np.isclose(mesh.face_normals[:, 2], facing)
            assert inner.sum() == usd_faces[part], node
        for node in nodes:
            mesh = scene.geometry[scene.graph[node][1]]
            assert welded(mesh).is_watertight, node
            assert mesh.visual.material.name in world.texture_names, node


def test_textures_travel_as_pbr_images(tmp_path):
    sample = SAMPLES / "office" / "office.usda"
    output = tmp_path / "office.glb"
    assert main(["export", str(sample), "-o", str(output)]) == 0
    scene = export.load_export(output.read_bytes(), "glb")
    images = {
        g.visual.material.name: g.visual.material.baseColorTexture for g in scene.geometry.values()
    }
    world = load_world(sample)
    textured = {name for name, image in images.items() if image is not None}
    assert textured == set(images) and textured <= set(world.texture_names)
    first = next(iter(textured))
    path = sample.parent / world.textures[world.texture_index(first)].path
    with Image.open(path) as expected:
        assert images[first].size == expected.size


@pytest.mark.parametrize("suffix", [".obj", ".stl", ".3mf"])
def test_other_formats_hold_the_same_solids(suffix, tmp_path):
    world = two_rooms()
    path = tmp_path / "two.usda"
    save_world(world, path)
    output = tmp_path / f"two{suffix}"
    assert main(["export", str(path), "-o", str(output)]) == 0
    loaded = trimesh.load(output, force="mesh")
    expected = export.world_solids(world, THICKNESS).solids
    assert welded(loaded).volume == pytest.approx(sum(s.mesh.volume for s in expected), rel=1e-4)
    assert len(loaded.faces) == sum(len(s.mesh.faces) for s in expected)


def test_bad_requests_exit_2_with_one_line(tmp_path, capsys):
    path = tmp_path / "two.usda"
    save_world(two_rooms(), path)
    assert main(["export", str(path), "-o", str(tmp_path / "two.fbx")]) == 2
    assert main(["export", str(tmp_path / "missing.usda"), "-o", str(tmp_path / "x.glb")]) == 2
    assert main(["export", str(path), "-o", str(tmp_path / "x.glb"), "--wall-thickness", "0"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 3 and "fbx" in lines[0] and "missing.usda" in lines[1]


def room_facing_triangles(mesh: trimesh.Trimesh, room, floor, ceiling, wall=None) -> np.ndarray:
    """The mesh's triangles on the surface of the room's space that face into it: on the
    wall's line (a segment) between floor and ceiling, or, with no wall, on the floor or the
    ceiling inside the room's plan."""
    centres, normals = mesh.triangles_center, mesh.face_normals
    x, y, z = centres.T
    if wall is not None:
        on = (shapely.distance(wall, shapely.points(x, y)) < 1e-6) & (z > floor) & (z < ceiling)
    else:
        flat = np.isclose(z, floor, atol=1e-6) | np.isclose(z, ceiling, atol=1e-6)
        on = shapely.contains_xy(room, x, y) & flat
    ahead = centres + 1e-3 * normals
    into = shapely.contains_xy(room, ahead[:, 0], ahead[:, 1])
    return on & into & (ahead[:, 2] > floor) & (ahead[:, 2] < ceiling)


@pytest.mark.parametrize("sample", [*SAMPLE_WORLDS, None], ids=lambda p: p.stem if p else "doors")
def test_glb_room_surfaces_have_the_usd_layers_triangles(sample, tmp_path):
    """Per room: the GLB's triangles that face into the room are the USD geometry layer's
    (a quad counts two), plus what an opening adds to its wall's face: a door's U-shaped face
    (8 corners) takes 6 triangles instead of 2, a window's face with its hole 8."""
    if sample is None:  # the samples' doors are all portals: a world with a cut door too
        sample = tmp_path / "two.usda"
        save_world(two_rooms(), sample)
    output = tmp_path / f"{sample.stem}.glb"
    assert main(["export", str(sample), "-o", str(output)]) == 0
    world, stage = load_world(sample), open_stage(sample)
    scene = export.load_export(output.read_bytes(), "glb")
    not_cut = [s.wall for s in export.world_solids(world).skipped]
    flags = world.walls["flags"]
    solid = (world.walls["back"] == NO_INDEX) & ~np.isin(np.arange(len(flags)), not_cut)
    start, end = world.wall_points()
    polygons = room_polygons(world)
    for room, prim in enumerate(room_prim_names(world.room_names)):
        geometry = stage.GetPrimAtPath(f"/World/Rooms/{prim}/Geometry")
        counts = [geometry.GetChild(p).GetAttribute("faceVertexCounts").Get() for p in
                  ("Walls", "Floor", "Ceiling")]  # fmt: skip
        usd = int(sum((np.asarray(c) - 2).sum() for c in counts))
        mine = solid & (world.walls["front"] == room)
        doors = int((mine & (flags & WallFlag.DOOR != 0)).sum())
        windows = int((mine & (flags & WallFlag.WINDOW != 0) & (flags & WallFlag.DOOR == 0)).sum())
        floor, ceiling = (float(world.rooms[c][room]) for c in ("floor", "ceiling"))
        glb = 0
        for node in (n for n in scene.graph.nodes_geometry if n.startswith(f"{prim}/")):
            mesh, part = scene.geometry[scene.graph[node][1]], node.split("/")[1]
            wall = None
            if part.startswith("wall"):
                w = int(part[4:].split("_")[0])
                wall = shapely.LineString([start[w], end[w]])
            glb += int(room_facing_triangles(mesh, polygons[room], floor, ceiling, wall).sum())
        assert glb == usd + 4 * doors + 6 * windows, prim


def test_a_wall_thickness_outside_its_bounds_is_refused(tmp_path, capsys):
    path = tmp_path / "two.usda"
    save_world(two_rooms(), path)
    output = tmp_path / "two.glb"
    refused = ("inf", "1e308", "nan", "0.0009", "10.1")
    for thickness in refused:
        assert main(["export", str(path), "-o", str(output), "--wall-thickness", thickness]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == len(refused) and not output.exists()
    for line, thickness in zip(lines, refused, strict=True):
        assert line.startswith(f"cuvr-world export: --wall-thickness {float(thickness):g}: is out")
    for thickness in export.WALL_THICKNESSES:  # the bounds themselves make sound solids
        for solid in export.world_solids(two_rooms(), thickness).solids:
            assert solid.mesh.is_watertight and solid.mesh.volume > 0, (thickness, solid.name)


def test_texture_stems_are_plain_file_names_and_distinct():
    names = ["../../XX", "/tmp/victim", "", "Wood", "wood", "a b\nc", "x" * 300, "木", ".."]
    assert export.texture_stems(names) == [
        "_XX", "_tmp_victim", "texture", "Wood", "wood-2", "a_b_c", "x" * 64, "_", "_-2"
    ]  # fmt: skip


def textured_two_rooms(folder: Path) -> Path:
    """`two_rooms` saved in `folder`, with an image for each of its textures."""
    world = two_rooms()
    for size, texture in enumerate(world.textures, start=1):
        (folder / texture.path).parent.mkdir(parents=True, exist_ok=True)
        Image.new("RGB", (16 * size, 16)).save(folder / texture.path)
    save_world(world, folder / "two.usda")
    return folder / "two.usda"


def test_an_export_replaces_files_only_when_forced(tmp_path, capsys):
    world = textured_two_rooms(tmp_path)
    glb = tmp_path / "two.glb"
    obj = tmp_path / "out" / "two.obj"
    for output in (glb, obj):
        assert main(["export", str(world), "-o", str(output)]) == 0
    folder = export.texture_folder(obj)
    assert sorted(p.name for p in folder.iterdir()) == ["ceiling.png", "floor.png", "wall.png"]
    glb_bytes = glb.read_bytes()
    # A touched-up image whose OBJ is gone: only the late check, of every file, sees it.
    (folder / "wall.png").write_bytes(b"touched up")
    for path in (obj, obj.with_suffix(".mtl"), folder / "ceiling.png", folder / "floor.png"):
        path.unlink()
    capsys.readouterr()
    assert main(["export", str(world), "-o", str(glb)]) == 2
    assert main(["export", str(world), "-o", str(obj)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 2 and all("already exists (pass --force" in line for line in lines)
    assert "two.glb" in lines[0] and "wall.png" in lines[1]
    assert glb.read_bytes() == glb_bytes and (folder / "wall.png").read_bytes() == b"touched up"
    assert sorted(p.name for p in obj.parent.iterdir()) == ["two.textures"]
    assert main(["export", str(world), "-o", str(obj), "--force"]) == 0
    with (
        Image.open(folder / "wall.png") as image,
        Image.open(tmp_path / "textures/wall.png") as source,
    ):
        assert image.size == source.size


def mtl_images(mtl: Path) -> set[str]:
    """The image files an OBJ's .mtl names, as paths beside it."""
    lines = mtl.read_text().splitlines()
    return {line.removeprefix("map_Kd ") for line in lines if line.startswith("map_Kd ")}


def test_a_forced_obj_export_leaves_only_its_own_images(tmp_path):
    """--force left the images of the previous export that the new one does not write."""
    world = textured_two_rooms(tmp_path)
    obj = tmp_path / "out" / "two.obj"
    assert main(["export", str(world), "-o", str(obj)]) == 0
    before = mtl_images(obj.with_suffix(".mtl"))
    folder = export.texture_folder(obj)
    (folder / "mine.png").write_bytes(b"put here by hand")  # no export's: it stays
    renamed = load_world(world)
    first = renamed.textures[0]
    textures = (dataclasses.replace(first, name="brick"), *renamed.textures[1:])
    save_world(renamed.with_changes(textures=textures), world)
    assert main(["export", str(world), "-o", str(obj), "--force"]) == 0
    after = mtl_images(obj.with_suffix(".mtl"))
    assert f"{folder.name}/{first.name}.png" in before - after  # the stale one to go
    kept = {f"{folder.name}/{p.name}" for p in folder.iterdir()}
    assert kept == after | {f"{folder.name}/mine.png"}
