"""Apply a batch of edit operations (`protocol.scene` ops) to a world, all or nothing.

Each operation is a pure World -> World step over the struct-of-arrays tables; a batch is their
composition. An operation that cannot apply (a wall or room that does not exist) raises
`EditError`; the server refuses a batch whose result the validator rejects, whole.
Texture fields: "" keeps the current texture, "-" clears it (Doom's "no texture").
"""

from __future__ import annotations

import ipaddress
from collections.abc import Callable, Sequence

import numpy as np

from protocol import scene
from scene_server.allocation import DEFAULT_NETWORK, DEFAULT_ROOM_PORT
from worlds.model import (
    NO_INDEX,
    ROOM_DTYPE,
    THING_DTYPE,
    VERTEX_DTYPE,
    WALL_DTYPE,
    Channel,
    Texture,
    ThingKind,
    World,
    empty,
)

Point = tuple[float, float]
SIDES = ("front", "back")
PARTS = ("upper", "middle", "lower")
KEEP, CLEAR = "", "-"


class EditError(ValueError):
    """An operation that does not apply to the world as it stands; says which and why."""

    def __init__(self, index: int, op: str, problem: str) -> None:
        super().__init__(f"operation {index} ({op}): {problem}")
        self.index, self.op, self.problem = index, op, problem


# -- table helpers -----------------------------------------------------------------------------


def _check_index(table: np.ndarray, index: int, what: str) -> int:
    if not 0 <= index < len(table):
        raise LookupError(f"{what} {index} does not exist (the world has {len(table)})")
    return index


def _vertex(world: World, point: Point) -> tuple[World, int]:
    """The index of the vertex at `point`, appending one if none is there exactly."""
    x, y = float(point[0]), float(point[1])
    same = np.flatnonzero((world.vertices["x"] == x) & (world.vertices["y"] == y))
    if len(same):
        return world, int(same[0])
    row = np.zeros(1, VERTEX_DTYPE)
    row["x"], row["y"] = x, y
    return world.with_changes(vertices=np.concatenate([world.vertices, row])), len(world.vertices)


def _texture(world: World, name: str) -> tuple[World, int]:
    """The index of texture `name` ("-": none), declaring it if the world lacks it."""
    if name == CLEAR:
        return world, NO_INDEX
    if name in world.texture_names:
        return world, world.texture_index(name)
    textures = (*world.textures, Texture(name, f"textures/{name}.png"))
    return world.with_changes(textures=textures), len(world.textures)


def _string(table: tuple[str, ...], value: str) -> tuple[tuple[str, ...], int]:
    if value in table:
        return table, table.index(value)
    return (*table, value), len(table)


# -- walls -------------------------------------------------------------------------------------


def add_wall(world: World, op: scene.AddWall) -> World:
    _check_index(world.rooms, op.room, "room")
    if op.back != NO_INDEX:
        _check_index(world.rooms, op.back, "room")
    world, a = _vertex(world, (op.x0, op.y0))
    world, b = _vertex(world, (op.x1, op.y1))
    world, texture = _texture(world, op.texture or CLEAR)
    row = empty(WALL_DTYPE, 1)
    row["v0"], row["v1"], row["front"], row["back"] = a, b, op.room, op.back
    row["flags"] = op.flags
    if op.back == NO_INDEX:
        row["front_middle"] = texture
    else:
        row["front_upper"] = row["front_lower"] = row["back_upper"] = row["back_lower"] = texture
    return world.with_changes(walls=np.concatenate([world.walls, row]))


def move_wall(world: World, op: scene.MoveWall) -> World:
    """Drag a wall: its two vertices move, and with them every wall sharing them."""
    _check_index(world.walls, op.wall, "wall")
    vertices = world.vertices.copy()
    for column, x, y in (("v0", op.x0, op.y0), ("v1", op.x1, op.y1)):
        vertex = world.walls[column][op.wall]
        vertices["x"][vertex], vertices["y"][vertex] = x, y
    return world.with_changes(vertices=vertices)


def delete_wall(world: World, op: scene.DeleteWall) -> World:
    _check_index(world.walls, op.wall, "wall")
    return world.with_changes(walls=np.delete(world.walls, op.wall))


def set_wall_textures(world: World, op: scene.SetWallTextures) -> World:
    _check_index(world.walls, op.wall, "wall")
    walls = world.walls.copy()
    side = SIDES[op.side]
    for part, name in zip(PARTS, (op.upper, op.middle, op.lower), strict=True):
        if name != KEEP:
            world, walls[f"{side}_{part}"][op.wall] = _texture(world, name)
    return world.with_changes(walls=walls)


# -- rooms -------------------------------------------------------------------------------------


def add_room(world: World, op: scene.AddRoom) -> World:
    """A room with no walls yet: the same batch adds them with AddWall."""
    if op.name in world.room_names:
        raise LookupError(f"a room named {op.name!r} already exists")
    row = empty(ROOM_DTYPE, 1)
    row["floor"], row["ceiling"], row["light"] = op.floor, op.ceiling, op.light
    channels = (*world.channels, _next_channel(world))
    row["channel"] = len(world.channels)
    row["absorption"] = float(np.mean(world.rooms["absorption"])) if len(world.rooms) else 0.6
    world, row["floor_tex"] = _texture(world, op.floor_texture or CLEAR)
    world, row["ceiling_tex"] = _texture(world, op.ceiling_texture or CLEAR)
    return world.with_changes(
        rooms=np.concatenate([world.rooms, row]),
        room_names=(*world.room_names, op.name),
        channels=channels,
    )


def _next_channel(world: World) -> Channel:
    """A new room's channel request: the group after the world's highest, or the default
    range's first. The server allocates another if it is taken."""
    groups = [int(ipaddress.IPv4Address(c.group)) for c in world.channels if c.is_valid()]
    port = world.channels[0].port if world.channels else DEFAULT_ROOM_PORT
    start = max(groups, default=int(DEFAULT_NETWORK.network_address)) + 1
    return Channel(str(ipaddress.IPv4Address(start)), port)


def remove_room(world: World, op: scene.RemoveRoom) -> World:
    """Remove a room and its own walls; portals into it become solid walls of the other room."""
    room = _check_index(world.rooms, op.room, "room")
    walls = world.walls[~((world.walls["front"] == room) & (world.walls["back"] == NO_INDEX))]
    _flip_walls(walls, walls["front"] == room)
    walls["back"][walls["back"] == room] = NO_INDEX
    for side in SIDES:
        walls[side][walls[side] > room] -= 1
    return world.with_changes(
        walls=walls,
        rooms=np.delete(world.rooms, room),
        room_names=world.room_names[:room] + world.room_names[room + 1 :],
    )


def _flip_walls(walls: np.ndarray, mask: np.ndarray) -> None:
    """Swap direction and sides of the masked walls, so their back becomes their front."""
    pairs = [("v0", "v1"), ("front", "back"), ("front_xoff", "back_xoff")]
    pairs += [("front_yoff", "back_yoff"), *((f"front_{p}", f"back_{p}") for p in PARTS)]
    for a, b in pairs:
        walls[a][mask], walls[b][mask] = walls[b][mask], walls[a][mask].copy()


def set_heights(world: World, op: scene.SetHeights) -> World:
    _check_index(world.rooms, op.room, "room")
    rooms = world.rooms.copy()
    rooms["floor"][op.room], rooms["ceiling"][op.room] = op.floor, op.ceiling
    return world.with_changes(rooms=rooms)


def set_flat_textures(world: World, op: scene.SetFlatTextures) -> World:
    _check_index(world.rooms, op.room, "room")
    rooms = world.rooms.copy()
    for column, name in (("floor_tex", op.floor), ("ceiling_tex", op.ceiling)):
        if name != KEEP:
            world, rooms[column][op.room] = _texture(world, name)
    return world.with_changes(rooms=rooms)


def set_channel(world: World, op: scene.SetChannel) -> World:
    """Request a channel for a room (the server allocates another if it cannot honour it)."""
    _check_index(world.rooms, op.room, "room")
    channel = Channel(op.group, op.port)
    channels = world.channels if channel in world.channels else (*world.channels, channel)
    rooms = world.rooms.copy()
    rooms["channel"][op.room] = channels.index(channel)
    return world.with_changes(rooms=rooms, channels=channels)


# -- exhibits ----------------------------------------------------------------------------------


def add_exhibit(world: World, op: scene.AddExhibit) -> World:
    row = empty(THING_DTYPE, 1)
    row["kind"], row["x"], row["y"], row["z"] = ThingKind.EXHIBIT, op.x, op.y, op.z
    row["angle"], row["width"], row["height"] = op.angle, op.width, op.height
    sources, row["ref"] = _string(world.sources, op.source)
    return world.with_changes(things=np.concatenate([world.things, row]), sources=sources)


def _exhibit(world: World, thing: int) -> int:
    _check_index(world.things, thing, "thing")
    if world.things["kind"][thing] != ThingKind.EXHIBIT:
        raise LookupError(f"thing {thing} is not an exhibit")
    return thing


def move_exhibit(world: World, op: scene.MoveExhibit) -> World:
    thing = _exhibit(world, op.thing)
    things = world.things.copy()
    for column in ("x", "y", "z", "angle"):
        things[column][thing] = getattr(op, column)
    return world.with_changes(things=things)


def remove_exhibit(world: World, op: scene.RemoveExhibit) -> World:
    return world.with_changes(things=np.delete(world.things, _exhibit(world, op.thing)))


APPLY: dict[type[scene.Op], Callable[[World, scene.Op], World]] = {
    scene.AddWall: add_wall,
    scene.MoveWall: move_wall,
    scene.DeleteWall: delete_wall,
    scene.SetWallTextures: set_wall_textures,
    scene.SetFlatTextures: set_flat_textures,
    scene.AddRoom: add_room,
    scene.RemoveRoom: remove_room,
    scene.SetHeights: set_heights,
    scene.SetChannel: set_channel,
    scene.AddExhibit: add_exhibit,
    scene.MoveExhibit: move_exhibit,
    scene.RemoveExhibit: remove_exhibit,
}


def apply_operations(world: World, operations: Sequence[scene.Op]) -> World:
    """Apply operations in order; EditError names the first that does not apply."""
    for index, op in enumerate(operations):
        try:
            world = APPLY[type(op)](world, op)
        except LookupError as error:
            raise EditError(index, type(op).__name__, str(error)) from None
    return world
