"""The mip atlas stores one chain per distinct image: names under the same array, or arrays of
equal content, share rows, and every name still reads exactly its own chain, so renders are
bit-identical to an atlas holding a chain per name (what it held before sharing)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from client.render.renderer import Renderer, camera_in_room
from tests.client.test_texture_budget import map12  # noqa: F401 (the MAP12 fixture)
from worlds.compiled import (
    CompiledWorld,
    MipAtlas,
    build_mip_atlas,
    compile_world,
    mip_chain,
    placeholder_texture,
)
from worlds.model import ThingKind
from worlds.usd_store import load_textures, load_world


def _chain(atlas: MipAtlas, texture: int) -> list[np.ndarray]:
    """Texture `texture`'s levels as the kernels find them: through first_level/level_count."""
    first, count = int(atlas.first_level[texture]), int(atlas.level_count[texture])
    levels = []
    for row in atlas.levels[first : first + count]:
        offset, w, h = int(row["offset"]), int(row["width"]), int(row["height"])
        levels.append(atlas.texels[offset : offset + w * h].reshape(h, w, 3))
    return levels


def _unshared(names: tuple[str, ...], images: dict[str, np.ndarray]) -> MipAtlas:
    """The atlas with a chain per name, as before sharing: one-name atlases laid end to end,
    each missing image given the placeholder its position would have had."""
    parts = [
        build_mip_atlas((name,), {name: images.get(name, placeholder_texture(i))})
        for i, name in enumerate(names)
    ]
    rows = np.concatenate([p.levels for p in parts])
    rows_before = np.cumsum([0] + [len(p.levels) for p in parts])
    texels_before = np.cumsum([0] + [len(p.texels) for p in parts])
    rows["offset"] += np.repeat(texels_before[:-1], [len(p.levels) for p in parts])
    return MipAtlas(
        np.concatenate([p.texels for p in parts]),
        rows,
        (rows_before[:-1]).astype(np.int32),
        np.array([p.level_count[0] for p in parts], np.int32),
    )


IMAGE = st.tuples(st.integers(1, 40), st.integers(1, 40), st.integers(0, 2**32 - 1)).map(
    lambda a: np.random.default_rng(a[2]).integers(0, 256, (a[0], a[1], 3), dtype=np.uint8)
)
# Per name: no image (a placeholder), the pool's array itself, or a copy of it.
USE = st.tuples(st.sampled_from(["none", "same", "copy"]), st.integers(0, 3))


@settings(max_examples=60, deadline=None)
@given(st.lists(IMAGE, min_size=1, max_size=4), st.lists(USE, min_size=1, max_size=12))
def test_every_name_reads_its_own_chain_and_each_image_is_stored_once(pool, uses) -> None:
    names = tuple(f"t{i}" for i in range(len(uses)))
    images = {}
    for name, (how, which) in zip(names, uses, strict=True):
        if how != "none":
            image = pool[which % len(pool)]
            images[name] = image if how == "same" else image.copy()
    atlas = build_mip_atlas(names, images)
    reference = _unshared(names, images)
    for i, name in enumerate(names):
        expected = mip_chain(images[name] if name in images else placeholder_texture(i))
        got = _chain(atlas, i)
        assert len(got) == len(expected)
        for level, want in zip(got, expected, strict=True):
            np.testing.assert_array_equal(level, want)

    def content(i: int) -> tuple:
        name = names[i]
        return (images[name].shape, images[name].tobytes()) if name in images else ("none", i)

    for i in range(len(names)):
        for j in range(len(names)):
            same = content(i) == content(j)
            assert (atlas.first_level[i] == atlas.first_level[j]) == same, (i, j)
    distinct = {content(i): i for i in range(len(names))}.values()
    stored = sum(level.nbytes for i in distinct for level in _chain(reference, i))
    assert atlas.texels.nbytes == stored <= reference.texels.nbytes


def _views(world, count: int) -> list[tuple[float, float, float]]:
    """Spawn points, then points just inside a spread of rooms (off the middle of a wall)."""
    things = world.things[world.things["kind"] == ThingKind.SPAWN]
    views = [(float(t["x"]), float(t["y"]), float(t["angle"])) for t in things]
    walls = world.walls
    xy = np.column_stack([world.vertices["x"], world.vertices["y"]])
    for w in np.linspace(0, len(walls) - 1, count).astype(int):
        a, b = xy[walls["v0"][w]], xy[walls["v1"][w]]
        middle, along = (a + b) / 2, b - a
        inward = np.array([along[1], -along[0]]) / max(float(np.hypot(*along)), 1e-9)
        x, y = middle + 0.05 * inward  # the front side is on the right of v0 -> v1
        views.append((float(x), float(y), math.atan2(inward[1], inward[0])))
    return views


def _same_renders(world, images: dict[str, np.ndarray], views: int) -> int:
    """Render `world` with the shared atlas and with a chain per name: every pixel equal.
    Returns how many of the views compared showed a textured scene (over 16 colours)."""
    shared = compile_world(world, images)
    unshared: CompiledWorld = dataclasses.replace(
        shared, mips=_unshared(world.texture_names, images)
    )
    assert shared.mips.texels.nbytes <= unshared.mips.texels.nbytes
    renderer = Renderer(96, 64)
    compared = 0
    for x, y, yaw in _views(world, views):
        ours, theirs = np.zeros((2, 64, 96, 3), np.uint8)
        renderer.render(shared, camera_in_room(shared, x, y, yaw), out=ours)
        renderer.render(unshared, camera_in_room(unshared, x, y, yaw), out=theirs)
        np.testing.assert_array_equal(ours, theirs)
        compared += len(np.unique(ours.reshape(-1, 3), axis=0)) > 16  # not a blank wall
    return compared


def test_map12_renders_bit_identical_with_its_textures_sharing_images(map12: Path) -> None:  # noqa: F811
    """Freedoom2 MAP12's real textures, dealt out so that many names share one of 24
    images (as the same array, or as an equal copy) and some have none."""
    world = load_world(map12)
    real = list(load_textures(world, map12).values())[:24]
    images = {}
    for i, name in enumerate(world.texture_names):
        if i % 7 == 6:
            continue  # a placeholder
        image = real[i % len(real)]
        images[name] = image if i % 2 else image.copy()
    assert _same_renders(world, images, 40) >= 30
    atlas = compile_world(world, images).mips
    assert len({int(f) for f in atlas.first_level}) < len(world.texture_names)


def test_map12_with_its_own_textures_is_unchanged(map12: Path) -> None:  # noqa: F811
    world = load_world(map12)
    images = load_textures(world, map12)
    assert _same_renders(world, images, 20) >= 15
