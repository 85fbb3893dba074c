"""Worlds on disk: finding them, loading them with their journal replayed, snapshots, and the
single-file `.usdc` download.

A world starts from its newest compacted snapshot (or its source file) and replays the journal
past it, so a restart, even after `kill -9`, ends at the last acknowledged edit.
"""

from __future__ import annotations

import re
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from pxr import Sdf

from protocol.edit_batch import decode_batch
from scene_server.config import Limits
from scene_server.edits import apply_operations
from scene_server.hosting import HostedWorld, build_state
from scene_server.store import StateStore
from scene_server.telemetry import log
from worlds.chunks import ChunkError, png_size
from worlds.errors import WorldError
from worlds.model import World
from worlds.usd_store import (
    FORMATS,
    TEXTURE_PATHS,
    WORLD_PATH,
    load_world,
    open_stage,
    read_texture,
    save_world,
)
from worlds.validate import require_usable

ROOMS_LAYER = re.compile(r"\.rooms\.usd[ac]?$")


def world_files(directory: Path) -> Iterator[Path]:
    """The world files in `directory` (their `.rooms` layers are part of them, not worlds)."""
    for path in sorted(directory.iterdir()):
        if path.suffix in FORMATS and not ROOMS_LAYER.search(path.name):
            yield path


def world_id_for(path: Path) -> str:
    """A world's id: its file stem, lower-cased, with anything but [a-z0-9._-] made '-'."""
    stem = re.sub(r"[^a-z0-9._-]", "-", path.name.split(".")[0].lower()).lstrip("._-")
    return (stem or "world")[:64]


def load_hosted(path: Path, store: StateStore, limits: Limits) -> HostedWorld:
    world_id = world_id_for(path)
    snapshot = store.snapshot(world_id)
    base_seq, base = (0, path) if snapshot is None or not snapshot[1].is_file() else snapshot
    world = load_world(base)
    entries = store.edits_since(world_id, base_seq, limit=2**62)
    for entry in entries:
        world = apply_operations(world, decode_batch(entry.batch))
    version = entries[-1].seq if entries else base_seq
    world = world.with_changes(version=version)
    require_usable(world, str(path))
    images = load_textures_limited(world, path, limits)
    log("world loaded", world=world_id, path=str(path), version=version, replayed=len(entries),
        rooms=len(world.rooms), walls=len(world.walls))  # fmt: skip
    return HostedWorld(world_id, path, images, build_state(world, images, version))


def load_textures_limited(world: World, world_path: Path, limits: Limits) -> dict[str, np.ndarray]:
    """Texture images by name, refusing (before decoding) any PNG over the size limits;
    a refused or unreadable texture is logged and gets the compiled world's placeholder."""
    images = {}
    for texture in world.textures:
        path = world_path.parent / texture.path
        if not path.is_file():
            log("texture missing", texture=texture.name, path=str(path))
            continue
        try:
            check_texture_header(path, limits)
        except (ChunkError, OSError) as error:
            log("texture refused", texture=texture.name, problem=str(error))
            continue
        image = read_texture(path)
        if isinstance(image, str):
            log("texture unreadable", texture=texture.name, problem=image)
        else:
            images[texture.name] = image
    return images


def check_texture_header(path: Path, limits: Limits) -> None:
    with path.open("rb") as handle:
        head = handle.read(24)
    width, height = png_size(head, str(path))
    side, pixels = limits.max_texture_side, limits.max_texture_pixels
    if width > side or height > side or width * height > pixels:
        raise ChunkError(str(path), f"is {width}x{height}; the limit is {side} a side, {pixels} px")


def save_snapshot(world: World, directory: Path, world_id: str) -> Path:
    path = directory / f"{world_id}-{world.version}.usdc"
    save_world(world, path, geometry=False)
    return path


def single_usdc(world: World) -> bytes:
    """The world as one self-contained binary USD file (its rooms layer flattened in), its
    texture paths as the world has them: Flatten anchors asset paths to the temporary
    folder it ran in, which would point the file at textures nowhere."""
    with tempfile.TemporaryDirectory(prefix="cuvr-download-") as folder:
        layered = Path(folder) / "world.usdc"
        save_world(world, layered)
        flat = open_stage(layered).Flatten()
        paths = flat.GetAttributeAtPath(WORLD_PATH.AppendProperty(TEXTURE_PATHS))
        if paths is not None:
            paths.default = Sdf.AssetPathArray([t.path for t in world.textures])
        exported = Path(folder) / "flat.usdc"
        if not flat.Export(str(exported)):
            raise WorldError(str(exported), "could not be exported")
        return exported.read_bytes()
