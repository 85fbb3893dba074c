"""The map view: a bird's-eye plan of rooms and portals, everyone's position and heading, your
visibility radius and the rooms whose groups you are in. Drawn with OpenCV into an RGB array,
so the window and the headless contact sheet show the same picture."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from worlds.compiled import CompiledWorld
from worlds.model import NO_INDEX

BACKGROUND = (24, 24, 32)
WALL = (200, 200, 200)
PORTAL = (90, 90, 140)
JOINED_FILL = (40, 70, 40)
SELF = (255, 220, 60)
OTHER = (90, 200, 255)
RADIUS = (255, 220, 60)
MARGIN = 8


@dataclass(frozen=True)
class MapMarker:
    x: float
    y: float
    yaw: float
    label: str


@dataclass(frozen=True)
class MapTransform:
    """World metres to pixels, y up in the world and down on the screen."""

    scale: float
    min_x: float
    max_y: float

    def __call__(self, x: float, y: float) -> tuple[int, int]:
        return (round(MARGIN + (x - self.min_x) * self.scale),
                round(MARGIN + (self.max_y - y) * self.scale))  # fmt: skip

    def points(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Many points at once: (N, 2) int32 pixels, rounded as one point is."""
        px = np.round(MARGIN + (x - self.min_x) * self.scale)
        py = np.round(MARGIN + (self.max_y - y) * self.scale)
        return np.stack([px, py], axis=-1).astype(np.int32)


def fit(compiled: CompiledWorld, width: int, height: int) -> MapTransform:
    bounds = compiled.room_bounds[np.isfinite(compiled.room_bounds).all(axis=1)]
    if not len(bounds):
        return MapTransform(1.0, 0.0, 0.0)
    min_x, min_y = bounds[:, 0].min(), bounds[:, 1].min()
    max_x, max_y = bounds[:, 2].max(), bounds[:, 3].max()
    span_x, span_y = max(max_x - min_x, 1e-3), max(max_y - min_y, 1e-3)
    scale = min((width - 2 * MARGIN) / span_x, (height - 2 * MARGIN) / span_y)
    return MapTransform(float(scale), float(min_x), float(max_y))


def _fill_rooms(image, compiled: CompiledWorld, rooms, to_px: MapTransform) -> None:
    for room in rooms:
        bounds = compiled.room_bounds[room]
        if np.isfinite(bounds).all():
            cv2.rectangle(image, to_px(bounds[0], bounds[3]), to_px(bounds[2], bounds[1]),
                          JOINED_FILL, -1)  # fmt: skip


def _marker(image, to_px: MapTransform, marker: MapMarker, colour, label: bool) -> None:
    centre = to_px(marker.x, marker.y)
    tip = to_px(marker.x + 0.8 * math.cos(marker.yaw), marker.y + 0.8 * math.sin(marker.yaw))
    cv2.circle(image, centre, 4, colour, -1)
    cv2.line(image, centre, tip, colour, 2)
    if label and marker.label:
        cv2.putText(image, marker.label, (centre[0] + 5, centre[1] - 5), cv2.FONT_HERSHEY_SIMPLEX,
                    0.35, colour, 1, cv2.LINE_AA)  # fmt: skip


def draw_map(
    image: np.ndarray,
    compiled: CompiledWorld,
    viewer: MapMarker,
    others: list[MapMarker],
    joined_rooms: frozenset[int],
    radius: float,
) -> None:
    """Draw the plan into `image` ((H, W, 3) uint8 RGB) in place."""
    height, width = image.shape[:2]
    image[:] = BACKGROUND
    to_px = fit(compiled, width, height)
    _fill_rooms(image, compiled, sorted(joined_rooms), to_px)
    # Walls of rooms not yet arrived have neither side; one polylines call per colour keeps
    # 10k-wall maps cheap enough to redraw every frame.
    portal = compiled.back != NO_INDEX
    present = portal | (compiled.front != NO_INDEX)
    ends = np.stack([to_px.points(compiled.x0, compiled.y0),
                     to_px.points(compiled.x1, compiled.y1)], axis=1)  # fmt: skip
    for chosen, colour in ((present & ~portal, WALL), (portal, PORTAL)):
        if chosen.any():
            cv2.polylines(image, list(ends[chosen]), False, colour, 1)
    cv2.circle(image, to_px(viewer.x, viewer.y), max(1, round(radius * to_px.scale)), RADIUS, 1)
    for other in others:
        _marker(image, to_px, other, OTHER, label=True)
    _marker(image, to_px, viewer, SELF, label=False)
