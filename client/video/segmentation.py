"""Foreground segmentation by thresholded background difference (the paper's algorithm).

The user captures the empty background; each frame is differenced against it, thresholded
with the user's visibility setting, and cleaned with a 3x3 binary median. The paper's
variants (separable median, colour metrics, multiresolution) are options of the config.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace
from enum import Enum

import cv2
import numpy as np

from client.video import difference, median


class SegmentationError(RuntimeError):
    """The segmenter was used out of order or given a frame it cannot use."""


class ColourMetric(Enum):
    LUMA = "luma"
    UV = "uv"
    NORMALISED_CHROMA = "normalised-chroma"


class MedianFilter(Enum):
    EXACT = "exact"  # counting, with lookup tables over 8 pixels
    EXACT_16 = "exact-16"  # the same counts, tables over 16 pixels
    SEPARABLE = "separable"
    NONE = "none"


@dataclass(frozen=True)
class SegmenterConfig:
    """threshold: distance (in 8-bit luma levels) above which a pixel is foreground.
    drift_rate: weight of each new frame in the background's running average, 0 for none.
    """

    threshold: int = 24
    metric: ColourMetric = ColourMetric.LUMA
    median: MedianFilter = MedianFilter.EXACT
    multiresolution: bool = False
    drift_rate: float = 0.0

    def __post_init__(self) -> None:
        if not 0 <= self.threshold <= 255:
            raise ValueError(f"threshold {self.threshold} is outside 0..255")
        if not 0.0 <= self.drift_rate <= 1.0:
            raise ValueError(f"drift_rate {self.drift_rate} is outside 0..1")


_DISTANCE = {
    ColourMetric.LUMA: difference.luma_distance,
    ColourMetric.UV: difference.uv_distance,
    ColourMetric.NORMALISED_CHROMA: difference.normalised_chroma_distance,
}
_MEDIAN = {
    MedianFilter.EXACT: median.median3x3_packed,
    MedianFilter.EXACT_16: functools.partial(median.median3x3_packed, pixels_per_lookup=16),
    MedianFilter.SEPARABLE: median.separable_median_packed,
}


class Segmenter:
    """Holds the captured background; the UI drives it frame by frame."""

    def __init__(self, config: SegmenterConfig = SegmenterConfig()) -> None:
        self.config = config
        self._background: np.ndarray | None = None

    @property
    def background(self) -> np.ndarray | None:
        """The current background planes (H, W, C) float32, drift included."""
        return self._background

    def set_threshold(self, threshold: int) -> None:
        self.config = replace(self.config, threshold=int(threshold))

    def capture_background(self, image: np.ndarray) -> None:
        """Take `image` (BGR, or grey for the luma metric) as the empty scene; drops drift."""
        planes = self._planes(image)
        height, width = planes.shape[:2]
        word = 16 if self.config.median is MedianFilter.EXACT_16 else 8
        if width % word or (self.config.multiresolution and height % difference.BLOCK):
            raise SegmentationError(
                f"frame size {width}x{height} does not fit: the median works on {word} pixels"
                " at a time and multiresolution on 8x8 blocks; use a CU-SeeMe frame size"
            )
        self._background = planes.astype(np.float32)

    def segment(self, image: np.ndarray) -> np.ndarray:
        """Foreground mask (H, W) uint8, 1 = foreground, for a frame like the background."""
        if self._background is None:
            raise SegmentationError("no background yet: capture the empty scene first")
        planes = self._planes(image)
        if planes.shape != self._background.shape:
            raise SegmentationError(
                f"frame shape {planes.shape} differs from the background's "
                f"{self._background.shape}; recapture the background after resizing"
            )
        distance = _DISTANCE[self.config.metric](planes, self._background)
        if self.config.multiresolution:
            packed = difference.multiresolution_threshold_packed(distance, self.config.threshold)
        else:
            packed = difference.threshold_packed(distance, self.config.threshold)
        if self.config.median is not MedianFilter.NONE:
            packed = _MEDIAN[self.config.median](packed)
        mask = median.unpack_mask(packed)
        if self.config.drift_rate > 0:
            difference.drift_background(
                self._background, planes, mask, self.config.drift_rate, self.config.threshold
            )
        return mask

    def _planes(self, image: np.ndarray) -> np.ndarray:
        if image.dtype != np.uint8:
            raise SegmentationError(f"frames must be uint8, got {image.dtype}")
        if image.ndim == 2:
            if self.config.metric is not ColourMetric.LUMA:
                raise SegmentationError(
                    f"the {self.config.metric.value} metric needs colour frames, got grey"
                )
            return image[:, :, None]
        if image.ndim != 3 or image.shape[2] != 3:
            raise SegmentationError(
                f"frames must be (H, W, 3) BGR or (H, W) grey, got {image.shape}"
            )
        if self.config.metric is ColourMetric.LUMA:
            return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)[:, :, None]
        return cv2.cvtColor(image, cv2.COLOR_BGR2YUV)


def threshold_from_noise(background: np.ndarray, sample: np.ndarray, k: float = 3.0) -> int:
    """A visibility threshold from two grey views of the scene.

    The noise of their difference is estimated robustly (1.4826 x median absolute deviation,
    so a few foreground pixels barely move it; a large figure inflates it) and the threshold
    set at k sigma, at least 8 levels to stay above quantisation and compression error.
    """
    diff = sample.astype(np.float32) - background.astype(np.float32)
    sigma = 1.4826 * float(np.median(np.abs(diff - np.median(diff))))
    return int(min(255, max(8, np.ceil(k * sigma))))
