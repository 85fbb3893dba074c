"""Room meshes: floors cover the room exactly, wall parts face their room, USD holds them."""

import numpy as np
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from pxr import UsdGeom

from worlds.builder import RoomSpec, build_world
from worlds.compiled import compile_world
from worlds.geometry import room_meshes, room_polygons, triangle_counts
from worlds.usd_store import open_stage, save_world


def shoelace(points) -> float:
    xy = np.asarray(points, float)
    return 0.5 * abs(
        np.dot(xy[:, 0], np.roll(xy[:, 1], -1)) - np.dot(np.roll(xy[:, 0], -1), xy[:, 1])
    )


HALL = RoomSpec("hall", [(0, 0), (6, 0), (6, 4), (0, 4)], holes=[[(1, 1), (2, 1), (2, 2), (1, 2)]])
CLOSET = RoomSpec("closet", [(6, 1), (8, 1), (8, 3), (6, 3)], floor=0.5, ceiling=2.5)
L_SHAPE = RoomSpec("ell", [(0, 4), (3, 4), (3, 7), (9, 7), (9, 9), (0, 9)], floor=-0.25)


def square(x: float, y: float, size: float) -> list[tuple[float, float]]:
    return [(x, y), (x + size, y), (x + size, y + size), (x, y + size)]


def triangle_areas(triangles: np.ndarray) -> np.ndarray:
    """Signed areas of (t, 3, >=2) triangles, positive when counter-clockwise in x, y."""
    a, b, c = triangles[:, 0, :2], triangles[:, 1, :2], triangles[:, 2, :2]
    return 0.5 * ((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])


def test_floors_and_ceilings_cover_each_room_exactly():
    specs = [HALL, CLOSET, L_SHAPE]
    world = build_world(specs)
    for spec, mesh, polygon in zip(specs, room_meshes(world), room_polygons(world), strict=True):
        expected = shoelace(spec.outline) - sum(shoelace(h) for h in spec.holes)
        floor_areas = triangle_areas(mesh.floor)
        assert np.all(floor_areas > 0)  # counter-clockwise from above: facing up
        assert np.isclose(floor_areas.sum(), expected)
        assert np.all(triangle_areas(mesh.ceiling) < 0)  # facing down
        assert np.allclose(mesh.floor[:, :, 2], spec.floor)
        assert np.allclose(mesh.ceiling[:, :, 2], spec.ceiling)
        union = shapely.union_all([shapely.Polygon(t[:, :2]) for t in mesh.floor])
        assert union.symmetric_difference(polygon).area < 1e-9
        # Euler: a polygon with V corners and H holes triangulates into V + 2H - 2 triangles
        # (vertices where a neighbour splits a straight edge are not corners).
        corners = len(spec.outline) + sum(len(h) for h in spec.holes)
        assert len(mesh.floor) == corners + 2 * len(spec.holes) - 2


def test_portal_parts_appear_where_heights_differ():
    world = build_world([HALL, CLOSET])
    hall, closet = room_meshes(world)

    # Hand count: the hall (0..3 m) sees the closet's 0.5 m step and its 0.5 m lower ceiling
    # through the 2 m portal; the closet sees nothing of the hall's side.
    def quad_area(q):
        return np.linalg.norm(q[:, 1, :2] - q[:, 0, :2], axis=1) * (q[:, 2, 2] - q[:, 1, 2])

    hall_solid = (6 + 4 + 6 + (4 - 2)) * 3.0 + 4 * 1.0 * 3.0  # outer walls minus the portal, pillar
    assert np.isclose(quad_area(hall.wall_quads).sum(), hall_solid + 2 * (0.5 * 2))
    assert np.isclose(quad_area(closet.wall_quads).sum(), (2 + 2 + 2) * 2.0)
    assert triangle_counts(world).tolist() == [
        2 * len(hall.wall_quads) + len(hall.floor) + len(hall.ceiling),
        2 * len(closet.wall_quads) + len(closet.floor) + len(closet.ceiling),
    ]


@settings(max_examples=30, deadline=None)
@given(
    st.integers(1, 4),
    st.integers(1, 4),
    st.lists(st.sampled_from([0.0, 0.25, 0.5, 1.0]), min_size=16, max_size=16),
)
def test_wall_parts_face_their_room_and_floors_tile_the_grid(columns, rows, floors):
    specs = [
        RoomSpec(f"r{i}_{j}", square(i * 3, j * 3, 3), floor=floors[i * 4 + j],
                 ceiling=3.0 - floors[j * 4 + i] / 2)
        for i in range(columns) for j in range(rows)
    ]  # fmt: skip
    world = build_world(specs)
    compiled = compile_world(world)
    meshes = room_meshes(world)
    assert np.isclose(sum(triangle_areas(m.floor).sum() for m in meshes), columns * rows * 9)
    for room, mesh in enumerate(meshes):
        for quad in mesh.wall_quads:
            normal = np.cross(quad[1] - quad[0], quad[3] - quad[0])
            assert abs(normal[2]) < 1e-9
            probe = (quad[0, :2] + quad[1, :2]) / 2 + 0.01 * normal[:2] / np.linalg.norm(normal[:2])
            assert compiled.room_at(*probe) == room
            floor, ceiling = world.rooms["floor"][room], world.rooms["ceiling"][room]
            assert floor - 1e-6 <= quad[0, 2] < quad[2, 2] <= ceiling + 1e-6


def test_usd_geometry_layer_holds_the_meshes(tmp_path):
    world = build_world([HALL, CLOSET, L_SHAPE])
    save_world(world, tmp_path / "w.usdc")
    stage = open_stage(tmp_path / "w.usdc")
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    total = 0
    for name, mesh in zip(world.room_names, room_meshes(world), strict=True):
        geometry = stage.GetPrimAtPath(f"/World/Rooms/{name}/Geometry")
        for part, expected in (
            ("Walls", mesh.wall_quads),
            ("Floor", mesh.floor),
            ("Ceiling", mesh.ceiling),
        ):
            usd_mesh = UsdGeom.Mesh(geometry.GetChild(part))
            counts = np.asarray(usd_mesh.GetFaceVertexCountsAttr().Get())
            points = np.asarray(usd_mesh.GetPointsAttr().Get())
            indices = np.asarray(usd_mesh.GetFaceVertexIndicesAttr().Get())
            assert len(counts) == len(expected)
            assert np.allclose(points[indices].reshape(expected.shape), expected)
            total += int(np.sum(counts - 2))  # a face of n corners is n - 2 triangles
    assert total == triangle_counts(world).sum()
