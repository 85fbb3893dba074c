"""Participants and exhibits as textured planes ("sprites"), and the pose helpers for them.

A participant's video frame is 4-bit CU-SeeMe grey (value v shows as luma 255 - 17v, 0 is
white); when the stream is segmented, value 0 is transparent. Seen from behind, a plane shows
the default bitmap mirrored (it is mapped like the front, so it reads reversed); a lurker,
who sends no video, shows the default bitmap in front too. Participants who send no position
ride the room's rotating multi-faceted cylinder, one facet each.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from worlds.model import ThingKind, World

VIDEO_WIDTH, VIDEO_HEIGHT = 160, 120
ASPECT = VIDEO_HEIGHT / VIDEO_WIDTH
# CU-SeeMe 4-bit value -> luma, for every byte (above 15 shows as 15), so frames need no clamp.
GREY_LUT = (255 - 17 * np.minimum(np.arange(256), 15)).astype(np.uint8)


class SpriteKind(enum.IntEnum):
    PARTICIPANT = 1
    EXHIBIT = 2


@dataclass(frozen=True, eq=False)
class Sprite:
    """A vertical plane centred on (x, y), from z_bottom up `height` metres, `width` wide,
    its front facing `yaw` (radians, 0 = +x). `frame` is a 4-bit (H, W) uint8 video frame or
    None (a lurker); exhibits may name an atlas `texture` instead."""

    x: float
    y: float
    z_bottom: float
    width: float
    height: float
    yaw: float
    frame: np.ndarray | None = None
    segmented: bool = False
    kind: SpriteKind = SpriteKind.PARTICIPANT
    texture: str | None = None

    @property
    def normal(self) -> tuple[float, float]:
        return math.cos(self.yaw), math.sin(self.yaw)

    def edge_points(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """The plane's ends: where the frame's column 0 is drawn, and its last column.

        Facing the plane (looking along -normal), column 0 is on the viewer's left."""
        nx, ny = self.normal
        half = self.width / 2
        return (self.x + half * ny, self.y - half * nx), (self.x - half * ny, self.y + half * nx)


@dataclass(frozen=True)
class FacetPose:
    x: float
    y: float
    yaw: float
    width: float


def default_bitmap(width: int = VIDEO_WIDTH, height: int = VIDEO_HEIGHT) -> np.ndarray:
    """A head-and-shoulders silhouette (4-bit, 0 = transparent) for lurkers and backs. It is
    asymmetric (a parting on the left of the face), so its mirror image is recognisable."""
    yy, xx = np.mgrid[:height, :width]
    u = (xx + 0.5) / width - 0.5
    v = (yy + 0.5) / height
    head = (u / 0.2) ** 2 + ((v - 0.38) / 0.28) ** 2 <= 1.0
    shoulders = (v > 0.72) & ((u / 0.45) ** 2 + ((v - 1.05) / 0.35) ** 2 <= 1.0)
    bitmap = np.zeros((height, width), np.uint8)
    bitmap[shoulders] = 9
    bitmap[head] = 6
    parting = head & (v < 0.22) & (u < -0.02)
    bitmap[parting] = 13
    return bitmap


def cylinder_facets(world: World, thing: int, time: float) -> list[FacetPose]:
    """The facet poses of cylinder thing `thing` at `time` seconds: a regular polygon of
    `facets` sides whose apothem is `radius`, turning at `speed` rad/s, facets facing out."""
    row = world.things[thing]
    if row["kind"] != ThingKind.CYLINDER:
        raise ValueError(f"thing {thing} is not a cylinder (kind {int(row['kind'])})")
    facets = int(row["facets"])
    if facets < 3 or row["radius"] <= 0:
        raise ValueError(f"cylinder thing {thing} needs >= 3 facets and a positive radius")
    apothem = float(row["radius"])
    width = 2 * apothem * math.tan(math.pi / facets)
    spin = float(row["speed"]) * time
    poses = []
    for i in range(facets):
        yaw = spin + 2 * math.pi * i / facets
        poses.append(FacetPose(float(row["x"]) + apothem * math.cos(yaw),
                               float(row["y"]) + apothem * math.sin(yaw), yaw, width))  # fmt: skip
    return poses


def cylinder_sprites(
    world: World,
    thing: int,
    time: float,
    frames: list[np.ndarray | None],
    floor: float = 0.0,
    segmented: bool = False,
) -> list[Sprite]:
    """Pose-less participants on cylinder `thing`, one facet each (facets beyond the
    participants stay empty; participants beyond the facets are not shown)."""
    z = floor + float(world.things[thing]["z"])
    return [
        Sprite(f.x, f.y, z, f.width, f.width * ASPECT, f.yaw, frame, segmented)
        for f, frame in zip(cylinder_facets(world, thing, time), frames, strict=False)
    ]


def exhibit_sprites(world: World, floors: np.ndarray) -> list[Sprite]:
    """Exhibit things as planes textured by their image, `z` metres above their room's floor
    (`floors[i]` is thing i's floor height)."""
    sprites = []
    for i in np.flatnonzero(world.things["kind"] == ThingKind.EXHIBIT):
        t = world.things[i]
        name = world.sources[t["ref"]] if t["ref"] >= 0 else None
        sprites.append(Sprite(float(t["x"]), float(t["y"]), float(floors[i] + t["z"]),
                              float(t["width"]), float(t["height"]), float(t["angle"]),
                              kind=SpriteKind.EXHIBIT, texture=name))  # fmt: skip
    return sprites
