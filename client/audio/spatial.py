"""Per-source stereo gains: where a voice sits, how far, and which way its speaker faces.

Two families of law, with the same inputs:

- The paper's: VL = (1 + sin q) / 2d², VR = (1 − sin q) / 2d², times the cardioid
  a + (cos θ + 1)(1 − a)/2 of the speaker's facing. q is the source's azimuth from the
  listener's facing (positive to the left), θ the angle between the speaker's facing and the
  direction to the listener.
- Web Audio's PannerNode: equal-power panning, inverse / linear / exponential distance models
  and a cone gain.

Defaults: the paper's sinusoidal pan and cardioid, but Web Audio's *inverse* distance model.
The paper's 1/d² amplitude falls 12 dB per doubling of distance, which makes a voice across a
room inaudible; 1/d (−6 dB per doubling) is what a point source does in free air and what
Web Audio and Overte default to. The distance is clamped at `ref_distance`, so the gain never
explodes when two people stand in one spot.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np


class Pan(enum.Enum):
    PAPER = "paper"  # (1 ± sin q) / 2: linear in sin q, -6 dB each side at centre
    EQUAL_POWER = "equal-power"  # Web Audio: cos/sin of the pan angle, -3 dB at centre


class Distance(enum.Enum):
    INVERSE_SQUARE = "inverse-square"  # the paper's 1/d²
    INVERSE = "inverse"  # Web Audio's default
    LINEAR = "linear"
    EXPONENTIAL = "exponential"


class Directivity(enum.Enum):
    CARDIOID = "cardioid"  # the paper's
    CONE = "cone"  # Web Audio's
    NONE = "none"


@dataclass(frozen=True)
class SpatialModel:
    pan: Pan = Pan.PAPER
    distance: Distance = Distance.INVERSE
    directivity: Directivity = Directivity.CARDIOID
    ref_distance: float = 1.0
    max_distance: float = 50.0  # LINEAR reaches silence here
    rolloff: float = 1.0
    cardioid_minimum: float = 0.3  # the paper's a: what is heard from directly behind
    cone_inner_deg: float = 90.0
    cone_outer_deg: float = 270.0
    cone_outer_gain: float = 0.3


@dataclass(frozen=True)
class Listener:
    x: float
    y: float
    yaw: float  # radians, counter-clockwise from +x


def azimuth(listener: Listener, sx: np.ndarray, sy: np.ndarray) -> np.ndarray:
    """The angle q of each source from the listener's facing, positive to the left."""
    bearing = np.arctan2(sy - listener.y, sx - listener.x)
    return np.angle(np.exp(1j * (bearing - listener.yaw)))


def pan_gains(model: SpatialModel, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    sin_q = np.sin(q)
    if model.pan is Pan.PAPER:
        return (1 + sin_q) / 2, (1 - sin_q) / 2
    # Web Audio folds the azimuth into [-90°, 90°] (front/back ambiguity) and measures it
    # positive to the right; x = (azimuth + 90°) / 180° then gives cos and sin gains.
    folded = np.arcsin(np.clip(sin_q, -1, 1))
    x = (np.pi / 2 - folded) / np.pi
    return np.cos(x * np.pi / 2), np.sin(x * np.pi / 2)


def distance_gain(model: SpatialModel, d: np.ndarray) -> np.ndarray:
    ref, rolloff = model.ref_distance, model.rolloff
    d = np.maximum(d, ref)
    if model.distance is Distance.INVERSE_SQUARE:
        return (ref / d) ** 2
    if model.distance is Distance.INVERSE:
        return ref / (ref + rolloff * (d - ref))
    if model.distance is Distance.LINEAR:
        span = max(model.max_distance - ref, 1e-9)
        return 1 - rolloff * (np.minimum(d, model.max_distance) - ref) / span
    return (d / ref) ** -rolloff


def directivity_gain(
    model: SpatialModel,
    listener: Listener,
    sx: np.ndarray,
    sy: np.ndarray,
    facing_x: np.ndarray,
    facing_y: np.ndarray,
) -> np.ndarray:
    """How much of a speaker's voice goes towards the listener, from the speaker's facing."""
    if model.directivity is Directivity.NONE:
        return np.ones(np.shape(sx))
    to_x, to_y = listener.x - sx, listener.y - sy
    norm = np.hypot(to_x, to_y) * np.hypot(facing_x, facing_y)
    cos_theta = np.where(norm > 0, (to_x * facing_x + to_y * facing_y) / np.maximum(norm, 1e-12), 1)
    if model.directivity is Directivity.CARDIOID:
        a = model.cardioid_minimum
        return a + (cos_theta + 1) * (1 - a) / 2
    angle = np.degrees(np.arccos(np.clip(cos_theta, -1, 1)))
    inner, outer = model.cone_inner_deg / 2, model.cone_outer_deg / 2
    blend = np.clip((angle - inner) / max(outer - inner, 1e-9), 0, 1)
    return 1 + blend * (model.cone_outer_gain - 1)


def source_gains(
    model: SpatialModel,
    listener: Listener,
    sx: np.ndarray,
    sy: np.ndarray,
    facing_x: np.ndarray,
    facing_y: np.ndarray,
) -> np.ndarray:
    """(n, 2) left/right amplitude gains for n sources, before occlusion."""
    sx, sy = np.asarray(sx, float), np.asarray(sy, float)
    left, right = pan_gains(model, azimuth(listener, sx, sy))
    d = np.hypot(sx - listener.x, sy - listener.y)
    common = distance_gain(model, d) * directivity_gain(
        model, listener, sx, sy, np.asarray(facing_x, float), np.asarray(facing_y, float)
    )
    return np.column_stack([left * common, right * common])
