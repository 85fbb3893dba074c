"""The canonical world store: a USD stage, one payload per room.

A world saved as `plaza.usda` (or `.usdc`) is two layers side by side:

- `plaza.usda`, the root layer: `/World` (CuvrWorldAPI: name, version, the world-wide vertex
  array and the texture, channel, link and source tables), `/World/Things` (CuvrThingsAPI, one
  array per thing column) and one stub prim per room under `/World/Rooms`, in room order, each
  carrying a payload;
- `plaza.rooms.usda`, the rooms layer the payloads point into: per room a root prim with
  CuvrRoomAPI (scalar properties) and CuvrWallsAPI (one array per wall column, for the walls
  whose front side faces the room, plus `cuvr:walls:id`, each wall's row in the world's wall
  table), and the derived `Geometry` meshes (walls, floor, ceiling) that usdview and Blender
  show.

Both layers carry the same save mark in their layer data (`cuvr:save`), and a root and a
rooms layer from different saves are refused together. A save whose root fails to go in
place puts the old rooms layer back; for a crash between the two renames, the old rooms
layer is kept beside them (`worlds.staged.previous_path`) and the refusal names it.

Vertices are world-wide (in the always-loaded root layer) so walls keep their shared vertex
indices; a room loaded alone still has every coordinate it needs. Opening the root with
`Usd.Stage.LoadNone` and loading one room path loads that room's data and nothing else.

Anything this module does not understand survives a load and save through `World.extras`:
unknown attributes (type name and value) and relationships (target paths) on our prims, and
whole unknown prims (their spec subtree, as usda text, under the key `SPEC_KEY`).
"""

from __future__ import annotations

import hashlib
import logging
import re
from collections.abc import Iterator, Mapping
from pathlib import Path

import cv2
import numpy as np

from worlds import usd_schema
from worlds.errors import WorldError
from worlds.geometry import RoomMesh, room_meshes
from worlds.model import (
    ROOM_DTYPE,
    THING_DTYPE,
    VERTEX_DTYPE,
    WALL_DTYPE,
    Channel,
    Texture,
    World,
)
from worlds.staged import previous_path, staged
from worlds.usd_schema import (
    ROOM_API,
    ROOM_COLUMNS,
    THING_COLUMNS,
    THINGS_API,
    WALL_COLUMNS,
    WALL_ID,
    WALLS_API,
    WORLD_API,
    WORLD_COLUMNS,
    Column,
)

usd_schema.register()

from pxr import Sdf, Tf, Usd, UsdGeom, Vt  # noqa: E402  (the schemas must register first)

log = logging.getLogger(__name__)

FORMATS = (".usda", ".usdc")
WORLD_PATH = Sdf.Path("/World")
TEXTURE_PATHS = "cuvr:textures:path"
ROOMS_PATH = WORLD_PATH.AppendChild("Rooms")
THINGS_PATH = WORLD_PATH.AppendChild("Things")
GEOMETRY = "Geometry"
SPEC_KEY = "__spec__"  # extras key holding an unknown prim's spec subtree as usda text
FORMAT_VERSION = 1
# Both layers of one save carry the same mark (a digest of what was saved), so a root and a
# rooms layer from different saves are told apart on loading.
SAVE_MARK_KEY = "cuvr:save"

_ARRAY_TYPES = {
    "int[]": Vt.IntArray,
    "uchar[]": Vt.UCharArray,
    "float[]": Vt.FloatArray,
    "double[]": Vt.DoubleArray,
}
_ACCEPTED_KINDS = {"i": "iub", "u": "iub", "f": "fiu"}  # model column kind -> stored kinds
_NUMPY_TYPES = {"int": np.int32, "uchar": np.uint8, "float": np.float32, "double": np.float64}


def rooms_layer_path(world_path: Path | str) -> Path:
    world_path = Path(world_path)
    return world_path.with_name(f"{world_path.stem}.rooms{world_path.suffix}")


def check_format(path: Path) -> None:
    """A world path must name one of FORMATS, in a name USD can write into the root as its
    rooms layer's asset path: USD refuses control characters there, and reads a backslash
    as a folder separator, so a world so named could not find its own rooms."""
    if path.suffix not in FORMATS:
        raise WorldError(str(path), f"unknown world format {path.suffix!r}", "use .usda or .usdc")
    if any(c == "\\" or not c.isprintable() for c in path.name):
        raise WorldError(repr(str(path)), "has a backslash or a control character in its name",
                         "name it without them")  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Saving


def save_world(world: World, path: Path | str, geometry: bool = True) -> None:
    """Write `world` as `path` plus its rooms layer; the format follows the extension."""
    path = Path(path)
    check_format(path)
    root = Sdf.Layer.CreateAnonymous(path.suffix)
    rooms = Sdf.Layer.CreateAnonymous(path.suffix)
    prim_names = room_prim_names(world.room_names)
    meshes = room_meshes(world) if geometry else ()
    mark = _save_mark(world, geometry)
    with Sdf.ChangeBlock():
        _author_root(root, world, prim_names, rooms_layer_path(path).name)
        _author_rooms(rooms, world, prim_names, meshes)
        _author_extras(root, world.extras)
        for layer in (root, rooms):
            layer.customLayerData = {**layer.customLayerData, SAVE_MARK_KEY: mark}
    # The rooms layer is renamed into place first: the root is what makes a world of it.
    targets = (rooms_layer_path(path), path)
    with staged(*targets) as temps:
        for layer, temp, target in zip((rooms, root), temps, targets, strict=True):
            _export(layer, temp, target)
    for target in targets:
        _forget_cached(target)


def _save_mark(world: World, geometry: bool) -> str:
    """The same for the same world saved the same way, so saving stays reproducible."""
    digest = hashlib.blake2b(digest_size=8)
    for array in (world.vertices, world.walls, world.rooms, world.things):
        digest.update(array.tobytes())
    fields = (world.room_names, world.textures, world.channels, world.links, world.sources)
    digest.update(repr((fields, world.name, world.version, geometry)).encode())
    return digest.hexdigest()


def _export(layer: Sdf.Layer, temp: Path, target: Path) -> None:
    try:
        written = layer.Export(str(temp))
    except Tf.ErrorException as error:
        raise WorldError(
            str(target),
            f"could not be written: {_usd_problem(error)}",
            "check the folder is writable and the disk not full",
        ) from None
    if not written:
        raise WorldError(str(target), "could not be written", "check the folder is writable")


def room_prim_names(room_names: tuple[str, ...]) -> tuple[str, ...]:
    """Valid, unique prim names for the rooms, in room order."""
    used: set[str] = set()
    names = []
    for name in room_names:
        base = Tf.MakeValidIdentifier(name) if name else "room"
        candidate, suffix = base, 2
        while candidate in used:
            candidate, suffix = f"{base}_{suffix}", suffix + 1
        used.add(candidate)
        names.append(candidate)
    return tuple(names)


def _forget_cached(path: Path) -> None:
    """Make a layer of this file that someone still holds in memory show what is on disk."""
    cached = Sdf.Layer.Find(str(path))
    if cached is not None:
        cached.Reload(force=True)


def _define(layer: Sdf.Layer, path: Sdf.Path, type_name: str = "", apis=()) -> Sdf.PrimSpec:
    spec = Sdf.CreatePrimInLayer(layer, path)
    spec.specifier = Sdf.SpecifierDef
    spec.typeName = type_name
    if apis:
        spec.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=list(apis)))
    return spec


def _set(spec: Sdf.PrimSpec, column: Column, value: object) -> None:
    attribute = Sdf.AttributeSpec(
        spec, column.attribute, Sdf.ValueTypeNames.Find(column.usd_type), Sdf.VariabilityUniform
    )
    attribute.default = value


def _array(column: Column, values: np.ndarray):
    return _ARRAY_TYPES[column.usd_type].FromNumpy(
        # A copy: views into structured arrays export a buffer format VtArray refuses.
        values.astype(_NUMPY_TYPES[column.usd_type[:-2]])
    )


def _world_values(world: World) -> dict[str, object]:
    return {
        "cuvr:name": world.name,
        "cuvr:version": int(world.version),
        "cuvr:vertices:x": Vt.DoubleArray.FromNumpy(world.vertices["x"].copy()),
        "cuvr:vertices:y": Vt.DoubleArray.FromNumpy(world.vertices["y"].copy()),
        "cuvr:textures:name": Vt.StringArray([t.name for t in world.textures]),
        TEXTURE_PATHS: Sdf.AssetPathArray([t.path for t in world.textures]),
        "cuvr:channels:group": Vt.StringArray([c.group for c in world.channels]),
        "cuvr:channels:port": Vt.IntArray([c.port for c in world.channels]),
        "cuvr:links": Vt.StringArray(list(world.links)),
        "cuvr:sources": Vt.StringArray(list(world.sources)),
    }


def _author_root(layer: Sdf.Layer, world: World, prim_names, rooms_file: str) -> None:
    layer.defaultPrim = WORLD_PATH.name
    layer.customLayerData = {"cuvr:format": FORMAT_VERSION}
    layer.pseudoRoot.SetInfo(UsdGeom.Tokens.upAxis, UsdGeom.Tokens.z)
    layer.pseudoRoot.SetInfo(UsdGeom.Tokens.metersPerUnit, 1.0)
    world_spec = _define(layer, WORLD_PATH, "Xform", [WORLD_API])
    values = _world_values(world)
    for column in WORLD_COLUMNS:
        _set(world_spec, column, values[column.attribute])
    rooms_spec = _define(layer, ROOMS_PATH, "Scope")
    orphans = ~np.isin(world.walls["front"], np.arange(len(world.rooms)))
    if orphans.any():  # walls without a valid front room (only a broken world has them)
        rooms_spec.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=[WALLS_API]))
        _set_walls(rooms_spec, world.walls, np.flatnonzero(orphans))
    for name in prim_names:
        stub = _define(layer, ROOMS_PATH.AppendChild(name), "Xform")
        stub.payloadList.Prepend(Sdf.Payload(f"./{rooms_file}", Sdf.Path(f"/{name}")))
    things_spec = _define(layer, THINGS_PATH, "Scope", [THINGS_API])
    for column in THING_COLUMNS:
        _set(things_spec, column, _array(column, world.things[column.column]))


def _set_walls(spec: Sdf.PrimSpec, walls: np.ndarray, rows: np.ndarray) -> None:
    _set(spec, WALL_ID, _array(WALL_ID, rows))
    for column in WALL_COLUMNS[1:]:
        _set(spec, column, _array(column, walls[column.column][rows]))


def _author_rooms(layer: Sdf.Layer, world: World, prim_names, meshes) -> None:
    walls_by_room = _rows_by_room(world.walls["front"], len(world.rooms))
    for room, name in enumerate(prim_names):
        spec = _define(layer, Sdf.Path(f"/{name}"), "Xform", [ROOM_API, WALLS_API])
        _set(spec, ROOM_COLUMNS[0], world.room_names[room])
        for column in ROOM_COLUMNS[1:]:
            _set(spec, column, world.rooms[column.column][room].item())
        _set_walls(spec, world.walls, walls_by_room[room])
        if meshes:
            _author_geometry(layer, spec.path.AppendChild(GEOMETRY), meshes[room])


def _rows_by_room(front: np.ndarray, room_count: int) -> list[np.ndarray]:
    order = np.argsort(front, kind="stable")
    bounds = np.searchsorted(front[order], np.arange(room_count + 1))
    return [order[bounds[r] : bounds[r + 1]] for r in range(room_count)]


def _author_geometry(layer: Sdf.Layer, path: Sdf.Path, mesh: RoomMesh) -> None:
    _define(layer, path, "Scope")
    for name, faces in (
        ("Walls", mesh.wall_quads),
        ("Floor", mesh.floor),
        ("Ceiling", mesh.ceiling),
    ):
        _author_mesh(_define(layer, path.AppendChild(name), "Mesh"), faces)


def _ints(values: np.ndarray) -> Vt.IntArray:
    return Vt.IntArray.FromNumpy(values.astype(np.int32))


def _author_mesh(spec: Sdf.PrimSpec, faces: np.ndarray) -> None:
    """One mesh of unshared corners: faces is (f, corners, 3)."""
    count, corners = faces.shape[:2]
    points = faces.reshape(-1, 3).astype(np.float32)
    types = Sdf.ValueTypeNames
    for name, type_name, value in (
        ("points", types.Point3fArray, Vt.Vec3fArray.FromNumpy(points)),
        ("faceVertexCounts", types.IntArray, _ints(np.full(count, corners))),
        ("faceVertexIndices", types.IntArray, _ints(np.arange(len(points)))),
    ):
        Sdf.AttributeSpec(spec, name, type_name).default = value
    extent = np.array([points.min(axis=0), points.max(axis=0)]) if count else np.zeros((2, 3))
    Sdf.AttributeSpec(spec, "extent", types.Float3Array).default = Vt.Vec3fArray.FromNumpy(
        extent.astype(np.float32)
    )
    Sdf.AttributeSpec(
        spec, "subdivisionScheme", types.Token, Sdf.VariabilityUniform
    ).default = UsdGeom.Tokens.none


def _author_extras(layer: Sdf.Layer, extras) -> None:
    """Extras go to the root layer, over the composed paths they came from, so relationship
    targets outside a room's payload stay valid."""
    for prim_path, properties in extras.items():
        path = Sdf.Path(prim_path)
        for name, (type_name, value) in properties.items():
            if name == SPEC_KEY:
                _paste_spec(layer, path, str(value))
            else:
                _author_property(layer, path, name, type_name, value)


def _author_property(layer, path: Sdf.Path, name: str, type_name: str, value) -> None:
    owner = layer.GetPrimAtPath(path) or Sdf.CreatePrimInLayer(layer, path)
    if type_name == "relationship":
        relationship = Sdf.RelationshipSpec(owner, name, custom=True)
        for target in value:
            relationship.targetPathList.explicitItems.append(Sdf.Path(target))
        return
    value_type = Sdf.ValueTypeNames.Find(type_name)
    if not value_type:
        raise WorldError(str(path), f"extra attribute {name!r} has unknown type {type_name!r}")
    Sdf.AttributeSpec(owner, name, value_type, declaresCustom=True).default = value


def _paste_spec(layer: Sdf.Layer, path: Sdf.Path, usda: str) -> None:
    source = Sdf.Layer.CreateAnonymous(".usda")
    source.ImportFromString(usda)
    Sdf.CreatePrimInLayer(layer, path.GetParentPath())  # an `over` if nothing is there yet
    Sdf.CopySpec(source, Sdf.Path(f"/{path.name}"), layer, path)


# ---------------------------------------------------------------------------------------------
# Loading


def open_stage(path: Path | str, load_rooms: bool = True) -> Usd.Stage:
    """Open a world's stage, every room loaded or (load_rooms=False) none."""
    path = Path(path)
    check_format(path)
    root = _open_layer(path)
    rooms_path = rooms_layer_path(path)
    _check_is_world(root, path)
    _check_payloads(root, path)
    # Parsing the rooms layer here, not inside composition, turns a broken one into a
    # WorldError instead of a USD warning and a world without rooms.
    rooms = _open_layer(rooms_path) if load_rooms else _existing(rooms_path)
    if load_rooms:
        _check_one_save(root, rooms, path, rooms_path)
    load = Usd.Stage.LoadAll if load_rooms else Usd.Stage.LoadNone
    try:
        stage = Usd.Stage.Open(root, load)
    except Tf.ErrorException as error:
        raise WorldError(str(path), _usd_problem(error), "the file is damaged or not USD") from None
    del rooms  # the stage holds it now
    return stage


def _check_is_world(root: Sdf.Layer, path: Path) -> None:
    """A USD file that is no world's root (another tool's scene, or a world's rooms layer
    given in its place) is named as such, not as a world missing its rooms layer."""
    if root.GetPrimAtPath(WORLD_PATH):
        return
    world = path.with_name(path.stem.removesuffix(".rooms") + path.suffix)
    if world != path and world.is_file():
        raise WorldError(str(path), "is a world's rooms layer", f"give its world, {world.name}")
    made = "give a world cuvr-world made: new, import-doom, import-mesh, import-plan"
    raise WorldError(str(path), f"is not a cuvr world (it has no {WORLD_PATH} prim)", made)


def _check_payloads(root: Sdf.Layer, path: Path) -> None:
    """A world renamed without its rooms layer names a file that is not there: say so in one
    line, before USD composes the stage and warns once per room."""
    rooms = root.GetPrimAtPath(ROOMS_PATH)
    for stub in rooms.nameChildren if rooms else ():
        for payload in stub.payloadList.GetAddedOrExplicitItems():
            target = path.parent / payload.assetPath
            if payload.assetPath and not target.is_file():
                name = Path(payload.assetPath).name
                hint = f"a renamed world still names {name} inside: put it back"
                raise WorldError(str(path), f"its rooms are in {name}, not beside it", hint)


def _check_one_save(root: Sdf.Layer, rooms: Sdf.Layer, path: Path, rooms_path: Path) -> None:
    """A root and a rooms layer from different saves (one cut short between its two renames,
    or a file copied in) would compose into a world that never was: refuse it. Files from
    before the mark, or made by hand without it, pass."""
    marks = [layer.customLayerData.get(SAVE_MARK_KEY) for layer in (root, rooms)]
    if None in marks or marks[0] == marks[1]:
        return
    kept = previous_path(rooms_path)
    hint = (
        f"the rooms layer saved with it is kept as {kept.name}: move it over {rooms_path.name}"
        if kept.is_file()
        else "restore both files from one save, or write the world again from its source"
    )
    problem = f"its rooms layer {rooms_path.name} is from another save of a world"
    raise WorldError(str(path), problem, hint)


def _existing(path: Path) -> Path:
    if path.is_dir():
        raise WorldError(str(path), "is a folder, not a world file", "name the .usda inside it")
    if not path.is_file():
        raise WorldError(str(path), "no such file", "is the path right?")
    return path


def _open_layer(path: Path) -> Sdf.Layer:
    _forget_cached(_existing(path))
    try:
        layer = Sdf.Layer.FindOrOpen(str(path))
    except Tf.ErrorException as error:
        raise WorldError(str(path), _usd_problem(error), "the file is damaged or not USD") from None
    if layer is None:
        raise WorldError(str(path), "is not a USD layer", "name it .usda or .usdc")
    return layer


def _usd_problem(error: Exception) -> str:
    """USD's own reason, shorn of source locations and parser internals, on one line."""
    reasons = [part.split(" : '", 1)[-1] for part in str(error).split("Error in ")[1:]]
    reason = reasons[0] if reasons else str(error)
    reason = re.sub(r" matching .*? at '", " at '", reason, flags=re.DOTALL)
    return " ".join(reason.strip().rstrip("'").split())


def load_world(path: Path | str) -> World:
    path = Path(path)
    stage = open_stage(path)
    errors = stage.GetCompositionErrors()
    if errors:
        raise WorldError(str(path), str(errors[0]), "restore the missing file or fix the path")
    world_prim = stage.GetPrimAtPath(WORLD_PATH)
    if not world_prim or not world_prim.HasAPI(WORLD_API):
        raise WorldError(str(path), f"has no {WORLD_PATH} prim with {WORLD_API}")
    reader = _Reader(path)
    values = {c.attribute: reader.value(world_prim, c, check_type=True) for c in WORLD_COLUMNS}
    room_prims, walls = _load_rooms(reader, stage.GetPrimAtPath(ROOMS_PATH))
    rooms = reader.rows(room_prims, ROOM_COLUMNS[1:], ROOM_DTYPE)
    things_prim = stage.GetPrimAtPath(THINGS_PATH)
    things = reader.table(things_prim, THING_COLUMNS, THING_DTYPE) if things_prim else None
    return World(
        vertices=_vertices(values),
        walls=walls,
        rooms=rooms,
        things=things if things is not None else np.zeros(0, THING_DTYPE),
        room_names=tuple(reader.value(p, ROOM_COLUMNS[0]) for p in room_prims),
        textures=tuple(
            Texture(name, asset.path)
            for name, asset in reader.pairs(world_prim, values, "cuvr:textures:name", TEXTURE_PATHS)
        ),
        channels=tuple(
            Channel(group, int(port))
            for group, port in reader.pairs(
                world_prim, values, "cuvr:channels:group", "cuvr:channels:port"
            )
        ),
        links=tuple(values["cuvr:links"]),
        sources=tuple(values["cuvr:sources"]),
        name=values["cuvr:name"],
        version=int(values["cuvr:version"]),
        extras=_collect_extras(stage),
    )


def _vertices(values: Mapping[str, object]) -> np.ndarray:
    x, y = np.asarray(values["cuvr:vertices:x"]), np.asarray(values["cuvr:vertices:y"])
    if len(x) != len(y):
        raise WorldError(str(WORLD_PATH), f"{len(x)} vertex x values but {len(y)} y values")
    vertices = np.zeros(len(x), dtype=VERTEX_DTYPE)
    vertices["x"], vertices["y"] = x, y
    return vertices


class _Reader:
    """Reads our attributes, turning missing or mistyped ones into WorldErrors."""

    def __init__(self, world_path: Path) -> None:
        self.world_path = world_path

    def fail(self, prim: Usd.Prim, problem: str) -> WorldError:
        return WorldError(f"{self.world_path}: {prim.GetPath()}", problem)

    def value(self, prim: Usd.Prim, column: Column, check_type: bool = False):
        attribute = prim.GetAttribute(column.attribute)
        value = attribute.Get() if attribute else None
        if value is None:
            if column.usd_type.endswith("[]"):
                return ()
            raise self.fail(prim, f"has no {column.attribute}")
        if isinstance(value, Sdf.UnregisteredValue):  # text USD could not parse as its type
            raise self.fail(
                prim, f"{column.attribute} holds a value that is not a {column.usd_type}"
            )
        # Checking every attribute's type name would double the cost of a load; the table
        # readers check numeric kinds with numpy instead.
        if check_type and str(attribute.GetTypeName()) != column.usd_type:
            raise self.fail(
                prim, f"{column.attribute} is {attribute.GetTypeName()}, not {column.usd_type}"
            )
        return value

    def pairs(self, prim: Usd.Prim, values: Mapping[str, object], first: str, second: str):
        """Two parallel array attributes (names and paths, groups and ports), element by
        element; a damaged file's may differ in length."""
        left, right = list(values[first]), list(values[second])
        if len(left) != len(right):
            raise self.fail(prim, f"{len(left)} {first} values but {len(right)} {second} values")
        return list(zip(left, right, strict=True))

    def column(self, prim: Usd.Prim, column: Column, values, dtype: np.dtype) -> np.ndarray:
        array = np.asarray(values) if len(values) else np.zeros(0, dtype)
        if array.dtype.kind not in _ACCEPTED_KINDS[dtype.kind]:
            raise self.fail(prim, f"{column.attribute} holds {array.dtype} values, not {dtype}")
        self.check_fits(prim, column, array, dtype)
        return array

    def check_fits(self, prim: Usd.Prim, column: Column, array: np.ndarray, dtype: np.dtype):
        """Integers a table column cannot hold would wrap on assignment: a thing kind of -1
        as 255, or 257 as a spawn."""
        if dtype.kind not in "iu" or array.size == 0:
            return
        low, high, bounds = array.min(), array.max(), np.iinfo(dtype)
        if low < bounds.min or high > bounds.max:
            bad = low if low < bounds.min else high
            raise self.fail(prim, f"{column.attribute} holds {bad}, outside {bounds.min}.."
                            f"{bounds.max}")  # fmt: skip

    def table(self, prim: Usd.Prim, columns, dtype: np.dtype) -> np.ndarray:
        arrays = {
            c.attribute: self.column(prim, c, self.value(prim, c), dtype[c.column]) for c in columns
        }
        lengths = {len(a) for a in arrays.values()}
        if len(lengths) > 1:
            sizes = ", ".join(f"{name} {len(a)}" for name, a in arrays.items())
            raise self.fail(prim, f"its arrays differ in length ({sizes})")
        table = np.zeros(lengths.pop() if lengths else 0, dtype=dtype)
        for column in columns:
            table[column.column] = arrays[column.attribute]
        return table

    def rows(self, prims: list[Usd.Prim], columns, dtype: np.dtype) -> np.ndarray:
        """One row per prim from scalar attributes."""
        table = np.zeros(len(prims), dtype=dtype)
        for column in columns:
            values = [self.value(p, column) for p in prims]
            for prim, value in zip(prims, values, strict=True):
                if not isinstance(value, int | float):
                    raise self.fail(prim, f"{column.attribute} is {value!r}, not a number")
                if isinstance(value, int):
                    self.check_fits(prim, column, np.array([value]), dtype[column.column])
            table[column.column] = values
        return table


def _load_rooms(reader: _Reader, rooms_prim: Usd.Prim) -> tuple[list[Usd.Prim], np.ndarray]:
    if not rooms_prim:
        raise WorldError(str(reader.world_path), f"has no {ROOMS_PATH} prim")
    room_prims = [p for p in rooms_prim.GetChildren() if _is_room(p)]
    for prim in room_prims:
        if not prim.HasAPI(ROOM_API):
            raise reader.fail(prim, f"its payload holds no {ROOM_API} prim")
    owners = [*room_prims, rooms_prim] if rooms_prim.HasAPI(WALLS_API) else room_prims
    parts = [reader.table(p, WALL_COLUMNS, _WALL_PART_DTYPE) for p in owners]
    merged = np.concatenate(parts) if parts else np.zeros(0, _WALL_PART_DTYPE)
    ids = merged["id"]
    if not np.array_equal(np.sort(ids), np.arange(len(ids))):
        raise reader.fail(
            rooms_prim, f"cuvr:walls:id of its rooms is not a permutation of 0..{len(ids) - 1}"
        )
    walls = np.zeros(len(ids), dtype=WALL_DTYPE)
    for name in WALL_DTYPE.names:
        walls[name][ids] = merged[name]
    return room_prims, walls


_WALL_PART_DTYPE = np.dtype([("id", "i4"), *((n, WALL_DTYPE[n]) for n in WALL_DTYPE.names)])


def _is_room(prim: Usd.Prim) -> bool:
    return prim.HasAuthoredPayloads() or prim.HasAPI(ROOM_API)


# ---------------------------------------------------------------------------------------------
# Extras: what we do not understand, kept verbatim


def _known_properties() -> dict[str, frozenset[str]]:
    def names(*columns: tuple[Column, ...]) -> frozenset[str]:
        return frozenset(c.attribute for group in columns for c in group)

    return {
        WORLD_API: names(WORLD_COLUMNS),
        ROOM_API: names(ROOM_COLUMNS),
        WALLS_API: names(WALL_COLUMNS),
        THINGS_API: names(THING_COLUMNS),
    }


_KNOWN = _known_properties()


def _known_prims(stage: Usd.Stage) -> Iterator[tuple[Usd.Prim, frozenset[str], list[Usd.Prim]]]:
    """Our prims, the property names we own on each, and their children we do not know."""
    world = stage.GetPrimAtPath(WORLD_PATH)
    rooms = stage.GetPrimAtPath(ROOMS_PATH)
    things = stage.GetPrimAtPath(THINGS_PATH)
    pseudo_root = stage.GetPseudoRoot()
    yield pseudo_root, frozenset(), [p for p in pseudo_root.GetAllChildren() if p != world]
    yield world, _KNOWN[WORLD_API], [p for p in world.GetAllChildren() if p not in (rooms, things)]
    children = rooms.GetAllChildren()
    room_prims = [p for p in children if _is_room(p)]
    yield rooms, _KNOWN[WALLS_API], [p for p in children if not _is_room(p)]
    for room in room_prims:
        strangers = [p for p in room.GetAllChildren() if p.GetName() != GEOMETRY]
        yield room, _KNOWN[ROOM_API] | _KNOWN[WALLS_API], strangers
    if things:
        yield things, _KNOWN[THINGS_API], list(things.GetAllChildren())


def _collect_extras(stage: Usd.Stage) -> dict[str, dict[str, tuple[str, object]]]:
    extras: dict[str, dict[str, tuple[str, object]]] = {}
    for prim, known, strangers in _known_prims(stage):
        properties = {}
        names = prim.GetAuthoredPropertyNames() if prim != prim.GetStage().GetPseudoRoot() else []
        for prop in (prim.GetProperty(n) for n in names if n not in known):
            if isinstance(prop, Usd.Relationship):
                properties[prop.GetName()] = ("relationship", tuple(map(str, prop.GetTargets())))
            else:
                properties[prop.GetName()] = (str(prop.GetTypeName()), prop.Get())
        if properties:
            extras[str(prim.GetPath())] = properties
        for stranger in strangers:
            extras[str(stranger.GetPath())] = {SPEC_KEY: ("usda", _spec_text(stranger))}
    return extras


def _spec_text(prim: Usd.Prim) -> str:
    """The strongest spec of `prim` and everything under it, as a usda layer."""
    spec = prim.GetPrimStack()[0]
    holder = Sdf.Layer.CreateAnonymous(".usda")
    Sdf.CopySpec(spec.layer, spec.path, holder, Sdf.Path(f"/{spec.name}"))
    return holder.ExportToString()


# ---------------------------------------------------------------------------------------------
# Textures


def read_texture(path: Path) -> np.ndarray | str:
    """An RGB uint8 image, or why it could not be read."""
    if path.is_dir():  # an empty texture path: the world names no file for it
        return "no image file (drawn as a placeholder)"
    if not path.is_file():
        return f"{path}: missing"
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        return f"{path}: not a readable image"
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def load_textures(world: World, world_path: Path | str) -> dict[str, np.ndarray]:
    """The world's texture images by name. Missing or broken files are logged and left out,
    so the compiled world gives them a placeholder."""
    folder = Path(world_path).parent
    images = {}
    for texture in world.textures:
        result = read_texture(folder / texture.path)
        if isinstance(result, str):
            log.warning("texture %s: %s", texture.name, result)
        else:
            images[texture.name] = result
    return images
