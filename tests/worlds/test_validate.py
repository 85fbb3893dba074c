"""The validator: random valid worlds stay valid; injected defects are found with the right
code and ids. Expectations come from the construction or from shapely, never from the
validator itself."""

from __future__ import annotations

import functools
import itertools
import json
import subprocess
import sys
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

from worlds.builder import RoomSpec, build_world, cylinder, exhibit, spawn
from worlds.model import (
    MAX_CYLINDER_FACETS,
    NO_INDEX,
    Channel,
    Texture,
    ThingKind,
    WallFlag,
    World,
    empty,
)
from worlds.predicates import orientation, segments_cross
from worlds.validate import EPSILON, Finding, Severity, unusable_findings, validate

REPO = Path(__file__).resolve().parents[2]
SAMPLES = REPO / "worlds" / "samples"
PROPERTY = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@dataclass(frozen=True)
class Layout:
    """A builder world and the true area of each of its rooms."""

    world: World
    rooms: tuple[RoomSpec, ...]
    areas: tuple[shapely.Polygon, ...]


def rectangle(x0: float, y0: float, x1: float, y1: float) -> list[tuple[float, float]]:
    return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]


@st.composite
def layouts(draw) -> Layout:
    """Grids of rectangles of random sizes, maybe an L-shaped room, holes (some filled by a
    raised platform), random heights, a spawn in every room and an exhibit."""
    xs = np.concatenate([[0], np.cumsum(draw(st.lists(st.integers(15, 60), min_size=1,
                                                      max_size=4)))]) / 10  # fmt: skip
    ys = np.concatenate([[0], np.cumsum(draw(st.lists(st.integers(15, 60), min_size=1,
                                                      max_size=3)))]) / 10  # fmt: skip
    heights = st.tuples(st.integers(-4, 4), st.integers(2, 16))
    rooms: list[RoomSpec] = []
    areas: list[shapely.Polygon] = []
    corners: list[tuple[float, float]] = []

    def add(name, outline, holes=()):
        floor, extra = draw(heights)
        rooms.append(RoomSpec(name, outline, holes, floor=floor / 4, ceiling=(floor + extra) / 4))
        areas.append(shapely.Polygon(outline, holes))

    taken: set[tuple[int, int]] = set()
    if len(xs) > 2 and len(ys) > 2 and draw(st.booleans()):
        taken = {(0, 0), (1, 0), (0, 1)}
        add("ell", [(xs[0], ys[0]), (xs[2], ys[0]), (xs[2], ys[1]), (xs[1], ys[1]),
                    (xs[1], ys[2]), (xs[0], ys[2])])  # fmt: skip
        corners.append((xs[0], ys[0]))
    for i, j in itertools.product(range(len(xs) - 1), range(len(ys) - 1)):
        if (i, j) in taken:
            continue
        cell = (xs[i], ys[j], xs[i + 1], ys[j + 1])
        holes = []
        if draw(st.booleans()):
            holes = [rectangle(cell[0] + 0.6, cell[1] + 0.6, cell[2] - 0.6, cell[3] - 0.6)]
        add(f"cell {i},{j}", rectangle(*cell), holes)
        corners.append(cell[:2])
        if holes and draw(st.booleans()):
            add(f"platform {i},{j}", holes[0])
    things = [spawn(x + 0.3, y + 0.3) for x, y in corners]
    x, y = corners[0]
    things.append(exhibit(x + 0.5, y + 0.3, draw(st.floats(0, 6.28)), "poster.png", width=0.2))
    world = build_world(rooms, things)
    return Layout(world, tuple(rooms), tuple(areas))


def errors(findings: list[Finding]) -> list[Finding]:
    return [f for f in findings if f.severity == Severity.ERROR]


def with_code(findings: list[Finding], code: str) -> list[Finding]:
    return [f for f in findings if f.code == code]


def replace_walls(world: World, **columns) -> World:
    walls = world.walls.copy()
    for name, (index, value) in columns.items():
        walls[name][index] = value
    return world.with_changes(walls=walls)


def segments(world: World) -> np.ndarray:
    a, b = world.wall_points()
    return shapely.linestrings(np.stack([a, b], axis=1))


# --- valid worlds stay valid ------------------------------------------------------------


@PROPERTY
@given(layouts())
def test_random_valid_worlds_have_no_errors(layout):
    assert errors(validate(layout.world)) == []


@PROPERTY
@given(layouts(), st.data())
def test_federation_links_with_urls_are_valid(layout, data):
    world = layout.world
    solid = np.flatnonzero(world.walls["back"] == NO_INDEX)
    w = int(data.draw(st.sampled_from(solid)))
    walls = world.walls.copy()
    walls["flags"][w] |= WallFlag.LINK
    walls["link"][w] = len(world.links)
    linked = world.with_changes(walls=walls, links=(*world.links, "https://far.example/w#r"))
    assert errors(validate(linked)) == []


# --- injected defects -------------------------------------------------------------------


@PROPERTY
@given(layouts(), st.data())
def test_a_moved_vertex_reports_exactly_the_crossings_shapely_sees(layout, data):
    world = layout.world
    v = data.draw(st.integers(0, len(world.vertices) - 1))
    lo = np.array([world.vertices["x"].min(), world.vertices["y"].min()]) - 1
    hi = np.array([world.vertices["x"].max(), world.vertices["y"].max()]) + 1
    t = np.array([data.draw(st.floats(0, 1)), data.draw(st.floats(0, 1))])
    vertices = world.vertices.copy()
    vertices["x"][v], vertices["y"][v] = lo + t * (hi - lo)
    moved = world.with_changes(vertices=vertices)
    lines = segments(moved)
    walls = moved.walls
    expected = set()
    for i, j in itertools.combinations(range(len(walls)), 2):
        if {walls["v0"][i], walls["v1"][i]} & {walls["v0"][j], walls["v1"][j]}:
            continue
        ends = shapely.points(np.concatenate([shapely.get_coordinates(lines[i]),
                                              shapely.get_coordinates(lines[j])]))  # fmt: skip
        gaps = np.concatenate([shapely.distance(ends[:2], lines[j]),
                               shapely.distance(ends[2:], lines[i])])  # fmt: skip
        assume(gaps.min() > 1e-5)  # nearer, it is a vertex-on-wall finding instead
        if lines[i].crosses(lines[j]):
            expected.add((i, j))
    event(f"crossings: {min(len(expected), 3)}")
    found = {f.walls for f in with_code(validate(moved), "wall-crossing")}
    assert found == expected


@PROPERTY
@given(layouts(), st.data())
def test_a_vertex_moved_onto_a_wall_is_found(layout, data):
    world = layout.world
    w = data.draw(st.integers(0, len(world.walls) - 1))
    ends = {int(world.walls["v0"][w]), int(world.walls["v1"][w])}
    v = data.draw(st.sampled_from(sorted(set(range(len(world.vertices))) - ends)))
    a, b = (points[w] for points in world.wall_points())
    t = data.draw(st.floats(0.05, 0.95))
    vertices = world.vertices.copy()
    vertices["x"][v], vertices["y"][v] = a + t * (b - a)
    findings = with_code(validate(world.with_changes(vertices=vertices)), "vertex-on-wall")
    assert any(f.vertices == (v,) and f.walls == (w,) for f in findings)


@PROPERTY
@given(layouts(), st.data(), st.floats(0, 0.5 * EPSILON))
def test_a_duplicate_vertex_is_found(layout, data, offset):
    world = layout.world
    w = data.draw(st.integers(0, len(world.walls) - 1))
    original = int(world.walls["v0"][w])
    copy = np.array([(world.vertices["x"][original] + offset, world.vertices["y"][original])],
                    dtype=world.vertices.dtype)  # fmt: skip
    walls = world.walls.copy()
    walls["v0"][w] = len(world.vertices)
    broken = world.with_changes(vertices=np.concatenate([world.vertices, copy]), walls=walls)
    findings = with_code(validate(broken), "vertex-duplicate")
    assert [f.vertices for f in findings] == [(original, len(world.vertices))]


@PROPERTY
@given(layouts(), st.data())
def test_a_deleted_wall_unclosed_its_rooms(layout, data):
    world = layout.world
    w = data.draw(st.integers(0, len(world.walls) - 1))
    gone = world.walls[w]
    broken = world.with_changes(walls=np.delete(world.walls, w))
    findings = with_code(validate(broken), "room-unclosed")
    expected_rooms = {int(gone["front"]), int(gone["back"])} - {NO_INDEX}
    assert {f.rooms for f in findings} == {(r,) for r in expected_rooms}
    for f in findings:
        assert set(f.vertices) == {int(gone["v0"]), int(gone["v1"])}


@PROPERTY
@given(layouts(), st.data())
def test_a_portal_into_its_own_room_is_found(layout, data):
    world = layout.world
    w = data.draw(st.integers(0, len(world.walls) - 1))
    broken = replace_walls(world, back=(w, world.walls["front"][w]))
    found = with_code(validate(broken), "portal-self")
    assert [(f.walls, f.rooms) for f in found] == [((w,), (int(world.walls["front"][w]),))]


@PROPERTY
@given(layouts(), st.data(), st.floats(0, 3))
def test_a_floor_at_or_above_its_ceiling_is_found(layout, data, drop):
    world = layout.world
    r = data.draw(st.integers(0, len(world.rooms) - 1))
    rooms = world.rooms.copy()
    rooms["ceiling"][r] = rooms["floor"][r] - drop
    found = with_code(validate(world.with_changes(rooms=rooms)), "room-height")
    assert [f.rooms for f in found] == [(r,)]


@PROPERTY
@given(layouts(), st.data(), st.sampled_from([Channel("10.1.2.3", 50000),
                                               Channel("239.255.9.9", 50001),
                                               Channel("not-an-address", 50000)]))  # fmt: skip
def test_a_bad_channel_names_the_rooms_using_it(layout, data, channel):
    world = layout.world
    r = data.draw(st.integers(0, len(world.rooms) - 1))
    rooms = world.rooms.copy()
    rooms["channel"][r] = len(world.channels)
    broken = world.with_changes(rooms=rooms, channels=(*world.channels, channel))
    found = with_code(validate(broken), "channel-invalid")
    assert [f.rooms for f in found] == [(r,)]


@PROPERTY
@given(layouts(), st.floats(1, 50), st.floats(0, 6.28))
def test_a_spawn_outside_every_room_is_found(layout, distance, angle):
    world = layout.world
    bounds = shapely.unary_union(layout.areas).bounds
    x, y = bounds[0] - distance * abs(np.cos(angle)), bounds[1] - distance * abs(np.sin(angle))
    things = np.concatenate([world.things, empty(world.things.dtype, 1)])
    things[-1]["kind"], things[-1]["x"], things[-1]["y"] = ThingKind.SPAWN, x, y
    found = with_code(validate(world.with_changes(things=things)), "thing-outside")
    assert [f.things for f in found] == [(len(things) - 1,)]


@PROPERTY
@given(layouts(), st.data(), st.floats(0.01, 0.15))
def test_a_spawn_against_a_solid_wall_is_stuck(layout, data, gap):
    world = layout.world
    solid = np.flatnonzero(world.walls["back"] == NO_INDEX)
    w = int(data.draw(st.sampled_from(solid)))
    a, b = (points[w] for points in world.wall_points())
    d = b - a
    inward = np.array([d[1], -d[0]]) / np.hypot(*d)  # the front side is on the right
    x, y = (a + b) / 2 + gap * inward
    # The nearest blocking wall, found independently.
    lines = segments(world)
    distances = shapely.distance(shapely.Point(x, y), lines)
    distances[world.walls["back"] != NO_INDEX] = np.inf
    assume(np.sort(distances)[1] > distances.min() + 1e-6)  # one nearest wall, not a corner
    things = np.concatenate([world.things, empty(world.things.dtype, 1)])
    things[-1]["kind"], things[-1]["x"], things[-1]["y"] = ThingKind.SPAWN, x, y
    found = with_code(validate(world.with_changes(things=things)), "thing-in-wall")
    assert [(f.things, f.walls) for f in found] == [
        ((len(things) - 1,), (int(np.argmin(distances)),))
    ]


@PROPERTY
@given(layouts(), st.data())
def test_a_link_without_url_is_found(layout, data):
    world = layout.world
    w = data.draw(st.integers(0, len(world.walls) - 1))
    broken = replace_walls(world, flags=(w, WallFlag.LINK))
    assert [f.walls for f in with_code(validate(broken), "link-without-url")] == [(w,)]


@PROPERTY
@given(
    layouts(),
    st.tuples(*[st.floats(-0.2, 0.9) for _ in range(2)]),
    st.tuples(*[st.floats(0.05, 1.2) for _ in range(2)]),
)
def test_an_added_room_overlaps_exactly_the_rooms_shapely_says(layout, place, scale):
    x0, y0, x1, y1 = shapely.unary_union(layout.areas).bounds
    corner = (x0 + place[0] * (x1 - x0), y0 + place[1] * (y1 - y0))
    size = (scale[0] * (x1 - x0), scale[1] * (y1 - y0))
    new = shapely.box(corner[0], corner[1], corner[0] + size[0], corner[1] + size[1])
    coordinates = shapely.get_coordinates(shapely.GeometryCollection(list(layout.areas)))
    for axis in (0, 1):  # keep clear of the grid's lines, where the builder would split walls
        edges = (corner[axis], corner[axis] + size[axis])
        assume(np.abs(coordinates[:, axis][:, None] - np.array(edges)).min() > 1e-3)
    rooms = (*layout.rooms, RoomSpec("intruder", list(new.exterior.coords)[:-1]))
    world = build_world(rooms)
    intruder = len(rooms) - 1
    expected = {
        (r, intruder) for r, area in enumerate(layout.areas) if area.intersection(new).area > 1e-6
    }
    event(f"overlapped rooms: {min(len(expected), 3)}")
    found = {f.rooms for f in with_code(validate(world), "room-overlap")}
    assert found == expected


@PROPERTY
@given(layouts(), st.data())
def test_a_zero_length_wall_is_found(layout, data):
    world = layout.world
    w = data.draw(st.integers(0, len(world.walls) - 1))
    broken = replace_walls(world, v1=(w, world.walls["v0"][w]))
    assert [f.walls for f in with_code(validate(broken), "wall-too-short")] == [(w,)]


@PROPERTY
@given(layouts(), st.data())
def test_a_doubled_wall_overlaps_its_original(layout, data):
    world = layout.world
    w = data.draw(st.integers(0, len(world.walls) - 1))
    broken = world.with_changes(walls=np.concatenate([world.walls, world.walls[w : w + 1]]))
    assert [f.walls for f in with_code(validate(broken), "wall-overlap")] == [(w, len(world.walls))]


def square_room(**changes) -> World:
    return build_world([RoomSpec("hall", rectangle(0, 0, 4, 4), **changes)], [spawn(1, 1)])


def test_a_hole_outside_its_room_is_found():
    world = square_room(holes=[rectangle(10, 10, 11, 11)])
    found = with_code(validate(world), "room-hole-outside")
    hole_walls = {w for w in range(len(world.walls)) if world.wall_points()[0][w][0] >= 10}
    assert [(f.rooms, set(f.walls)) for f in found] == [((0,), hole_walls)]


def test_a_room_whose_walls_all_face_away_is_inside_out():
    world = square_room()
    walls = world.walls.copy()
    walls["v0"], walls["v1"] = world.walls["v1"], world.walls["v0"]
    found = with_code(validate(world.with_changes(walls=walls)), "room-inside-out")
    assert [f.rooms for f in found] == [(0,)]


def test_a_room_of_two_walls_is_too_small():
    world = square_room()
    walls = world.walls[:2].copy()
    walls["v0"][1], walls["v1"][1] = walls["v1"][0], walls["v0"][0]  # there and back again
    findings = validate(world.with_changes(walls=walls, things=world.things[:0]))
    assert [f.rooms for f in with_code(findings, "room-too-few-walls")] == [(0,)]


def test_a_flat_triangle_encloses_nothing():
    world = square_room()
    vertices = world.vertices[:3].copy()
    vertices["x"], vertices["y"] = [0.0, 1.0, 2.0], [0.0, 0.0, 0.0]
    walls = world.walls[:3].copy()
    walls["v0"], walls["v1"] = [0, 1, 2], [1, 2, 0]
    findings = validate(world.with_changes(vertices=vertices, walls=walls, things=world.things[:0]))
    assert [f.rooms for f in with_code(findings, "room-zero-area")] == [(0,)]


def test_wall_references_to_missing_rooms_and_vertices_are_found():
    world = square_room()
    broken = replace_walls(world, front=(0, 7))
    broken = replace_walls(broken, front=(1, NO_INDEX), back=(1, 0))
    broken = replace_walls(broken, v1=(2, 99))
    findings = validate(broken)
    assert [f.walls for f in with_code(findings, "wall-room-missing")] == [(0,)]
    assert [f.walls for f in with_code(findings, "wall-no-front")] == [(1,)]
    assert [f.walls for f in with_code(findings, "wall-vertex-missing")] == [(2,)]


@pytest.mark.parametrize("x", [1e6, -40000.0, np.nan, np.inf])
def test_coordinates_beyond_the_safe_range_are_found(x):
    world = square_room()
    vertices = world.vertices.copy()
    vertices["x"][2] = x
    found = with_code(validate(world.with_changes(vertices=vertices)), "coordinate-range")
    assert [f.vertices for f in found] == [(2,)]


def test_an_exhibit_plane_through_a_wall_is_stuck():
    # Facing +y, a 2 m plane centred 0.5 m from the west wall (x = 0) spans x = -0.5..1.5.
    world = build_world([RoomSpec("hall", rectangle(0, 0, 4, 4))],
                        [exhibit(0.5, 2.0, np.pi / 2, "poster.png", width=2.0)])  # fmt: skip
    found = with_code(validate(world), "thing-in-wall")
    a, b = world.wall_points()
    west = int(np.flatnonzero((a[:, 0] == 0) & (b[:, 0] == 0))[0])
    assert [(f.things, f.walls) for f in found] == [((0,), (west,))]


@pytest.mark.parametrize(
    ("facets", "radius", "misshapen"),
    [(8, 1.0, False), (3, 0.5, False), (MAX_CYLINDER_FACETS, 1.0, False), (2, 1.0, True),
     (MAX_CYLINDER_FACETS + 1, 1.0, True), (2_000_000_000, 1.0, True), (8, 0.0, True)],
)  # fmt: skip
def test_a_cylinder_needs_a_drawable_number_of_facets_and_a_radius(facets, radius, misshapen):
    world = build_world([RoomSpec("hall", rectangle(0, 0, 8, 8))],
                        [cylinder(4.0, 4.0, facets=facets, radius=radius)])  # fmt: skip
    found = with_code(validate(world), "cylinder-shape")
    assert [(f.things, f.severity) for f in found] == (
        [((0,), Severity.ERROR)] if misshapen else []
    )
    assert bool(unusable_findings(world)) == misshapen  # drawing it is refused


@pytest.mark.parametrize(
    ("column", "value", "flagged"),
    [("light", 0.0, False), ("light", 1.0, False), ("light", 3e38, True),
     ("absorption", -1e-3, True), ("absorption", 0.5, False), ("absorption", 1.5, True)],
)  # fmt: skip
def test_light_and_absorption_outside_0_to_1_are_warned_of(column, value, flagged):
    world = square_room()
    rooms = world.rooms.copy()
    rooms[column][0] = value
    found = with_code(validate(world.with_changes(rooms=rooms)), "room-fraction")
    assert [(f.rooms, f.severity, column in f.message) for f in found] == (
        [((0,), Severity.WARNING, True)] if flagged else []
    )


def test_bad_link_urls_missing_channels_windows_and_exhibit_media_are_found():
    world = square_room()
    walls = world.walls.copy()
    walls["flags"][0], walls["link"][0] = WallFlag.LINK, 0
    walls["flags"][1], walls["source"][1] = WallFlag.WINDOW, NO_INDEX
    rooms = world.rooms.copy()
    rooms["channel"][0] = 5
    things = np.concatenate([world.things, empty(world.things.dtype, 1)])
    things[-1]["kind"], things[-1]["x"], things[-1]["y"] = ThingKind.EXHIBIT, 2.0, 2.0
    broken = world.with_changes(walls=walls, rooms=rooms, things=things, links=("far/away",))
    findings = validate(broken)
    assert [f.walls for f in with_code(findings, "link-bad-url")] == [(0,)]
    assert [f.rooms for f in with_code(findings, "channel-missing")] == [(0,)]
    assert [f.walls for f in with_code(findings, "window-without-source")] == [(1,)]
    assert [f.things for f in with_code(findings, "thing-without-media")] == [(1,)]


def test_non_finite_numbers_are_found():
    world = square_room()
    things = world.things.copy()
    things["angle"][0] = np.nan
    walls = world.walls.copy()
    walls["front_xoff"][1] = np.inf
    findings = with_code(
        validate(world.with_changes(things=things, walls=walls)), "value-not-finite"
    )
    assert sorted((f.walls, f.things) for f in findings) == [((), (0,)), ((1,), ())]


@PROPERTY
@given(layouts(), st.data())
def test_corrupted_tables_never_crash_the_validator(layout, data):
    """A hostile world (an upload, a broken file) gets findings, never an exception."""
    world = layout.world
    tables = {
        name: getattr(world, name).copy() for name in ("vertices", "walls", "rooms", "things")
    }
    for _ in range(data.draw(st.integers(1, 4))):
        table = tables[data.draw(st.sampled_from(sorted(tables)))]
        column = data.draw(st.sampled_from(table.dtype.names))
        row = data.draw(st.integers(0, len(table) - 1))
        if table.dtype[column].kind == "f":
            value = data.draw(st.sampled_from([np.nan, np.inf, -np.inf, -1e9, 0.0, 1e5]))
        else:
            limits = np.iinfo(table.dtype[column])
            low = max(-2, int(limits.min))  # unsigned columns (flags) cannot hold -1
            value = data.draw(st.integers(low, 12) | st.sampled_from([limits.min, limits.max]))
        table[column][row] = value
    findings = validate(world.with_changes(**tables))
    for finding in findings:
        assert isinstance(finding.severity, Severity) and finding.message
        assert all(isinstance(i, int) for i in finding.walls + finding.rooms + finding.things)


# --- warnings ---------------------------------------------------------------------------


def two_rooms(low: RoomSpec | None = None) -> World:
    hall = RoomSpec("hall", rectangle(0, 0, 4, 4), floor=0.0, ceiling=3.0)
    step = low or RoomSpec("step", rectangle(4, 0, 6, 4), floor=0.5, ceiling=2.5)
    return build_world([hall, step], [spawn(1, 1)])


def portal_of(world: World) -> int:
    return int(np.flatnonzero(world.walls["back"] != NO_INDEX)[0])


@pytest.mark.parametrize("column", ["front_upper", "front_lower", "back_upper", "back_lower"])
def test_a_missing_texture_where_a_height_step_shows_is_a_warning(column):
    world = two_rooms()
    w = portal_of(world)
    front, back = world.walls["front"][w], world.walls["back"][w]
    side = front if column.startswith("front") else back
    other = back if side == front else front
    ceiling, floor = world.rooms["ceiling"], world.rooms["floor"]
    shows = ceiling[side] > ceiling[other] if column.endswith("upper") else (
        floor[side] < floor[other])  # fmt: skip
    findings = validate(replace_walls(world, **{column: (w, NO_INDEX)}))
    assert errors(findings) == []
    missing = [f.walls for f in with_code(findings, "texture-missing")]
    assert missing == ([(w,)] if shows else [])


def test_unknown_unused_textures_and_unused_vertices_are_warnings():
    world = square_room()
    broken = replace_walls(world, front_middle=(0, 42))
    broken = broken.with_changes(
        textures=(*world.textures, Texture("spare", "textures/spare.png")),
        vertices=np.concatenate([world.vertices, world.vertices[:1].copy()]),
    )
    broken.vertices["x"][-1] = 2.0
    broken.vertices["y"][-1] = 2.0
    findings = validate(broken)
    assert errors(findings) == []
    assert [f.walls for f in with_code(findings, "texture-unknown")] == [(0,)]
    assert [f.message for f in with_code(findings, "texture-unused")] == [
        f"texture {len(world.textures)} 'spare' is used by nothing"
    ]
    assert [f.vertices for f in with_code(findings, "vertex-unused")] == [(len(world.vertices),)]


def test_a_portal_with_no_opening_is_a_closed_door_warning():
    world = two_rooms(RoomSpec("block", rectangle(4, 0, 6, 4), floor=3.0, ceiling=5.0))
    findings = validate(world)
    assert errors(findings) == []
    assert [f.walls for f in with_code(findings, "portal-closed")] == [(portal_of(world),)]


# --- exact predicates -------------------------------------------------------------------


def exact_orientation(a, b, c) -> int:
    det = (Fraction(b[0]) - Fraction(a[0])) * (Fraction(c[1]) - Fraction(a[1])) - (
        Fraction(b[1]) - Fraction(a[1])) * (Fraction(c[0]) - Fraction(a[0]))  # fmt: skip
    return (det > 0) - (det < 0)


def naive_orientation(a, b, c) -> int:
    det = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    return (det > 0) - (det < 0)


# Kettner et al., "Classroom examples of robustness problems in geometric computations":
# points a ulp-step apart near (0.5, 0.5), against the line through (12, 12) and (24, 24).
ULP_GRID = [(0.5 + i * 2.0**-53, 0.5 + j * 2.0**-53) for i in range(48) for j in range(48)]


def test_orientation_is_exact_where_naive_float_is_wrong():
    q, r = (12.0, 12.0), (24.0, 24.0)
    wrong = [p for p in ULP_GRID if naive_orientation(p, q, r) != exact_orientation(p, q, r)]
    assert wrong, "the classroom example should defeat naive float orientation"
    assert all(orientation(p, q, r) == exact_orientation(p, q, r) for p in ULP_GRID)


def test_segments_cross_is_exact_where_naive_float_is_wrong():
    """Segment p -> (24, 24) against (12, 12) -> (13, 11): (12, 12) is on or beside the
    first segment by less than float rounding, so only exact arithmetic knows whether the
    second segment pokes through."""
    b, c, d = (24.0, 24.0), (12.0, 12.0), (13.0, 11.0)

    def naive_cross(p):
        return naive_orientation(p, b, c) * naive_orientation(p, b, d) < 0

    def exact_cross(p):
        return exact_orientation(p, b, c) * exact_orientation(p, b, d) < 0

    fooled = [p for p in ULP_GRID if naive_cross(p) != exact_cross(p)]
    assert fooled
    assert all(segments_cross(p, b, c, d) == exact_cross(p) for p in ULP_GRID)


# --- a real map -------------------------------------------------------------------------

FREEDOOM2 = Path("/usr/share/games/doom/freedoom2.wad")


@functools.cache
def freedoom_map01() -> World:
    from worlds.doom import import_map
    from worlds.wad import read_wad

    return import_map(read_wad(FREEDOOM2), "MAP01").world


@pytest.mark.skipif(not FREEDOOM2.exists(), reason="needs Debian's freedoom")
@settings(max_examples=15, deadline=None)
@given(st.data())
def test_a_vertex_moved_in_a_real_map_reports_the_crossings_shapely_sees(data):
    world = freedoom_map01()
    v = data.draw(st.integers(0, len(world.vertices) - 1))
    others = np.flatnonzero(np.arange(len(world.vertices)) != v)
    target = data.draw(st.sampled_from(others))  # towards another vertex: across the map
    t = data.draw(st.floats(0.1, 0.9))
    vertices = world.vertices.copy()
    for axis in ("x", "y"):
        vertices[axis][v] += t * (vertices[axis][target] - vertices[axis][v])
    moved = world.with_changes(vertices=vertices)
    lines = segments(moved)
    walls = moved.walls
    touched = np.flatnonzero((walls["v0"] == v) | (walls["v1"] == v))
    # Keep clear of near-misses (those are vertex-on-wall findings): every endpoint of a moved
    # wall, and every vertex, stays 1e-5 m from the walls it does not belong to.
    ends = shapely.points(np.column_stack([vertices["x"], vertices["y"]]))
    for w in touched:
        gaps = shapely.distance(ends, lines[w])
        gaps[[walls["v0"][w], walls["v1"][w]]] = np.inf
        assume(gaps.min() > 1e-5)
    assume(shapely.distance(ends[v], np.delete(lines, touched)).min() > 1e-5)
    left, right = shapely.STRtree(lines).query(lines[touched], predicate="crosses")
    expected = {tuple(sorted((int(touched[i]), int(j)))) for i, j in zip(left, right, strict=True)}
    event(f"crossings: {min(len(expected), 3)}")
    found = {f.walls for f in with_code(validate(moved), "wall-crossing")}
    assert found == expected


# --- the sample worlds and the command line ----------------------------------------------


def sample_paths() -> list[Path]:
    """Each sample's world file, worlds/samples/NAME/NAME.usda (its rooms layer beside it)."""
    return sorted(p for p in SAMPLES.glob("*/*.usd*") if p.stem == p.parent.name)


@pytest.mark.skipif(not sample_paths(), reason="no sample worlds in worlds/samples yet")
@pytest.mark.parametrize("path", sample_paths(), ids=lambda p: p.name)
def test_sample_worlds_validate_clean(path):
    usd_store = pytest.importorskip("worlds.usd_store")
    assert errors(validate(usd_store.load_world(path))) == []


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "tools.world_cli", "validate", *args],
        capture_output=True, text=True, cwd=REPO, timeout=120,
    )  # fmt: skip


def test_cli_exit_codes_and_messages(tmp_path):
    usd_store = pytest.importorskip("worlds.usd_store")
    good, bad = tmp_path / "good.usda", tmp_path / "bad.usda"
    usd_store.save_world(two_rooms(), good)
    hall = RoomSpec("hall", rectangle(0, 0, 10, 10))
    usd_store.save_world(build_world([hall, RoomSpec("annex", rectangle(8, 8, 12, 12))]), bad)

    ok = run_cli(str(good))
    assert ok.returncode == 0, ok.stderr
    assert "valid, 0 errors" in ok.stdout

    broken = run_cli(str(bad))
    assert broken.returncode == 1, broken.stderr
    assert "error wall-crossing: walls" in broken.stdout
    assert '(rooms "hall", "annex") cross at (10.00, 8.00)' in broken.stdout
    assert 'error room-overlap: room 0 "hall" and room 1 "annex" overlap' in broken.stdout

    as_json = run_cli(str(bad), "--json")
    assert as_json.returncode == 1
    report = json.loads(as_json.stdout)
    assert report["valid"] is False
    assert {f["code"] for f in report["findings"]} >= {"wall-crossing", "room-overlap"}

    missing = run_cli(str(tmp_path / "nowhere.usda"))
    assert missing.returncode == 2
    assert "nowhere.usda" in missing.stderr
