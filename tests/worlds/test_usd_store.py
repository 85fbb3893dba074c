"""The USD store: lossless round trips, room payloads, the schema plugin, broken files."""

import os
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pxr import Sdf, Usd

from worlds import usd_schema
from worlds.builder import RoomSpec, WallOverride, build_world, cylinder, exhibit, spawn
from worlds.compare import TABLES, world_differences
from worlds.errors import WorldError
from worlds.model import ROOM_DTYPE, THING_DTYPE, WALL_DTYPE, Channel, Texture, WallFlag, World
from worlds.synthetic import lattice_world
from worlds.usd_store import (
    load_textures,
    load_world,
    open_stage,
    rooms_layer_path,
    save_world,
)

HALL = "/World/Rooms/hall"


def rich_world() -> World:
    """Every feature the model has: holes, heights, flags, links, sources, all thing kinds."""
    rooms = [
        RoomSpec("hall", [(0, 0), (8, 0), (8, 6), (0, 6)], holes=[[(2, 2), (3, 2), (3, 3)]]),
        RoomSpec("closet", [(8, 1), (10, 1), (10, 3), (8, 3)], floor=0.5, ceiling=2.5,
                 floor_tex="wood", light=0.3, absorption=0.9),
        RoomSpec("studio", [(0, 6), (8, 6), (8, 10), (0, 10)], wall_tex=None,
                 channel=Channel("239.255.9.9", 51000)),
    ]  # fmt: skip
    overrides = [
        WallOverride((0, 3), WallFlag.WINDOW, source="camera:office-dave"),
        WallOverride((4, 10), WallFlag.LINK | WallFlag.IMPASSABLE, link="cuvr://other/hall"),
        WallOverride((8, 2), WallFlag.DOOR, texture="metal"),
    ]
    things = [spawn(1, 1, 0.5), exhibit(4, 9.9, -1.5, "painting"), cylinder(5, 4, 6, 1.5, 0.25)]
    return build_world(
        rooms, things, overrides, textures=[Texture("painting", "art/painting.png")], name="rich"
    ).with_changes(version=7)


def assert_same_world(a: World, b: World) -> None:
    for table in TABLES:
        left, right = getattr(a, table), getattr(b, table)
        assert left.dtype == right.dtype
        assert np.array_equal(left, right), table
    assert world_differences(a, b) == []


@pytest.mark.parametrize("suffix", [".usda", ".usdc"])
def test_builder_world_round_trips_in_every_column(tmp_path, suffix):
    world = rich_world()
    save_world(world, tmp_path / f"rich{suffix}")
    loaded = load_world(tmp_path / f"rich{suffix}")
    assert_same_world(world, loaded)
    assert loaded.version == 7 and loaded.name == "rich"
    assert loaded.textures[loaded.texture_index("painting")].path == "art/painting.png"
    assert rooms_layer_path(tmp_path / f"rich{suffix}").is_file()


def test_usdc_and_usda_hold_the_same_world(tmp_path):
    world = rich_world()
    save_world(world, tmp_path / "a.usda")
    save_world(load_world(tmp_path / "a.usda"), tmp_path / "b.usdc")
    save_world(load_world(tmp_path / "b.usdc"), tmp_path / "c.usda")
    assert_same_world(world, load_world(tmp_path / "c.usda"))
    # usdc is binary and, past toy sizes, smaller
    big = lattice_world(6, 6, 8)
    save_world(big, tmp_path / "big.usda", geometry=False)
    save_world(big, tmp_path / "big.usdc", geometry=False)
    assert (tmp_path / "big.usdc").read_bytes()[:8] == b"PXR-USDC"
    text, binary = (
        rooms_layer_path(tmp_path / f"big{s}").stat().st_size for s in (".usda", ".usdc")
    )
    assert binary < text


def _random_table(draw, dtype: np.dtype, rows: int) -> np.ndarray:
    table = np.zeros(rows, dtype=dtype)
    for name in dtype.names:
        kind = dtype[name]
        if kind.kind == "f":
            element = st.floats(-1e6, 1e6, width=kind.itemsize * 8)
        else:
            info = np.iinfo(kind)
            element = st.integers(max(info.min, -(2**31)), min(info.max, 2**31 - 1))
        table[name] = draw(st.lists(element, min_size=rows, max_size=rows))
    return table


@st.composite
def arbitrary_worlds(draw) -> World:
    """Worlds with arbitrary column values: the store must not care what they mean."""
    room_count = draw(st.integers(1, 4))
    wall_count = draw(st.integers(0, 12))
    walls = _random_table(draw, WALL_DTYPE, wall_count)
    walls["front"] = draw(st.lists(st.integers(-1, room_count - 1), min_size=wall_count,
                                   max_size=wall_count))  # fmt: skip
    vertices = np.zeros(draw(st.integers(0, 6)), dtype=[("x", "f8"), ("y", "f8")])
    vertices["x"] = draw(
        st.lists(st.floats(-1e9, 1e9), min_size=len(vertices), max_size=len(vertices))
    )
    text = st.text(st.characters(blacklist_categories=("Cs", "Cc")), max_size=12)
    ports = st.integers(0, 65535)
    return World(
        vertices=vertices,
        walls=walls,
        rooms=_random_table(draw, ROOM_DTYPE, room_count),
        things=_random_table(draw, THING_DTYPE, draw(st.integers(0, 3))),
        room_names=tuple(draw(st.lists(text, min_size=room_count, max_size=room_count))),
        textures=tuple(draw(st.lists(st.builds(Texture, text, text), max_size=3))),
        channels=tuple(draw(st.lists(st.builds(Channel, text, ports), max_size=3))),
        links=tuple(draw(st.lists(text, max_size=2))),
        sources=tuple(draw(st.lists(text, max_size=2))),
        name=draw(text),
        version=draw(st.integers(0, 2**31 - 1)),
    )  # fmt: skip


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(world=arbitrary_worlds(), suffix=st.sampled_from([".usda", ".usdc"]))
def test_arbitrary_tables_round_trip(tmp_path, world, suffix):
    path = tmp_path / f"w{suffix}"
    save_world(world, path, geometry=False)
    assert_same_world(world, load_world(path))


def _hand_edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


HAND_EDITS = {
    # a custom attribute and a relationship on a room's stub in the root layer
    "root": ('prepend payload = @./rich.rooms.usda@</hall>\n        )\n        {\n',
             'prepend payload = @./rich.rooms.usda@</hall>\n        )\n        {\n'
             "            custom float foo = 3\n            rel lamp = </World/Lamp>\n"),
    # an unknown prim under /World, with a child and metadata
    "world": ('    def Scope "Things"',
              '    def Xform "Lamp" (\n        kind = "component"\n    )\n    {\n'
              '        custom string note = "hand-made"\n'
              '        def Cube "Shade"\n        {\n            double size = 0.5\n        }\n'
              '    }\n\n    def Scope "Things"'),
}  # fmt: skip
ROOMS_EDIT = (
    '    uniform string cuvr:name = "closet"\n',
    '    uniform string cuvr:name = "closet"\n    custom int[] acoustics:modes = [1, 2, 3]\n'
    '\n    def Sphere "Ball"\n    {\n        double radius = 0.25\n    }\n',
)


@pytest.mark.parametrize("suffix", [".usda", ".usdc"])
def test_unknown_attributes_and_prims_survive_load_and_save(tmp_path, suffix):
    world = rich_world()
    source = tmp_path / "rich.usda"
    save_world(world, source)
    for old, new in HAND_EDITS.values():
        _hand_edit(source, old, new)
    _hand_edit(rooms_layer_path(source), *ROOMS_EDIT)
    source.write_text(source.read_text() + '\ndef "Elsewhere"\n{\n    int answer = 42\n}\n')

    loaded = load_world(source)
    assert_same_world(world, loaded.with_changes(extras={}))
    assert loaded.extras[HALL]["foo"] == ("float", 3.0)
    assert loaded.extras[HALL]["lamp"] == ("relationship", ("/World/Lamp",))
    assert list(loaded.extras["/World/Rooms/closet"]["acoustics:modes"][1]) == [1, 2, 3]
    assert set(loaded.extras) >= {"/World/Lamp", "/Elsewhere", "/World/Rooms/closet/Ball"}

    copy = tmp_path / f"copy{suffix}"
    save_world(loaded, copy)
    again = load_world(copy)
    assert_same_world(loaded, again)  # extras included
    stage = open_stage(copy)
    assert stage.GetPrimAtPath("/Elsewhere").GetAttribute("answer").Get() == 42
    shade = stage.GetPrimAtPath("/World/Lamp/Shade")
    assert shade.GetTypeName() == "Cube" and shade.GetAttribute("size").Get() == 0.5
    assert Usd.ModelAPI(stage.GetPrimAtPath("/World/Lamp")).GetKind() == "component"
    assert stage.GetPrimAtPath(HALL).GetRelationship("lamp").GetTargets() == [
        Sdf.Path("/World/Lamp")
    ]
    assert stage.GetPrimAtPath("/World/Rooms/closet/Ball").GetAttribute("radius").Get() == 0.25


def test_one_room_loads_alone(tmp_path):
    world = rich_world()
    path = tmp_path / "rich.usdc"
    save_world(world, path)
    stage = Usd.Stage.Open(str(path), Usd.Stage.LoadNone)
    rooms = stage.GetPrimAtPath("/World/Rooms").GetAllChildren()  # unloaded ones too
    assert [p.GetName() for p in rooms] == list(world.room_names)
    assert not any(p.HasAPI(usd_schema.ROOM_API) for p in rooms)
    assert not stage.GetPrimAtPath(HALL).GetAttribute("cuvr:walls:v0").IsValid()

    stage.Load(HALL)
    loaded = [p.GetName() for p in rooms if p.HasAPI(usd_schema.ROOM_API)]
    assert loaded == ["hall"]
    hall = stage.GetPrimAtPath(HALL)
    own = np.flatnonzero(world.walls["front"] == 0)
    assert np.array_equal(np.asarray(hall.GetAttribute("cuvr:walls:id").Get()), own)
    v0 = np.asarray(hall.GetAttribute("cuvr:walls:v0").Get())
    # the world-wide vertices come with the root layer, so the room's walls have coordinates
    x = np.asarray(stage.GetPrimAtPath("/World").GetAttribute("cuvr:vertices:x").Get())
    assert np.array_equal(x[v0], world.vertices["x"][world.walls["v0"][own]])
    assert hall.GetChild("Geometry").GetChild("Floor").IsA("Mesh")
    assert not stage.GetPrimAtPath("/World/Rooms/closet/Geometry")


def test_schema_plugin_is_registered_and_matches_the_model():
    registry = Usd.SchemaRegistry()
    for name, (_, columns) in usd_schema.SCHEMAS.items():
        schema_type = Usd.SchemaRegistry.GetTypeFromSchemaTypeName(name)
        assert Usd.SchemaRegistry.IsAppliedAPISchema(schema_type)
        definition = registry.FindAppliedAPIPrimDefinition(name)
        assert set(definition.GetPropertyNames()) == {c.attribute for c in columns}
    assert usd_schema.SCHEMA_FILE.read_text() == usd_schema.schema_text()
    # wall and thing schemas hold one array per model column
    walls = registry.FindAppliedAPIPrimDefinition(usd_schema.WALLS_API).GetPropertyNames()
    assert {n.removeprefix("cuvr:walls:") for n in walls} == {*WALL_DTYPE.names, "id"}


def test_schema_fallbacks_fill_unauthored_room_attributes(tmp_path):
    save_world(rich_world(), tmp_path / "rich.usda")
    _hand_edit(
        rooms_layer_path(tmp_path / "rich.usda"),
        "    uniform int cuvr:ceiling_tex = ",
        "    uniform int cuvr:ignored = ",
    )
    stage = open_stage(tmp_path / "rich.usda")
    attribute = stage.GetPrimAtPath(HALL).GetAttribute("cuvr:ceiling_tex")
    assert not attribute.HasAuthoredValue() and attribute.Get() == -1
    assert load_world(tmp_path / "rich.usda").rooms["ceiling_tex"][0] == -1


def test_packaging_ships_the_schema_files():
    text = (Path(__file__).parents[2] / "pyproject.toml").read_text()
    assert '"*" = ["*.usda", "*.png", "*.json"' in text  # covers worlds/usd_schema/*
    for name in ("plugInfo.json", "generatedSchema.usda"):
        assert (usd_schema.SCHEMA_DIR / name).is_file()
    assert (usd_schema.SCHEMA_DIR / "__init__.py").is_file()  # a package, so package-data applies


def test_a_100k_wall_world_round_trips(tmp_path):
    world = lattice_world(32, 32, 50)
    assert len(world.walls) > 100_000
    save_world(world, tmp_path / "big.usdc", geometry=False)
    assert_same_world(world, load_world(tmp_path / "big.usdc"))


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def _broken_files(tmp_path: Path) -> dict[str, Path]:
    save_world(rich_world(), tmp_path / "good.usda")
    save_world(rich_world(), tmp_path / "good.usdc")
    good_text = (tmp_path / "good.usda").read_text()
    good_binary = (tmp_path / "good.rooms.usdc").read_bytes()
    broken = {
        "missing": tmp_path / "nothing.usda",
        "wrong extension": _write(tmp_path / "world.json", b"{}"),
        "garbage text": _write(tmp_path / "garbage.usda", b"\x00\xff not usd at all"),
        "truncated text": _write(tmp_path / "cut.usda", good_text[: len(good_text) // 2].encode()),
        "garbage binary": _write(tmp_path / "bin.usdc", b"PXR-USDC" + bytes(64)),
    }
    for name in ("cut", "bin", "garbage"):
        rooms_layer_path(tmp_path / f"{name}.usda").write_text(
            (tmp_path / "good.rooms.usda").read_text()
        )
    rooms_layer_path(tmp_path / "bin.usdc").write_bytes(good_binary)
    (tmp_path / "norooms.usda").write_text(good_text.replace("good.rooms", "norooms.rooms"))
    broken["missing rooms layer"] = tmp_path / "norooms.usda"
    (tmp_path / "cutrooms.usdc").write_bytes((tmp_path / "good.usdc").read_bytes())
    rooms_layer_path(tmp_path / "cutrooms.usdc").write_bytes(good_binary[: len(good_binary) // 3])
    broken["truncated rooms layer"] = tmp_path / "cutrooms.usdc"
    return broken


def test_broken_files_raise_one_line_world_errors(tmp_path):
    for label, path in _broken_files(tmp_path).items():
        with pytest.raises(WorldError) as caught:
            load_world(path)
        message = str(caught.value)
        assert "\n" not in message, label
        assert path.stem.split(".")[0] in message, label


def test_mismatched_arrays_name_the_room_and_attribute(tmp_path):
    save_world(rich_world(), tmp_path / "w.usda")
    rooms = rooms_layer_path(tmp_path / "w.usda")
    text = rooms.read_text()
    start = text.index("uniform int[] cuvr:walls:flags = [") + len(
        "uniform int[] cuvr:walls:flags = ["
    )
    rooms.write_text(text[:start] + "1, " + text[start:])  # one flag too many in the hall
    with pytest.raises(WorldError, match=r"/World/Rooms/hall: its arrays differ in length"):
        load_world(tmp_path / "w.usda")
    as_strings = re.sub(
        r"uniform float\[\] cuvr:walls:front_xoff = \[([^\]]*)\]",
        lambda m: (
            "uniform string[] cuvr:walls:front_xoff = ["
            + ", ".join('"zero"' for _ in m.group(1).split(","))
            + "]"
        ),
        text,
        count=1,
    )
    rooms.write_text(as_strings)
    with pytest.raises(WorldError, match="cuvr:walls:front_xoff holds"):
        load_world(tmp_path / "w.usda")


@pytest.mark.parametrize(
    ("rooms", "intact", "damaged", "problem"),
    [
        (False, "string[] cuvr:channels:group", "string[] auvr:channels:group",
         "0 cuvr:channels:group values but 3"),
        (False, "uniform string[] cuvr:channels:group", "uniform0string[] cuvr:channels:group",
         "cuvr:channels:group holds a value that is not a string"),
        (True, "uniform int[] cuvr:walls:flags", "uniform0int[] cuvr:walls:flags",
         "cuvr:walls:flags holds a value that is not a int"),
    ],
)  # fmt: skip
def test_damaged_arrays_are_a_world_error(tmp_path, rooms, intact, damaged, problem):
    """Found by the mutation fuzz below in fresh clones: a renamed channel array, or an array
    USD could not parse under its type name, raised ValueError or TypeError."""
    save_world(rich_world(), tmp_path / "w.usda", geometry=False)
    layer = rooms_layer_path(tmp_path / "w.usda") if rooms else tmp_path / "w.usda"
    text = layer.read_text()
    assert intact in text
    layer.write_text(text.replace(intact, damaged))
    with pytest.raises(WorldError, match=re.escape(problem)):
        load_world(tmp_path / "w.usda")


@pytest.mark.parametrize(
    ("rooms", "intact", "damaged", "problem"),
    [
        (False, "uniform uchar[] cuvr:things:kind = [1,", "uniform int[] cuvr:things:kind = [-1,",
         "cuvr:things:kind holds -1, outside 0..255"),
        (False, "uniform uchar[] cuvr:things:kind = [1,", "uniform int[] cuvr:things:kind = [257,",
         "cuvr:things:kind holds 257, outside 0..255"),
        (True, "uniform int cuvr:floor_tex = 3", "uniform int64 cuvr:floor_tex = 4294967296",
         "cuvr:floor_tex holds 4294967296, outside"),
    ],
)  # fmt: skip
def test_integers_a_column_cannot_hold_are_refused_not_wrapped(
    tmp_path, rooms, intact, damaged, problem
):
    """An int array where a uchar one belongs loaded -1 as kind 255 (the thing vanished from
    the counts) and 257 as a spawn."""
    save_world(rich_world(), tmp_path / "w.usda", geometry=False)
    layer = rooms_layer_path(tmp_path / "w.usda") if rooms else tmp_path / "w.usda"
    text = layer.read_text()
    assert intact in text
    layer.write_text(text.replace(intact, damaged, 1))
    with pytest.raises(WorldError, match=re.escape(problem)):
        load_world(tmp_path / "w.usda")


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.data())
def test_mutated_files_load_or_raise_world_error(tmp_path_factory, data):
    folder = tmp_path_factory.mktemp("fuzz")
    save_world(rich_world(), folder / "w.usda", geometry=False)
    target = data.draw(st.sampled_from([folder / "w.usda", rooms_layer_path(folder / "w.usda")]))
    text = bytearray(target.read_bytes())
    for _ in range(data.draw(st.integers(1, 6))):
        position = data.draw(st.integers(0, len(text) - 1))
        text[position] = data.draw(st.sampled_from(b'[]{}()"=,0-9aZ:@<>/ \n'))
    target.write_bytes(bytes(text))
    try:
        load_world(folder / "w.usda")
    except WorldError as error:
        assert "\n" not in str(error)


def test_textures_load_and_bad_ones_are_reported(tmp_path, caplog):
    import cv2

    world = build_world([RoomSpec("room", [(0, 0), (4, 0), (4, 4), (0, 4)])])
    (tmp_path / "textures").mkdir()
    picture = np.zeros((8, 16, 3), np.uint8)
    picture[..., 0] = 255  # red in RGB
    cv2.imwrite(str(tmp_path / "textures" / "wall.png"), picture[..., ::-1])
    (tmp_path / "textures" / "floor.png").write_bytes(b"not a png")
    save_world(world, tmp_path / "w.usda")
    images = load_textures(world, tmp_path / "w.usda")
    assert set(images) == {"wall"}
    assert images["wall"].shape == (8, 16, 3) and images["wall"].dtype == np.uint8
    assert (images["wall"][..., 0] == 255).all() and (images["wall"][..., 2] == 0).all()
    logged = caplog.text
    assert "floor" in logged and "not a readable image" in logged
    assert "ceiling" in logged and "missing" in logged


def _newer(world: World) -> World:
    return replace(world, version=world.version + 1, things=world.things[:-1])


@pytest.mark.parametrize("fault", [KeyboardInterrupt, PermissionError])
def test_a_save_whose_last_rename_fails_leaves_the_old_world(tmp_path, monkeypatch, fault):
    old, path = rich_world(), tmp_path / "w.usda"
    save_world(old, path)
    before = sorted(p.name for p in tmp_path.iterdir())
    real_replace = os.replace

    def fail_on_the_root(source, target):  # after the rooms layer is in place
        if Path(target) == path:
            raise fault
        real_replace(source, target)

    monkeypatch.setattr(os, "replace", fail_on_the_root)
    with pytest.raises(fault):
        save_world(_newer(old), path)
    monkeypatch.undo()
    assert world_differences(old, load_world(path)) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_a_new_world_whose_last_rename_fails_leaves_no_file(tmp_path, monkeypatch):
    path, real_replace = tmp_path / "w.usdc", os.replace

    def fail_on_the_root(source, target):
        if Path(target) == path:
            raise OSError(28, "No space left on device")
        real_replace(source, target)

    monkeypatch.setattr(os, "replace", fail_on_the_root)
    with pytest.raises(OSError):
        save_world(rich_world(), path)
    assert list(tmp_path.iterdir()) == []


CRASH_BETWEEN_THE_RENAMES = """
import os, sys
from dataclasses import replace
from pathlib import Path
from worlds.usd_store import load_world, save_world
path = Path(sys.argv[1])
world = load_world(path)
real_replace = os.replace
def die_before_the_root(source, target):
    if Path(target) == path:
        os._exit(9)  # no exception handler, no finally: as a kill or a power cut
    real_replace(source, target)
os.replace = die_before_the_root
save_world(replace(world, version=world.version + 1, things=world.things[:-1]), path)
"""


def test_a_save_killed_between_its_two_files_is_refused_and_recoverable(tmp_path):
    old, path = rich_world(), tmp_path / "w.usda"
    save_world(old, path)
    crashed = subprocess.run(
        [sys.executable, "-c", CRASH_BETWEEN_THE_RENAMES, str(path)],
        cwd=Path(__file__).parents[2], capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert crashed.returncode == 9, crashed.stderr
    kept = tmp_path / ".w.rooms.usda.previous"
    with pytest.raises(WorldError, match=r"w\.rooms\.usda is from another save") as refused:
        load_world(path)
    assert (
        refused.value.hint
        == f"the rooms layer saved with it is kept as {kept.name}: move it over w.rooms.usda"
    )
    kept.replace(rooms_layer_path(path))
    assert world_differences(old, load_world(path)) == []


def test_a_whole_save_keeps_no_old_layer_and_is_reproducible(tmp_path):
    world, path = rich_world(), tmp_path / "w.usdc"
    save_world(world, path)
    first = [p.read_bytes() for p in (path, rooms_layer_path(path))]
    save_world(world, path)
    assert [p.read_bytes() for p in (path, rooms_layer_path(path))] == first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w.rooms.usdc", "w.usdc"]


def test_layers_of_two_worlds_are_refused_together(tmp_path):
    one, other = tmp_path / "one.usda", tmp_path / "other.usda"
    save_world(rich_world(), one)
    save_world(lattice_world(2, 2), other)
    rooms_layer_path(other).replace(rooms_layer_path(one))
    with pytest.raises(WorldError, match="from another save") as refused:
        load_world(one)
    assert "restore both files from one save" in refused.value.hint


def test_a_rooms_layer_or_another_tools_file_is_named_for_what_it_is(tmp_path):
    """Both were 'NAME.rooms.usda: no such file', as if a world had lost its rooms."""
    save_world(rich_world(), tmp_path / "w.usda")
    with pytest.raises(WorldError, match=r"w\.rooms\.usda: is a world's rooms layer") as given:
        load_world(rooms_layer_path(tmp_path / "w.usda"))
    assert given.value.hint == "give its world, w.usda"
    (tmp_path / "cube.usda").write_text('#usda 1.0\ndef Xform "Cube" {}\n')
    with pytest.raises(WorldError, match=r"cube\.usda: is not a cuvr world"):
        load_world(tmp_path / "cube.usda")
