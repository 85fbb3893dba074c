"""Edit operations on the world model, checked by the real validator."""

import numpy as np
import pytest

from protocol import scene
from scene_server.edits import EditError, apply_operations
from worlds.builder import RoomSpec, build_world
from worlds.compiled import compile_world
from worlds.model import NO_INDEX, ThingKind
from worlds.validate import has_errors, validate


def _room(world, name):
    return world.room_names.index(name)


def test_a_room_added_wall_by_wall_is_valid_and_joins_the_world(gallery):
    # A closet south of the hub, sharing nothing: four solid walls, clockwise seen from above.
    corners = [(0.0, -4.0), (0.0, -1.0), (3.0, -1.0), (3.0, -4.0)]
    walls = [
        scene.AddWall(len(gallery.rooms), *a, *b, -1, 0, "wall")
        for a, b in zip(corners, corners[1:] + corners[:1], strict=True)
    ]
    ops = [scene.AddRoom("closet", 0.0, 2.5, "floor", "ceiling", 0.5), *walls]
    world = apply_operations(gallery, ops)
    assert not has_errors(validate(world)), [f.message for f in validate(world)]
    assert compile_world(world).room_at(1.5, -2.5) == _room(world, "closet")
    assert len(world.channels) == len(gallery.channels) + 1  # it asks for a channel of its own


def test_removing_a_room_turns_its_portals_into_walls_of_the_neighbour(gallery):
    north = _room(gallery, "north")
    world = apply_operations(gallery, [scene.RemoveRoom(north)])
    assert "north" not in world.room_names
    hub, bend = _room(world, "hub"), _room(world, "bend")
    # Nothing refers to a room that is gone, and hub and bend now face solid walls.
    assert world.walls["front"].max() < len(world.rooms)
    assert world.walls["back"].max() < len(world.rooms)
    compiled = compile_world(world)
    assert compiled.room_at(5.0, 5.0) == hub and compiled.room_at(10.0, 17.0) == bend
    assert compiled.room_at(5.0, 15.0) == NO_INDEX
    assert not has_errors(validate(world)), [f.message for f in validate(world)]


def test_exhibits_move_and_go(gallery):
    exhibit = int(np.flatnonzero(gallery.things["kind"] == ThingKind.EXHIBIT)[0])
    world = apply_operations(gallery, [scene.MoveExhibit(exhibit, 12.0, 7.9, 1.0, 0.5)])
    assert (world.things["x"][exhibit], world.things["angle"][exhibit]) == (12.0, np.float32(0.5))
    world = apply_operations(world, [scene.RemoveExhibit(exhibit)])
    assert not (world.things["kind"] == ThingKind.EXHIBIT).any()
    with pytest.raises(EditError, match="not an exhibit"):
        apply_operations(gallery, [scene.RemoveExhibit(0)])  # thing 0 is the spawn


def test_textures_and_channels(gallery):
    ops = [
        scene.SetWallTextures(0, 0, "", "marble", "-"),
        scene.SetFlatTextures(1, "tiles", ""),
        scene.SetChannel(2, "239.255.9.9", 50100),
    ]
    world = apply_operations(gallery, ops)
    wall = world.walls[0]
    assert world.textures[wall["front_middle"]].name == "marble"
    assert (
        wall["front_lower"] == NO_INDEX and wall["front_upper"] == gallery.walls[0]["front_upper"]
    )
    assert world.textures[world.rooms["floor_tex"][1]].name == "tiles"
    assert world.rooms["ceiling_tex"][1] == gallery.rooms["ceiling_tex"][1]
    channel = world.channels[world.rooms["channel"][2]]
    assert (channel.group, channel.port) == ("239.255.9.9", 50100)


def test_an_operation_on_a_missing_element_names_it():
    world = build_world([RoomSpec("only", [(0, 0), (1, 0), (1, 1), (0, 1)])])
    with pytest.raises(EditError, match=r"operation 1 \(MoveWall\): wall 40"):
        apply_operations(world, [scene.SetHeights(0, 0.0, 2.0), scene.MoveWall(40, 0, 0, 1, 1)])
