"""Top-down maps of a world: rooms filled in their channel's colour, solid walls drawn,
portals dashed, windows, doors and links in their own colours, things marked.

`render_map` draws an RGB image with OpenCV; `map_svg` writes the same picture as SVG, in
world coordinates (metres, y up), so it stays sharp at any zoom.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass
from xml.sax.saxutils import escape

import cv2
import numpy as np
import shapely

from worlds.errors import WorldError
from worlds.geometry import room_polygons
from worlds.model import NO_INDEX, ThingKind, WallFlag, World

BACKGROUND = (32, 32, 40)
WALL_COLOURS = {  # RGB, checked in this order
    WallFlag.LINK: (220, 60, 220),
    WallFlag.WINDOW: (70, 160, 255),
    WallFlag.DOOR: (150, 90, 40),
}
SOLID, PORTAL = (20, 20, 20), (235, 235, 235)
THING_COLOURS = {ThingKind.SPAWN: (40, 200, 80), ThingKind.EXHIBIT: (255, 160, 0),
                 ThingKind.CYLINDER: (230, 40, 40)}  # fmt: skip
DASH = 0.3  # metres of dash, and of gap, along a portal


def channel_colour(channel: int) -> tuple[int, int, int]:
    """A light colour per channel, hues spread by the golden angle; grey for none."""
    if channel == NO_INDEX:
        return (150, 150, 150)
    r, g, b = colorsys.hsv_to_rgb((channel * 0.618034) % 1.0, 0.45, 0.9)
    return (round(r * 255), round(g * 255), round(b * 255))


def wall_colours(world: World) -> np.ndarray:
    """(walls, 3) RGB: the first special flag's colour, else solid or portal."""
    flags = world.walls["flags"]
    colours = np.where((world.walls["back"] == NO_INDEX)[:, None], SOLID, PORTAL)
    for flag, colour in reversed(WALL_COLOURS.items()):
        colours[(flags & flag) != 0] = colour
    return colours.astype(np.uint8)


@dataclass(frozen=True)
class MapFrame:
    """World metres to image pixels: x right, y up on the map."""

    min_x: float
    max_y: float
    scale: float  # pixels per metre
    margin: int
    width: int
    height: int

    @classmethod
    def fit(cls, world: World, max_size: int = 1600, margin: int = 16) -> MapFrame:
        x, y = world.vertices["x"], world.vertices["y"]
        if len(x) == 0:
            return cls(0.0, 0.0, 1.0, margin, 2 * margin, 2 * margin)
        span = max(float(x.max() - x.min()), float(y.max() - y.min()), 1e-6)
        scale = (max_size - 2 * margin) / span
        width = round(float(x.max() - x.min()) * scale) + 2 * margin
        height = round(float(y.max() - y.min()) * scale) + 2 * margin
        return cls(float(x.min()), float(y.max()), scale, margin, width, height)

    def pixels(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) metres -> int32 pixels."""
        px = (xy[..., 0] - self.min_x) * self.scale + self.margin
        py = (self.max_y - xy[..., 1]) * self.scale + self.margin
        return np.rint(np.stack([px, py], axis=-1)).astype(np.int32)


def _rings(polygon: shapely.Polygon | shapely.MultiPolygon) -> list[np.ndarray]:
    parts = [polygon] if isinstance(polygon, shapely.Polygon) else list(polygon.geoms)
    return [
        np.asarray(ring.coords)[:, :2]
        for part in parts
        if not part.is_empty
        for ring in (part.exterior, *part.interiors)
    ]


def dashes(start: np.ndarray, end: np.ndarray, dash: float = DASH) -> tuple[np.ndarray, ...]:
    """Cut segments into dashes `dash` long with `dash` gaps: (starts, ends)."""
    length = np.hypot(*(end - start).T)
    count = np.maximum(np.ceil(length / (2 * dash)), 1).astype(int)
    segment = np.repeat(np.arange(len(start)), count)
    k = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    step = np.where(length > 0, dash / np.maximum(length, 1e-12), 0)[segment]
    t0 = np.minimum(2 * k * step, 1.0)
    t1 = np.minimum(t0 + step, 1.0)
    direction = (end - start)[segment]
    return start[segment] + t0[:, None] * direction, start[segment] + t1[:, None] * direction


def render_map(world: World, max_size: int = 1600) -> np.ndarray:
    """An RGB top-down map."""
    frame = MapFrame.fit(world, max_size)
    image = np.full((frame.height, frame.width, 3), BACKGROUND, dtype=np.uint8)
    for room, polygon in enumerate(room_polygons(world)):
        rings = [frame.pixels(ring) for ring in _rings(polygon)]
        if rings:
            cv2.fillPoly(image, rings, channel_colour(int(world.rooms["channel"][room])))
    start, end = world.wall_points()
    colours = wall_colours(world)
    portal = (world.walls["back"] != NO_INDEX) & (world.walls["flags"] == 0)
    width = max(1, round(frame.scale * 0.06))
    for wall in np.flatnonzero(~portal):
        a, b = frame.pixels(start[wall]), frame.pixels(end[wall])
        cv2.line(
            image, tuple(a), tuple(b), tuple(int(c) for c in colours[wall]), width, cv2.LINE_AA
        )
    dash_a, dash_b = dashes(start[portal], end[portal])
    for a, b in zip(frame.pixels(dash_a), frame.pixels(dash_b), strict=True):
        cv2.line(image, tuple(a), tuple(b), PORTAL, max(1, width // 2), cv2.LINE_AA)
    _draw_things(image, world, frame)
    return image


def _thing_outline(thing) -> np.ndarray:
    """A thing's mark in metres: an exhibit's plane, a cylinder's facets, a spawn's arrow."""
    x, y, angle = float(thing["x"]), float(thing["y"]), float(thing["angle"])
    kind = int(thing["kind"])
    if kind == ThingKind.EXHIBIT:
        along = np.array([-np.sin(angle), np.cos(angle)]) * max(float(thing["width"]), 0.2) / 2
        centre = np.array([x, y])
        return np.array([centre + along, centre - along])
    if kind == ThingKind.CYLINDER:
        facets = max(int(thing["facets"]), 3)
        turn = np.linspace(0, 2 * np.pi, facets, endpoint=False)
        radius = max(float(thing["radius"]), 0.2)
        return np.column_stack([x + radius * np.cos(turn), y + radius * np.sin(turn)])
    tip = np.array([x + 0.5 * np.cos(angle), y + 0.5 * np.sin(angle)])
    return np.array([[x, y], tip])


def _draw_things(image: np.ndarray, world: World, frame: MapFrame) -> None:
    radius = max(2, round(frame.scale * 0.2))
    for thing in world.things:
        colour = THING_COLOURS.get(int(thing["kind"]), (255, 255, 255))
        outline = frame.pixels(_thing_outline(thing))
        closed = int(thing["kind"]) == ThingKind.CYLINDER
        cv2.polylines(image, [outline], closed, colour, max(1, radius // 2), cv2.LINE_AA)
        if int(thing["kind"]) == ThingKind.SPAWN:
            cv2.circle(image, tuple(outline[0]), radius, colour, -1, cv2.LINE_AA)


def write_png(world: World, path, max_size: int = 1600) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(render_map(world, max_size), cv2.COLOR_RGB2BGR)):
        raise WorldError(str(path), "could not be written", "is the disk full?")


def _hex(colour) -> str:
    return "#{:02x}{:02x}{:02x}".format(*(int(c) for c in colour))


def _path_data(rings: list[np.ndarray]) -> str:
    return " ".join(
        "M " + " L ".join(f"{x:.3f} {y:.3f}" for x, y in ring[:-1]) + " Z" for ring in rings
    )


def _segments_data(start: np.ndarray, end: np.ndarray) -> str:
    return " ".join(
        f"M {a[0]:.3f} {a[1]:.3f} L {b[0]:.3f} {b[1]:.3f}" for a, b in zip(start, end, strict=True)
    )


def map_svg(world: World) -> str:
    """The map as an SVG document in world coordinates."""
    x, y = world.vertices["x"], world.vertices["y"]
    if len(x):
        min_x, min_y, max_x, max_y = x.min() - 1, y.min() - 1, x.max() + 1, y.max() + 1
    else:
        min_x, min_y, max_x, max_y = 0.0, 0.0, 1.0, 1.0
    parts = [
        '<svg xmlns="http://www.w3.org/2000/svg" '
        f'viewBox="{min_x:.3f} {-max_y:.3f} {max_x - min_x:.3f} {max_y - min_y:.3f}">',
        f"<title>{escape(world.name)}</title>",
        f'<rect x="{min_x:.3f}" y="{-max_y:.3f}" width="{max_x - min_x:.3f}" '
        f'height="{max_y - min_y:.3f}" '
        f'fill="{_hex(BACKGROUND)}"/>',
        '<g transform="scale(1,-1)" stroke-linecap="round">',
    ]
    for room, polygon in enumerate(room_polygons(world)):
        colour = _hex(channel_colour(int(world.rooms["channel"][room])))
        parts.append(
            f'<path class="room" fill-rule="evenodd" fill="{colour}" '
            f'd="{_path_data(_rings(polygon))}"><title>{escape(world.room_names[room])}</title></path>'
        )
    start, end = world.wall_points()
    colours = wall_colours(world)
    portal = (world.walls["back"] != NO_INDEX) & (world.walls["flags"] == 0)
    for colour in np.unique(colours[~portal], axis=0):
        chosen = ~portal & np.all(colours == colour, axis=1)
        parts.append(
            f'<path class="wall" fill="none" stroke="{_hex(colour)}" stroke-width="0.08" '
            f'd="{_segments_data(start[chosen], end[chosen])}"/>'
        )
    if portal.any():
        parts.append(
            f'<path class="portal" fill="none" stroke="{_hex(PORTAL)}" stroke-width="0.04" '
            f'stroke-dasharray="{DASH} {DASH}" d="{_segments_data(start[portal], end[portal])}"/>'
        )
    for thing in world.things:
        kind = int(thing["kind"])
        colour = _hex(THING_COLOURS.get(kind, (255, 255, 255)))
        outline = " ".join(f"{px:.3f},{py:.3f}" for px, py in _thing_outline(thing))
        tag = "polygon" if kind == ThingKind.CYLINDER else "polyline"
        parts.append(
            f'<{tag} class="thing kind-{kind}" fill="none" stroke="{colour}" stroke-width="0.1" '
            f'points="{outline}"/>'
        )
        if kind == ThingKind.SPAWN:
            parts.append(
                f'<circle class="spawn" cx="{thing["x"]:.3f}" cy="{thing["y"]:.3f}" r="0.2" '
                f'fill="{colour}"/>'
            )
    parts.append("</g></svg>\n")
    return "\n".join(parts)
