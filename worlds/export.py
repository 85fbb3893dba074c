"""Export a world as watertight solids: GLB (with PBR materials and textures), OBJ, STL, 3MF.

Every visible wall part of `worlds.geometry.wall_parts` (a solid wall's middle, a portal's
upper and lower parts) becomes one box: its room-facing side is the part's quad exactly, and
it extends `thickness` away from the room it faces. That side is always solid in the 2.5D
world (behind a wall, under a neighbour's higher floor, above its lower ceiling), so the
rooms' inner surfaces are exact and a slice through the export gives back the plan.
A solid wall flagged DOOR gets a door opening (DOOR_WIDTH x DOOR_HEIGHT, centred, from the
floor) and one flagged WINDOW a window opening (WINDOW_SILL to WINDOW_HEAD), both cut by
manifold3d's boolean difference; portals need none, they are open already. Each room's floor
is a slab of `thickness` below its floor and its ceiling one above its ceiling, whose inner
face is the room's earcut triangulation, the same triangles the USD geometry layer holds.

Scene layout: a root node World over one node per room, named as the room's USD prim,
holding `wall<W>_<part>`, `floor` and `ceiling` meshes; one PBR material per texture, its
image in the GLB (an OBJ's in a folder of its own beside it, see `_obj_files`). Texture
coordinates are box-mapped in metres at TEXELS_PER_METRE (the renderer's density). In GLB
files the root is turned to glTF's +y up; OBJ, STL and 3MF keep our z up (3MF's own
convention).

What the USD geometry layer and the export share, per room: one solid per wall quad of the
layer (the solid's room-facing side is that quad, with an opening if cut), and the floor
(ceiling) slab's up (down) facing triangles at the room's floor (ceiling) height are the
layer's Floor (Ceiling) triangles.
"""

from __future__ import annotations

import io
import re
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import manifold3d
import numpy as np
import trimesh
from PIL import Image
from trimesh.visual.material import Material

from worlds.errors import WorldError
from worlds.geometry import PARTS, room_meshes, wall_parts
from worlds.model import WallFlag, World
from worlds.staged import check_new_target, staged
from worlds.usd_store import room_prim_names
from worlds.validate import UNUSABLE as UNDRAWABLE

FORMATS = (".glb", ".obj", ".stl", ".3mf")
ROOT = "World"  # the scene node over the rooms, as the USD stage's root prim
Y_UP = trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0])
WALL_THICKNESS = 0.1  # metres
# Metres: from the validator's shortest wall (thinner slabs flatten in a float32 file) to
# thicker than any building's wall (1e308 made the GLB's coordinates inf).
WALL_THICKNESSES = (0.001, 10.0)
# Besides what nothing can draw, walls too short to have a direction: a wall's solid is laid
# along its unit vector, which a zero-length wall makes 0/0.
UNUSABLE = UNDRAWABLE | {"wall-too-short"}
TEXTURE_STEM_LENGTH = 64  # characters of an OBJ image's name; far below file systems' limits
OBJ_IMAGE = re.compile(r"[A-Za-z0-9_-]+\.png")  # a `texture_stems` name, as trimesh writes it
TEXELS_PER_METRE = 32.0  # as client.render.renderer
DOOR_WIDTH, DOOR_HEIGHT = 0.9, 2.1
WINDOW_WIDTH, WINDOW_SILL, WINDOW_HEAD = 1.2, 0.9, 2.0
OPENING_MARGIN = 0.1  # metres of wall kept on every side of an opening
# A texture frame (origin, then the axes texture u and v run along; the third is the normal
# of the faces mapped by the first two): floors and ceilings map x and y.
FLAT = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])


@dataclass(frozen=True)
class Opening:
    """A door or window hole: metres along the wall from its start, and above its bottom."""

    kind: WallFlag
    start: float
    end: float
    bottom: float
    top: float


@dataclass(frozen=True, eq=False)
class Solid:
    room: int
    name: str
    texture: int  # index into World.textures, or NO_INDEX
    mesh: trimesh.Trimesh  # watertight, vertices shared (no texture coordinates yet)
    frame: np.ndarray  # (4, 3): origin, along, away from the room, up (for texture mapping)


@dataclass(frozen=True)
class SkippedOpening:
    wall: int
    kind: WallFlag
    reason: str

    def __str__(self) -> str:
        return f"wall {self.wall}: {self.kind.name.lower()} opening not cut ({self.reason})"


@dataclass(frozen=True, eq=False)
class ExportResult:
    solids: tuple[Solid, ...]
    openings: int
    skipped: tuple[SkippedOpening, ...]


def opening_for(flags: int, length: float, height: float) -> Opening | str | None:
    """The hole a solid wall of this size carries, why it cannot have one, or None."""
    if flags & WallFlag.DOOR:
        kind, width, bottom, top = WallFlag.DOOR, DOOR_WIDTH, 0.0, DOOR_HEIGHT
    elif flags & WallFlag.WINDOW:
        kind, width, bottom, top = WallFlag.WINDOW, WINDOW_WIDTH, WINDOW_SILL, WINDOW_HEAD
    else:
        return None
    width = min(width, length - 2 * OPENING_MARGIN)
    top = min(top, height - OPENING_MARGIN)
    if width < 2 * OPENING_MARGIN or top - bottom < 2 * OPENING_MARGIN:
        return f"the wall is {length:.2f} m long and {height:.2f} m high"
    return Opening(kind, (length - width) / 2, (length + width) / 2, bottom, top)


def wall_solid(quad: np.ndarray, thickness: float, opening: Opening | None) -> tuple:
    """A box behind a room-facing quad (corners a_lo, b_lo, b_hi, a_hi), minus `opening`;
    returns the mesh and its frame."""
    a, b = quad[0], quad[1]
    along = (b - a) / np.linalg.norm(b - a)
    away = np.cross([0.0, 0.0, 1.0], along)  # the room is on the right of a -> b
    length, height = float(np.linalg.norm(b - a)), float(quad[2, 2] - quad[1, 2])
    box = manifold3d.Manifold.cube((length, thickness, height))
    if opening is not None:
        hole = manifold3d.Manifold.cube(
            (opening.end - opening.start, thickness + 2, opening.top - opening.bottom)
        ).translate((opening.start, -1.0, opening.bottom))
        box = box - hole
    frame = np.array([a, along, away, [0.0, 0.0, 1.0]])
    matrix = np.column_stack([along, away, frame[3], a])
    mesh = box.transform(matrix).to_mesh64()
    return trimesh.Trimesh(mesh.vert_properties[:, :3], mesh.tri_verts, process=False), frame


def slab(triangles: np.ndarray, thickness: float) -> trimesh.Trimesh:
    """A prism of the (t, 3, 3) flat triangles (one z) extended `thickness` to the side away
    from their normals; the triangles stay its faces as given."""
    normal_z = np.sign(
        np.cross(triangles[0, 1] - triangles[0, 0], triangles[0, 2] - triangles[0, 0])[2]
    )
    points, index = np.unique(triangles.reshape(-1, 3), axis=0, return_inverse=True)
    faces = index.reshape(-1, 3)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.sort(edges, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    rim = edges[counts[inverse.ravel()] == 1]
    n = len(points)
    offset = points - [0.0, 0.0, normal_z * thickness]
    a, b = rim[:, 0], rim[:, 1]
    sides = np.concatenate([np.column_stack([b, a, a + n]), np.column_stack([b, a + n, b + n])])
    all_faces = np.concatenate([faces, faces[:, ::-1] + n, sides])
    return trimesh.Trimesh(np.concatenate([points, offset]), all_faces, process=False)


def world_solids(world: World, thickness: float = WALL_THICKNESS) -> ExportResult:
    """Every solid of the export, rooms in order: each room's wall parts in the USD layer's
    order, then its floor and its ceiling slab."""
    check_thickness(thickness)
    parts = wall_parts(world)
    solids: list[list[Solid]] = [[] for _ in world.rooms]
    skipped, openings = [], 0
    for i in np.argsort(parts.owner, kind="stable"):
        wall, quad, part = int(parts.wall[i]), parts.quads[i], int(parts.part[i])
        opening = None
        if part == 0:  # a solid wall's middle
            length, height = float(np.linalg.norm(quad[1] - quad[0])), quad[2, 2] - quad[1, 2]
            opening = opening_for(int(world.walls["flags"][wall]), length, float(height))
            if isinstance(opening, str):
                skipped.append(SkippedOpening(wall, _opening_kind(world, wall), opening))
                opening = None
        openings += opening is not None
        mesh, frame = wall_solid(quad, thickness, opening)
        room = int(parts.owner[i])
        name = f"wall{wall}_{PARTS[part]}"
        solids[room].append(Solid(room, name, int(parts.texture[i]), mesh, frame))
    for room, mesh in enumerate(room_meshes(world)):
        for name, triangles, column in (("floor", mesh.floor, "floor_tex"),
                                        ("ceiling", mesh.ceiling, "ceiling_tex")):  # fmt: skip
            if len(triangles):
                texture = int(world.rooms[column][room])
                solids[room].append(Solid(room, name, texture, slab(triangles, thickness), FLAT))
    flat = tuple(solid for room in solids for solid in room)
    return ExportResult(flat, openings, tuple(skipped))


def check_thickness(thickness: float, where: str = "wall thickness") -> None:
    """Refuse a thickness outside WALL_THICKNESSES; `where` names it as the user gave it."""
    low, high = WALL_THICKNESSES
    if not low <= thickness <= high:  # nan too
        raise WorldError(f"{where} {thickness:g}", "is out of range", f"use {low:g}..{high:g} m")


def _opening_kind(world: World, wall: int) -> WallFlag:
    return WallFlag.DOOR if world.walls["flags"][wall] & WallFlag.DOOR else WallFlag.WINDOW


def texture_coordinates(mesh: trimesh.Trimesh, frame: np.ndarray, size: tuple[int, int]):
    """Per-corner (3 per face) box-mapped texture coordinates and the unshared corners."""
    corners = mesh.vertices[mesh.faces]  # (f, 3, 3)
    local = (corners - frame[0]) @ frame[1:].T
    normal = np.cross(local[:, 1] - local[:, 0], local[:, 2] - local[:, 0])
    facing = np.argmax(np.abs(normal), axis=1)
    # Map the two axes other than the face's normal axis; walls run u along and v up.
    u_axis = np.where(facing == 0, 1, 0)
    v_axis = np.where(facing == 2, 1, 2)
    faces = np.arange(len(corners))[:, None]
    uv = np.stack([local[faces, :, u_axis[:, None]], local[faces, :, v_axis[:, None]]], axis=-1)
    uv = uv.reshape(-1, 2) * TEXELS_PER_METRE / np.asarray(size, dtype=float)
    return corners.reshape(-1, 3), uv


def _material(name: str, image: np.ndarray | None) -> trimesh.visual.material.PBRMaterial:
    if image is None:
        return trimesh.visual.material.PBRMaterial(
            name=name, baseColorFactor=[128, 128, 128, 255], metallicFactor=0.0, roughnessFactor=1.0
        )
    return trimesh.visual.material.PBRMaterial(
        name=name, baseColorTexture=Image.fromarray(image), metallicFactor=0.0, roughnessFactor=1.0
    )


def export_scene(
    world: World, images: Mapping[str, np.ndarray], result: ExportResult
) -> trimesh.Scene:
    """The solids as a scene: a node per room (its USD prim name) over its solids' nodes."""
    names = room_prim_names(world.room_names)
    materials = [_material(t.name, images.get(t.name)) for t in world.textures]
    sizes = [images[t.name].shape[1::-1] if t.name in images else (64, 64) for t in world.textures]
    untextured = _material("untextured", None)
    scene = trimesh.Scene()
    scene.graph.update(frame_from=scene.graph.base_frame, frame_to=ROOT)
    for name in names:
        scene.graph.update(frame_from=ROOT, frame_to=name)
    for solid in result.solids:
        known = 0 <= solid.texture < len(materials)
        size = sizes[solid.texture] if known else (64, 64)
        corners, uv = texture_coordinates(solid.mesh, solid.frame, size)
        material = materials[solid.texture] if known else untextured
        mesh = trimesh.Trimesh(
            corners,
            np.arange(len(corners)).reshape(-1, 3),
            visual=trimesh.visual.TextureVisuals(uv=uv, material=material),
            process=False,
        )
        node = f"{names[solid.room]}/{solid.name}"
        scene.add_geometry(mesh, node_name=node, geom_name=node, parent_node_name=names[solid.room])
    return scene


def check_format(output: Path) -> str:
    """The export format `output` names (its lower-case suffix), if we write it."""
    suffix = output.suffix.lower()
    if suffix not in FORMATS:
        raise WorldError(
            str(output), f"unknown export format {suffix!r}", f"use {', '.join(FORMATS)}"
        )
    return suffix


def write_scene(scene: trimesh.Scene, output: Path, force: bool = False) -> None:
    """Write `scene` in the format of `output`'s suffix (an OBJ with its .mtl and images, see
    `_obj_files`); a file already there, of those, is replaced only if `force`. The images
    of the OBJ export replaced that this one does not write go once it is in place."""
    files = _scene_files(scene, output)
    for path in files:
        check_new_target(path, force)
    written = {path.name.lower() for path in files}  # a file system may ignore case
    stale = [p for p in _exported_images(output) if p.name.lower() not in written]
    with staged(*files) as partials:
        for partial, content in zip(partials, files.values(), strict=True):
            partial.write_bytes(content)
    for path in stale:
        path.unlink(missing_ok=True)


def _scene_files(scene: trimesh.Scene, output: Path) -> dict[Path, bytes]:
    """The files that hold `scene` as `output`, by path, in the order they are to be put in
    place: the model itself last, once what it refers to is there."""
    suffix = check_format(output)
    if suffix == ".obj":
        return _obj_files(scene, output)
    if suffix == ".stl":
        return {output: trimesh.exchange.stl.export_stl(scene.to_mesh())}
    if suffix == ".glb":
        return {output: _y_up_glb(scene)}
    return {output: scene.export(file_type=suffix[1:])}


def texture_folder(output: Path) -> Path:
    """Where an OBJ's images go: a folder of the export's own, so that they can never take
    the place of a file beside the OBJ (a photo called wood.png, say)."""
    return output.with_name(f"{output.stem}.textures")


def texture_stems(names: Sequence[str]) -> list[str]:
    """A file name stem for each name: ASCII letters, digits, '-' and '_' only (a texture's
    name is anyone's text, and '../x' or '/x' must not choose where we write), at most
    TEXTURE_STEM_LENGTH, numbered -2, -3 ... where two would name one file, even on a file
    system that ignores case."""
    stems: list[str] = []
    taken: set[str] = set()
    for name in names:
        stem = re.sub(r"[^A-Za-z0-9_-]+", "_", name)[:TEXTURE_STEM_LENGTH] or "texture"
        unique, number = stem, 1
        while unique.lower() in taken:
            number += 1
            unique = f"{stem}-{number}"
        taken.add(unique.lower())
        stems.append(unique)
    return stems


def _obj_files(scene: trimesh.Scene, output: Path) -> dict[Path, bytes]:
    """An OBJ's images (in `texture_folder`), its .mtl and the OBJ. trimesh names each image,
    and the material in both files, after the material, whose name is the texture's; so the
    materials carry `texture_stems` for the export (a name with a line break would otherwise
    add lines to the OBJ too)."""
    shared = {id(g.visual.material): g.visual.material for g in scene.geometry.values()}
    materials = tuple(shared.values())
    mtl_name = f"{output.stem}.mtl"
    with _named(materials, texture_stems([material.name for material in materials])):
        text, files = trimesh.exchange.obj.export_obj(
            scene, include_texture=True, return_texture=True, mtl_name=mtl_name
        )
    mtl = files.pop(mtl_name)
    folder = texture_folder(output)
    return {
        **{folder / image: data for image, data in files.items()},
        output.with_name(mtl_name): _images_in_folder(mtl, files, folder.name),
        output: text.encode(),
    }


def _exported_images(output: Path) -> list[Path]:
    """The images an OBJ export already at `output` wrote, as its .mtl names them: in its
    texture folder, under a name `texture_stems` gives. Only these are the export's to remove;
    a file someone put in the folder, or one a hand-edited .mtl points at elsewhere, is not."""
    mtl = output.with_name(f"{output.stem}.mtl")
    if output.suffix.lower() != ".obj" or not mtl.is_file():
        return []
    folder = texture_folder(output)
    prefix = f"map_Kd {folder.name}/"
    lines = mtl.read_text(errors="replace").splitlines()
    names = [line.removeprefix(prefix) for line in lines if line.startswith(prefix)]
    return [folder / name for name in names if OBJ_IMAGE.fullmatch(name)]


@contextmanager
def _named(materials: Sequence[Material], names: Sequence[str]) -> Iterator[None]:
    """The materials under `names` for the block, under their own again after it."""
    own = [material.name for material in materials]
    try:
        for material, name in zip(materials, names, strict=True):
            material.name = name
        yield
    finally:
        for material, name in zip(materials, own, strict=True):
            material.name = name


def _images_in_folder(mtl: bytes, images: Iterable[str], folder: str) -> bytes:
    """The .mtl with its references to `images` (lines `map_Kd NAME`) pointing into `folder`."""
    moved = {f"map_Kd {image}": f"map_Kd {folder}/{image}" for image in images}
    return "\n".join(moved.get(line, line) for line in mtl.decode().split("\n")).encode()


def _y_up_glb(scene: trimesh.Scene) -> bytes:
    """The scene as GLB with its root turned so that our z-up is glTF's +y up (and our +y its
    -z); turning the one root node keeps every other transform as it is."""
    base = scene.graph.base_frame
    scene.graph.update(frame_from=base, frame_to=ROOT, matrix=Y_UP)
    try:
        return scene.export(file_type="glb")
    finally:
        scene.graph.update(frame_from=base, frame_to=ROOT, matrix=np.eye(4))


def load_export(data: bytes, file_type: str) -> trimesh.Scene:
    """A written export read back (for checks): a scene of the solids' meshes."""
    return trimesh.load(io.BytesIO(data), file_type=file_type, force="scene")
