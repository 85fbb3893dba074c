"""The committed sample worlds load, stand alone and show what each application needs."""

import importlib.util

import numpy as np
import pytest

from worlds import samples
from worlds.compare import world_differences
from worlds.errors import WorldError
from worlds.geometry import room_meshes
from worlds.model import NO_INDEX, ThingKind, WallFlag
from worlds.samples import make_samples
from worlds.usd_store import load_textures, load_world, rooms_layer_path, save_world

NAMES = ("dungeon", "mall", "museum", "office")


@pytest.fixture(scope="module")
def worlds():
    return {name: load_world(samples.path(name)) for name in NAMES}


def test_the_four_samples_are_listed():
    assert samples.list_samples() == NAMES
    with pytest.raises(WorldError, match="no such sample"):
        samples.path("atlantis")


@pytest.mark.parametrize("name", NAMES)
def test_sample_is_a_small_connected_world(worlds, name):
    world = worlds[name]
    assert len(world.rooms) >= 5
    assert len(set(world.rooms["channel"].tolist())) == len(world.rooms)  # a channel per room
    assert all(channel.is_valid() for channel in world.channels)
    assert (world.things["kind"] == ThingKind.SPAWN).sum() >= 2
    # every room can be reached from the first through portals
    portals = world.walls[world.walls["back"] != NO_INDEX]
    reached, frontier = {0}, [0]
    while frontier:
        room = frontier.pop()
        for a, b in zip(portals["front"], portals["back"], strict=True):
            for here, there in ((a, b), (b, a)):
                if here == room and there not in reached:
                    reached.add(int(there))
                    frontier.append(int(there))
    assert reached == set(range(len(world.rooms)))
    images = load_textures(world, samples.path(name))
    assert set(images) == set(world.texture_names)
    assert all(image.shape == (64, 64, 3) for image in images.values())


def test_museum_has_exhibits_showing_images_in_several_galleries(worlds):
    from worlds.compiled import compile_world

    world = worlds["museum"]
    compiled = compile_world(world)
    exhibits = world.things[world.things["kind"] == ThingKind.EXHIBIT]
    refs = [world.sources[r] for r in exhibits["ref"]]
    images = [r for r in refs if r in world.texture_names]
    assert len(images) >= 4
    galleries = {compiled.room_at(x, y) for x, y in zip(exhibits["x"], exhibits["y"], strict=True)}
    assert len(galleries - {NO_INDEX}) >= 3
    assert np.all(exhibits["width"] > 0) and np.all(exhibits["height"] > 0)


def test_mall_shops_open_off_the_concourse(worlds):
    world = worlds["mall"]
    concourse = world.room_names.index("concourse")
    portals = world.walls[world.walls["back"] != NO_INDEX]
    pairs = zip(portals["front"].tolist(), portals["back"].tolist(), strict=True)
    shops = {b if a == concourse else a for a, b in pairs if concourse in (a, b)}
    assert shops == set(range(len(world.rooms))) - {concourse}


def test_office_corridor_has_windows_into_offices(worlds):
    world = worlds["office"]
    corridor = world.room_names.index("corridor")
    windows = world.walls[(world.walls["flags"] & WallFlag.WINDOW) != 0]
    assert len(windows) == 4
    assert set(windows["front"].tolist()) == {corridor}
    assert np.all(windows["back"] == NO_INDEX)  # a window is solid: video, not a passage
    sources = {world.sources[s] for s in windows["source"]}
    assert "camera:office-dave" in sources and all(s.startswith("camera:office-") for s in sources)


def test_dungeon_has_steps_a_door_and_the_cylinder(worlds):
    world = worlds["dungeon"]
    assert len(set(world.rooms["floor"].tolist())) >= 4
    assert ((world.walls["flags"] & WallFlag.DOOR) != 0).any()
    cylinders = world.things[world.things["kind"] == ThingKind.CYLINDER]
    assert len(cylinders) == 1 and cylinders["facets"][0] >= 3 and cylinders["radius"][0] > 0
    # upper and lower portal parts: more wall quads than walls have sides facing rooms
    solid = int((world.walls["back"] == NO_INDEX).sum())
    quads = sum(len(mesh.wall_quads) for mesh in room_meshes(world))
    assert quads > solid


def test_samples_match_their_generator(worlds):
    for name, make in make_samples.SAMPLES.items():
        assert world_differences(make_samples.with_shared_textures(make()), worlds[name]) == []
    assert sum(p.stat().st_size for p in samples.SAMPLES_DIR.rglob("*") if p.is_file()) < 1_000_000


def test_samples_survive_a_round_trip(worlds, tmp_path):
    for name, world in worlds.items():
        save_world(world, tmp_path / f"{name}.usdc")
        assert rooms_layer_path(tmp_path / f"{name}.usdc").is_file()
        assert world_differences(world, load_world(tmp_path / f"{name}.usdc")) == []


@pytest.mark.skipif(importlib.util.find_spec("worlds.validate") is None, reason="no validator yet")
@pytest.mark.parametrize("name", NAMES)
def test_samples_are_valid(worlds, name):
    from worlds.validate import has_errors, validate

    findings = validate(worlds[name])
    assert not has_errors(findings), [f.message for f in findings]
