"""Our depth per column against an independent ray caster (Embree through trimesh).

The test builds the world as a triangle mesh itself, from the World's tables alone: a quad
per solid wall from floor to ceiling, a portal's lower part between the two floors and upper
part between the two ceilings, and each room's floor and ceiling triangulated from its walls.
One ray per column leaves the eye horizontally; Embree's first-hit distance, converted from
euclidean to perpendicular depth, must match the renderer's depth for >= 99.5% of columns.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
import trimesh
from shapely.ops import polygonize
from trimesh.ray.ray_pyembree import RayMeshIntersector

from client.render.renderer import Camera, Renderer
from worlds import samples
from worlds.compiled import CompiledWorld, compile_world
from worlds.model import NO_INDEX, World

WIDTH, HEIGHT = 160, 100
AGREEMENT = 0.995


def quad(a, b, z_low: float, z_high: float) -> np.ndarray:
    corners = [(a[0], a[1], z_low), (b[0], b[1], z_low), (b[0], b[1], z_high), (a[0], a[1], z_high)]
    c = np.array(corners)
    return np.stack([c[[0, 1, 2]], c[[0, 2, 3]]])


def wall_triangles(world: World) -> list[np.ndarray]:
    a, b = world.wall_points()
    floor, ceiling = world.rooms["floor"], world.rooms["ceiling"]
    triangles = []
    for i, wall in enumerate(world.walls):
        f, k = wall["front"], wall["back"]
        if k == NO_INDEX:
            triangles.append(quad(a[i], b[i], floor[f], ceiling[f]))
            continue
        low, high = sorted((floor[f], floor[k]))
        if high > low:
            triangles.append(quad(a[i], b[i], low, high))
        low, high = sorted((ceiling[f], ceiling[k]))
        if high > low:
            triangles.append(quad(a[i], b[i], low, high))
    return triangles


def flat_triangles(world: World) -> list[np.ndarray]:
    """Each room's floor and ceiling: its walls polygonised, then triangulated."""
    a, b = world.wall_points()
    triangles = []
    for room in range(len(world.rooms)):
        mine = (world.walls["front"] == room) | (world.walls["back"] == room)
        lines = [shapely.LineString([a[i], b[i]]) for i in np.flatnonzero(mine)]
        for polygon in polygonize(lines):
            vertices, faces = trimesh.creation.triangulate_polygon(polygon, engine="earcut")
            for height in (world.rooms["floor"][room], world.rooms["ceiling"][room]):
                lifted = np.column_stack([vertices, np.full(len(vertices), height)])
                triangles.append(lifted[faces])
    return triangles


def world_mesh(world: World) -> trimesh.Trimesh:
    triangles = np.concatenate(wall_triangles(world) + flat_triangles(world))
    faces = np.arange(len(triangles) * 3).reshape(-1, 3)
    return trimesh.Trimesh(vertices=triangles.reshape(-1, 3), faces=faces, process=False)


def embree_depths(mesh: trimesh.Trimesh, camera, width: int) -> np.ndarray:
    """Perpendicular depth of the first hit of each column's horizontal eye ray (inf: none)."""
    focal = (width / 2) / math.tan(math.radians(camera.fov_degrees) / 2)
    k = (width / 2 - (np.arange(width) + 0.5)) / focal
    forward = np.array([math.cos(camera.yaw), math.sin(camera.yaw)])
    left = np.array([-forward[1], forward[0]])
    d = forward[None, :] + k[:, None] * left[None, :]
    directions = np.column_stack([d, np.zeros(width)])
    origins = np.tile([camera.x, camera.y, camera.z], (width, 1))
    locations, ray, _ = RayMeshIntersector(mesh).intersects_location(
        origins, directions / np.linalg.norm(directions, axis=1, keepdims=True),
        multiple_hits=False,
    )  # fmt: skip
    depth = np.full(width, np.inf)
    euclidean = np.linalg.norm(locations - origins[ray], axis=1)
    depth[ray] = euclidean / np.linalg.norm(d[ray], axis=1)
    return depth


def agreement(ours: np.ndarray, theirs: np.ndarray) -> float:
    both_inf = np.isinf(ours) & np.isinf(theirs)
    with np.errstate(invalid="ignore"):
        close = np.abs(ours - theirs) <= 2e-3 + 1e-4 * np.abs(theirs)
    return float(np.mean(both_inf | close))


def check_world(compiled: CompiledWorld, cameras) -> list[float]:
    mesh = world_mesh(compiled.world)
    renderer = Renderer(WIDTH, HEIGHT)
    frame = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    scores = []
    for camera in cameras:
        ours = renderer.render(compiled, camera, out=frame).copy()
        scores.append(agreement(ours, embree_depths(mesh, camera, WIDTH)))
    return scores


@pytest.mark.parametrize("name", ["stepped", "star", "lattice", "fine_lattice", "building"])
def test_depth_matches_embree_in_builder_worlds(builder_worlds, cameras, name):
    compiled = builder_worlds[name]
    scores = check_world(compiled, cameras(compiled, 40, seed=len(name)))
    assert np.mean(scores) >= AGREEMENT, sorted(scores)[:5]


@pytest.mark.parametrize("name", samples.list_samples())
def test_depth_matches_embree_in_sample_worlds(cameras, name):
    from worlds.usd_store import load_world  # USD start-up is slow

    compiled = compile_world(load_world(samples.path(name)))
    scores = check_world(compiled, cameras(compiled, 40, seed=len(name)))
    assert np.mean(scores) >= AGREEMENT, sorted(scores)[:5]


@pytest.mark.parametrize("name", ["MAP01", "MAP12"])
def test_depth_matches_embree_in_freedoom(freedoom, cameras, name):
    compiled = freedoom(name)
    scores = check_world(compiled, cameras(compiled, 40, seed=12, eye_height=41 / 32))
    assert np.mean(scores) >= AGREEMENT, sorted(scores)[:5]


def test_the_mesh_is_independent_and_complete(builder_worlds):
    """Sanity of the reference itself: a closed box seen from inside hits on every column."""
    compiled = builder_worlds["stepped"]
    mesh = world_mesh(compiled.world)
    depth = embree_depths(mesh, Camera(2.0, 2.0, 1.6, 0.3), WIDTH)
    assert np.isfinite(depth).all()
