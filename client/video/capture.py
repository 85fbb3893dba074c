"""Sender-side video sources: OpenCV cameras and files, and a synthetic scene for bots and tests.

Every source yields `CapturedFrame`s already scaled to a CU-SeeMe frame size. The colour image
is kept beside the 4-bit grey one because segmentation may use chroma the codec throws away.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from protocol.cuseeme import from_luma


class FrameSize(Enum):
    """The two CU-SeeMe frame sizes, as (width, height)."""

    SMALL = (160, 120)
    LARGE = (320, 240)

    @property
    def width(self) -> int:
        return self.value[0]

    @property
    def height(self) -> int:
        return self.value[1]


class VideoSourceError(RuntimeError):
    """A camera or video file could not be opened or read."""


def luma_from_bgr(bgr: np.ndarray) -> np.ndarray:
    """BT.601 luma of an 8-bit BGR image."""
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)


@dataclass(frozen=True)
class CapturedFrame:
    """One frame at codec size: the colour image and its 4-bit grey rendering."""

    bgr: np.ndarray
    grey4: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "grey4", from_luma(luma_from_bgr(self.bgr)))


class FrameSource(Protocol):
    """Anything the sender can pull frames from."""

    def read(self) -> CapturedFrame | None:
        """The next frame, or None when the source has ended."""
        ...

    def close(self) -> None: ...


def fit_to_size(bgr: np.ndarray, size: FrameSize) -> np.ndarray:
    """Centre-crop to the target aspect ratio, then area-resample to the target size."""
    height, width = bgr.shape[:2]
    target_aspect = size.width / size.height
    if width > height * target_aspect:
        crop = round(height * target_aspect)
        x0 = (width - crop) // 2
        bgr = bgr[:, x0 : x0 + crop]
    else:
        crop = round(width / target_aspect)
        y0 = (height - crop) // 2
        bgr = bgr[y0 : y0 + crop]
    if bgr.shape[1] == size.width and bgr.shape[0] == size.height:
        return np.ascontiguousarray(bgr)
    return cv2.resize(bgr, size.value, interpolation=cv2.INTER_AREA)


class OpenCVSource:
    """A camera (by index) or a video file (by path) read through cv2.VideoCapture."""

    def __init__(
        self, device: int | str | Path, size: FrameSize = FrameSize.SMALL, loop: bool = False
    ) -> None:
        self.size = size
        self.is_file = not isinstance(device, int)
        self.loop = loop and self.is_file
        self._description = f"video file {device}" if self.is_file else f"camera {device}"
        if self.is_file and not Path(device).is_file():
            raise VideoSourceError(f"cannot open {self._description}: no such file; check the path")
        self._capture = cv2.VideoCapture(str(device) if self.is_file else device)
        if not self._capture.isOpened():
            hint = (
                "the file may be corrupt or in a format this OpenCV build cannot decode"
                if self.is_file
                else "no camera answers at that index; try another index or a video file"
            )
            raise VideoSourceError(f"cannot open {self._description}: {hint}")

    def read(self) -> CapturedFrame | None:
        ok, image = self._capture.read()
        if not ok and self.loop:
            self._capture.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, image = self._capture.read()
        if not ok:
            return None
        return CapturedFrame(fit_to_size(image, self.size))

    def close(self) -> None:
        self._capture.release()


@dataclass(frozen=True)
class SyntheticScene:
    """A person-like figure (head and torso) swaying over a fixed textured background.

    Deterministic by seed. Background luma lies in [40, 140] and figure luma in [190, 235], so
    the luma contrast between them is at least `MIN_LUMA_CONTRAST` before noise.
    Gaussian noise of `noise_sigma` (8-bit levels, independent per BGR channel) is added to
    every frame, a fresh draw per frame index.
    """

    seed: int = 0
    size: FrameSize = FrameSize.SMALL
    noise_sigma: float = 0.0

    MIN_LUMA_CONTRAST = 50

    def background(self) -> np.ndarray:
        """The noise-free background, BGR uint8."""
        rng = np.random.default_rng(self.seed)
        w, h = self.size.value
        coarse = rng.uniform(0.0, 1.0, size=(h // 8 + 1, w // 8 + 1, 3)).astype(np.float32)
        smooth = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
        stripes = 0.5 + 0.5 * np.sin(np.arange(w, dtype=np.float32) * (2 * np.pi / 13))
        texture = np.clip(0.7 * smooth + 0.3 * stripes[None, :, None], 0.0, 1.0)
        return _scale_to_luma_range(texture, 40, 140)

    def truth(self, index: int) -> np.ndarray:
        """The figure's mask at frame `index`, uint8 0/1."""
        w, h = self.size.value
        unit = h / 120
        cx = w / 2 + 0.3 * w * np.sin(2 * np.pi * index / 90 + self.seed)
        head_cy = h * 0.35 + 4 * unit * np.sin(2 * np.pi * index / 37)
        mask = np.zeros((h, w), np.uint8)
        cv2.circle(mask, (round(cx), round(head_cy)), round(14 * unit), 1, -1)
        torso_top = round(head_cy + 12 * unit)
        torso = np.array(
            [
                (cx - 14 * unit, torso_top),
                (cx + 14 * unit, torso_top),
                (cx + 26 * unit, h),
                (cx - 26 * unit, h),
            ]
        )
        cv2.fillPoly(mask, [np.round(torso).astype(np.int32)], 1)
        return mask

    def figure_texture(self) -> np.ndarray:
        """The figure's clothing and skin, BGR uint8, as big as the frame."""
        rng = np.random.default_rng(self.seed + 1)
        w, h = self.size.value
        coarse = rng.uniform(0.0, 1.0, size=(h // 16 + 1, w // 16 + 1, 3)).astype(np.float32)
        return _scale_to_luma_range(cv2.resize(coarse, (w, h)), 190, 235)

    def clean_frame(self, index: int) -> np.ndarray:
        """Frame `index` without noise. Negative indices show the empty background."""
        frame = self.background()
        if index >= 0:
            inside = self.truth(index).astype(bool)
            frame[inside] = self.figure_texture()[inside]
        return frame

    def frame(self, index: int) -> CapturedFrame:
        """Frame `index` with noise. Negative indices show the empty background."""
        clean = self.clean_frame(index).astype(np.float32)
        if self.noise_sigma > 0:
            rng = np.random.default_rng([self.seed, index + 2**31])
            clean += rng.normal(0.0, self.noise_sigma, size=clean.shape).astype(np.float32)
        return CapturedFrame(np.clip(np.rint(clean), 0, 255).astype(np.uint8))


class SyntheticSource:
    """A FrameSource over a SyntheticScene, endless; `truth()` gives the last frame's mask."""

    def __init__(self, scene: SyntheticScene) -> None:
        self.scene = scene
        self.index = -1

    def read(self) -> CapturedFrame:
        self.index += 1
        return self.scene.frame(self.index)

    def truth(self) -> np.ndarray:
        return self.scene.truth(self.index)

    def close(self) -> None:
        pass


def _scale_to_luma_range(texture: np.ndarray, low: int, high: int) -> np.ndarray:
    """Map a float texture in [0, 1] per channel to BGR whose luma lies in [low, high].

    Luma is a convex combination of B, G and R, so keeping every channel in [low, high]
    keeps luma there too.
    """
    return np.rint(low + (high - low) * np.clip(texture, 0.0, 1.0)).astype(np.uint8)
