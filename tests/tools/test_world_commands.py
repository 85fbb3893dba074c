"""cuvr-world new, info, convert and map, run as the installed command."""

import json
import os
import shutil
import subprocess
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import cv2
import numpy as np
import pytest

from tools import world_cli
from worlds import samples
from worlds.compare import world_differences
from worlds.mapview import PORTAL, channel_colour
from worlds.usd_store import load_textures, load_world, rooms_layer_path

ROOT = Path(__file__).parents[2]
CUVR_WORLD = ROOT / ".venv" / "bin" / "cuvr-world"
SVG = "{http://www.w3.org/2000/svg}"


def cuvr_world(*args: object, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(CUVR_WORLD), *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=120
    )


def test_new_world_from_each_template_stands_alone(tmp_path):
    for template in ("empty", "office"):
        folder = tmp_path / template
        result = cuvr_world("new", folder / "w.usda", "--template", template, "--name", "mine")
        assert result.returncode == 0, result.stderr
        world = load_world(folder / "w.usda")
        assert world.name == "mine"
        for texture in world.textures:  # copied beside the new world
            assert cv2.imread(str(folder / texture.path)) is not None, texture
    office = load_world(samples.path("office"))
    copy = load_world(tmp_path / "office" / "w.usda")
    assert world_differences(office.with_changes(textures=(), name="x"),
                             copy.with_changes(textures=(), name="x")) == []  # fmt: skip
    again = cuvr_world("new", tmp_path / "office" / "w.usda")
    assert again.returncode == 2 and "already exists" in again.stderr


@pytest.mark.parametrize("name", ["", "  \t"])
def test_new_refuses_an_empty_name(tmp_path, name):
    """An empty --name was taken as no --name: the world was silently named after its file."""
    result = cuvr_world("new", tmp_path / "w.usda", "--name", name)
    _assert_one_line_exit_2(result, "new", f"--name {name!r}")
    assert "is empty" in result.stderr and list(tmp_path.iterdir()) == []


def test_new_worlds_in_one_folder_share_alike_textures_and_keep_others(tmp_path):
    theirs = tmp_path / "textures" / "plaster.png"  # another world's plaster, not the sample's
    theirs.parent.mkdir()
    cv2.imwrite(str(theirs), np.full((8, 8, 3), 7, np.uint8))
    before = theirs.read_bytes()
    for name in ("a", "b"):
        result = cuvr_world("new", tmp_path / f"{name}.usda", "--template", "office")
        assert result.returncode == 0, result.stderr
        if name == "a":  # a's files marked, to see that b rewrites none of them
            for image in theirs.parent.iterdir():
                os.utime(image, ns=(10**9, 10**9))
    paths = {n: {t.name: t.path for t in load_world(tmp_path / f"{n}.usda").textures} for n in "ab"}
    # Shared files are left as they are: rewritten in place, a kill could truncate a's.
    assert {image.stat().st_mtime_ns for image in theirs.parent.iterdir()} == {10**9}
    assert paths["a"] == paths["b"]  # the second world shares the first one's copies
    assert paths["a"]["plaster"] == "textures/plaster-2.png" and theirs.read_bytes() == before
    sample = samples.path("office").parent
    for texture in load_world(samples.path("office")).textures:
        assert (tmp_path / paths["a"][texture.name]).read_bytes() == (
            sample / texture.path
        ).read_bytes()
    assert len(list(theirs.parent.iterdir())) == len(paths["a"]) + 1


@pytest.mark.parametrize("template", ["empty", "office"])
def test_a_texture_the_template_lacks_gets_a_placeholder_not_another_worlds_image(
    tmp_path, monkeypatch, capsys, template
):
    copied = tmp_path / "samples"  # the real samples, one image gone
    shutil.copytree(samples.SAMPLES_DIR, copied, ignore=shutil.ignore_patterns("*.py*"))
    (copied / "textures" / "wood.png").unlink()
    monkeypatch.setattr(samples, "SAMPLES_DIR", copied)
    stranger = tmp_path / "out" / "textures" / "wood.png"  # another world's wood
    stranger.parent.mkdir(parents=True)
    cv2.imwrite(str(stranger), np.full((8, 8, 3), (0, 0, 255), np.uint8))
    out = tmp_path / "out" / "w.usda"
    assert world_cli.main(["new", str(out), "--template", template]) == 0
    world = load_world(out)
    paths = {t.name: t.path for t in world.textures}
    assert paths["wood"] == "" and "wood" not in load_textures(world, out)
    assert len(load_textures(world, out)) == len(world.textures) - 1  # the others are copied
    warnings = capsys.readouterr().err.splitlines()
    assert len(warnings) == 1 and "warning: texture 'wood'" in warnings[0], warnings
    assert "placeholder" in warnings[0]


def test_info_json_describes_the_world(tmp_path):
    result = cuvr_world("info", samples.path("office"), "--json")
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout)
    world = load_world(samples.path("office"))
    assert info["rooms"] == list(world.room_names)
    assert info["walls"]["total"] == len(world.walls)
    assert info["walls"]["windows"] == 4
    assert info["channels"][0] == f"{world.channels[0].group}:{world.channels[0].port}"
    x, y = world.vertices["x"], world.vertices["y"]
    assert info["bounding_box"] == [x.min(), y.min(), 0.0, x.max(), y.max(), 2.8]
    assert [t["problem"] for t in info["textures"]] == [""] * len(world.textures)
    human = cuvr_world("info", samples.path("office"))
    assert "rooms     10" in human.stdout and "camera:office-dave" in human.stdout


def test_info_reports_missing_textures(tmp_path):
    assert cuvr_world("new", tmp_path / "w.usda").returncode == 0
    (tmp_path / "textures" / "wood.png").unlink()
    info = json.loads(cuvr_world("info", tmp_path / "w.usda", "--json").stdout)
    problems = {t["name"]: t["problem"] for t in info["textures"]}
    assert problems["wood"].endswith("missing") and problems["plaster"] == ""


def test_convert_between_text_and_binary_is_lossless(tmp_path):
    source = samples.path("dungeon")
    assert cuvr_world("convert", source, tmp_path / "d.usdc").returncode == 0
    assert (tmp_path / "d.usdc").read_bytes()[:8] == b"PXR-USDC"
    assert rooms_layer_path(tmp_path / "d.usdc").read_bytes()[:8] == b"PXR-USDC"
    assert cuvr_world("convert", tmp_path / "d.usdc", tmp_path / "d.usda").returncode == 0
    assert (tmp_path / "d.usda").read_text().startswith("#usda 1.0")
    original, converted = load_world(source), load_world(tmp_path / "d.usda")
    assert world_differences(original.with_changes(textures=()),
                             converted.with_changes(textures=())) == []  # fmt: skip
    # Written into another folder, its texture paths lead from there to the same images.
    assert [t.name for t in converted.textures] == [t.name for t in original.textures]
    assert all(not Path(t.path).is_absolute() for t in converted.textures)
    theirs, ours = load_textures(original, source), load_textures(converted, tmp_path / "d.usda")
    assert theirs.keys() == ours.keys() and len(ours) == len(original.textures)
    for name, image in theirs.items():
        np.testing.assert_array_equal(ours[name], image, err_msg=name)
    again = cuvr_world("convert", tmp_path / "d.usda", tmp_path / "same.usdc")
    assert (
        again.returncode == 0 and load_world(tmp_path / "same.usdc").textures == converted.textures
    )


def test_map_draws_png_and_svg(tmp_path):
    world = load_world(samples.path("museum"))
    png, svg = tmp_path / "m.png", tmp_path / "m.svg"
    result = cuvr_world("map", samples.path("museum"), png, svg, "--size", "400")
    assert result.returncode == 0, result.stderr
    image = cv2.cvtColor(cv2.imread(str(png)), cv2.COLOR_BGR2RGB)
    assert max(image.shape[:2]) == 400
    # each room's channel colour fills the pixel at a point well inside it
    for room, (x, y) in enumerate([(5, 4), (16, 4), (5, 13)]):
        px = round(16 + x * (400 - 32) / 21)
        py = round(16 + (17 - y) * (400 - 32) / 21)
        channel = int(world.rooms["channel"][[0, 2, 4][room]])
        assert tuple(image[py, px]) == channel_colour(channel)
    tree = ElementTree.parse(svg)
    rooms = tree.findall(f".//{SVG}path[@class='room']")
    assert [r.find(f"{SVG}title").text for r in rooms] == list(world.room_names)
    portals = tree.find(f".//{SVG}path[@class='portal']")
    assert portals.get("stroke-dasharray") and portals.get(
        "stroke"
    ) == "#{:02x}{:02x}{:02x}".format(*PORTAL)
    assert portals.get("d").count("M ") == int((world.walls["back"] >= 0).sum())
    assert len(tree.findall(f".//{SVG}polyline")) == len(world.things)


BROKEN = {
    "garbage.usda": b"this is not a world\x00\xff",
    "cut.usdc": b"PXR-USDC\x00\x01",
    "empty.usda": b"",
}


def _assert_one_line_exit_2(result: subprocess.CompletedProcess, command: str, name: str) -> None:
    assert result.returncode == 2, (name, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    assert lines[0].startswith(f"cuvr-world {command}: ") and name in lines[0]


def test_broken_files_give_info_one_line_and_exit_2(tmp_path):
    for name, data in {**BROKEN, "absent.usda": None}.items():
        if data is not None:
            (tmp_path / name).write_bytes(data)
        _assert_one_line_exit_2(cuvr_world("info", tmp_path / name), "info", name)


@pytest.mark.parametrize("command", ["convert", "map"])
def test_broken_files_give_other_commands_one_line_and_exit_2(tmp_path, command):
    (tmp_path / "garbage.usda").write_bytes(BROKEN["garbage.usda"])
    output = tmp_path / ("out.usdc" if command == "convert" else "m.png")
    result = cuvr_world(command, tmp_path / "garbage.usda", output)
    _assert_one_line_exit_2(result, command, "garbage.usda")
    assert not output.exists()


def test_validate_warns_of_texture_files_a_moved_world_left_behind(tmp_path):
    """Copied away from its textures, a world drew checkerboards and validated clean."""
    source = samples.path("office")
    for layer in (source, rooms_layer_path(source)):
        shutil.copy(layer, tmp_path / layer.name)
    moved = cuvr_world("validate", tmp_path / source.name, "--json")
    in_place = cuvr_world("validate", source, "--json")
    assert moved.returncode == 0 and in_place.returncode == 0, moved.stderr
    missing = [
        f for f in json.loads(moved.stdout)["findings"] if f["code"] == "texture-file-missing"
    ]
    textures = load_world(source).textures
    assert [f["severity"] for f in missing] == ["warning"] * len(textures)
    assert all(t.path in f["message"] for t, f in zip(textures, missing, strict=True))
    assert "texture-file-missing" not in in_place.stdout
