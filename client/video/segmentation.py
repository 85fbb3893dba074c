"""Foreground segmentation by thresholded background difference (the paper's algorithm).

The user captures the empty background; each frame is differenced against it, thresholded
with the user's visibility setting, and cleaned with a 3x3 binary median. The paper's
variants (separable median, colour metrics, multiresolution) are options of the config, and
so are our additions: a background captured from several views, whose measured noise sets
the threshold (for the whole scene, or per pixel), a shadow-tolerant metric, shadow
suppression on the UV metric, and drift.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from enum import Enum

import cv2
import numpy as np
from numba import njit

from client.video import difference, median
from client.video.median import MEDIAN_COUNT


class SegmentationError(RuntimeError):
    """The segmenter was used out of order or given a frame it cannot use."""


class ColourMetric(Enum):
    LUMA = "luma"
    UV = "uv"
    NORMALISED_CHROMA = "normalised-chroma"
    SHADOW_TOLERANT = "shadow-tolerant"


class MedianFilter(Enum):
    EXACT = "exact"  # counting, with lookup tables over 8 pixels
    EXACT_16 = "exact-16"  # the same counts, tables over 16 pixels
    SEPARABLE = "separable"
    NONE = "none"


_EXACT = (MedianFilter.EXACT, MedianFilter.EXACT_16)
# The filters as the compiled pipeline's codes (an exact one's is its table's pixels).
_MEDIAN_KIND = {
    MedianFilter.EXACT: 8,
    MedianFilter.EXACT_16: 16,
    MedianFilter.SEPARABLE: median.SEPARABLE,
    MedianFilter.NONE: median.UNFILTERED,
}


@dataclass(frozen=True)
class SegmenterConfig:
    """threshold: distance (in 8-bit luma levels) above which a pixel is foreground.
    drift_rate: weight of each new frame in the background's running average, 0 for none.
    capture_views: frames the capture control takes; from two or more the background is
    their per-pixel median and the threshold is set from their measured noise sigma, as
    max(noise_floor, ceil(noise_k * sigma)) (the UI's control can move it afterwards).
    per_pixel_noise: each pixel's threshold is also at least noise_k times that pixel's own
    measured sigma, so flickering or noisy spots need a larger change than quiet ones.
    shadow_tolerance: with the UV metric, a pixel that is the background dimmed (a shadow,
    to within this many levels of colour change) is background; 0 for none.
    darkest_shadow: the deepest such dimming, as a luma ratio (MOG2's tau; 0.5 is its
    default). Soft outdoor shadows dim the ground far less than that, while a dark figure
    on light ground can be a close dim copy of it: a higher bound keeps such figures.
    median_keep, median_fill: with an exact median, the ones of its 3x3 window a foreground
    pixel needs to stay (2..5) and a background pixel needs to turn foreground (5..8); 5 and
    5 are the median. The median wears 1-2 pixel wide heads, feet and limbs off small figures;
    a lower keep spares them (lone pixels and pairs still go), a higher fill stops the figure
    growing into the corners of the background around it.
    The defaults are the paper's algorithm: one view, luma, exact median, one threshold.
    """

    threshold: int = 24
    metric: ColourMetric = ColourMetric.LUMA
    median: MedianFilter = MedianFilter.EXACT
    multiresolution: bool = False
    drift_rate: float = 0.0
    capture_views: int = 1
    noise_k: float = 3.0
    noise_floor: int = 8
    per_pixel_noise: bool = False
    shadow_tolerance: float = 0.0
    darkest_shadow: float = difference.SHADOW_MIN_RATIO
    median_keep: int = MEDIAN_COUNT
    median_fill: int = MEDIAN_COUNT

    def __post_init__(self) -> None:
        if not 0 <= self.threshold <= 255:
            raise ValueError(f"threshold {self.threshold} is outside 0..255")
        if not 0.0 <= self.drift_rate <= 1.0:
            raise ValueError(f"drift_rate {self.drift_rate} is outside 0..1")
        if self.capture_views < 1:
            raise ValueError(f"capture_views {self.capture_views} must be at least 1")
        if not 0.0 <= self.shadow_tolerance <= 255.0:
            raise ValueError(f"shadow_tolerance {self.shadow_tolerance} is outside 0..255")
        if self.shadow_tolerance > 0 and self.metric is not ColourMetric.UV:
            raise ValueError(f"shadow_tolerance works with the uv metric, not {self.metric.value}")
        if not 0.0 < self.darkest_shadow < 1.0:
            raise ValueError(f"darkest_shadow {self.darkest_shadow} is outside (0, 1)")
        if self.darkest_shadow != difference.SHADOW_MIN_RATIO and self.shadow_tolerance == 0:
            raise ValueError("darkest_shadow works with shadow suppression (shadow_tolerance > 0)")
        median.require_window_counts(self.median_keep, self.median_fill)
        if self.median not in _EXACT and (self.median_keep, self.median_fill) != (
            MEDIAN_COUNT,
            MEDIAN_COUNT,
        ):
            raise ValueError(
                f"median_keep and median_fill work with an exact median, not {self.median.value}"
            )
        if self.noise_k <= 0 or not 0 <= self.noise_floor <= 255:
            raise ValueError(
                f"noise rule k={self.noise_k}, floor={self.noise_floor}: k must be > 0 and the"
                " floor within 0..255"
            )

    def threshold_for(self, sigma: float) -> int:
        """The noise rule: a threshold for measured noise sigma (8-bit levels)."""
        return int(min(255, max(self.noise_floor, np.ceil(self.noise_k * sigma))))


# The paper's algorithm, and the configuration benchmarks/segmentation.py's held-out
# protocol chose on its training sequences only (it prints whether its choice still is this
# one); on the held-out sequences it beats the paper's on every one (benchmarks/RESULTS.md).
# Its 16-pixel median tables are a speed choice: the same masks as 8-pixel ones, faster.
PRESETS = {
    "paper": SegmenterConfig(),
    "tuned": SegmenterConfig(
        metric=ColourMetric.UV, shadow_tolerance=6.0, darkest_shadow=0.7,
        median=MedianFilter.EXACT_16, median_keep=4, median_fill=7, multiresolution=True,
        drift_rate=0.02, capture_views=30, noise_k=1.0, noise_floor=12, per_pixel_noise=True,
    ),
}  # fmt: skip

_METRIC_CODE = {
    ColourMetric.LUMA: difference.LUMA,
    ColourMetric.UV: difference.UV,
    ColourMetric.NORMALISED_CHROMA: difference.NORMALISED_CHROMA,
    ColourMetric.SHADOW_TOLERANT: difference.SHADOW_TOLERANT,
}


@dataclass(frozen=True)
class BackgroundModel:
    """A captured empty scene in one metric's planes, and the noise measured on it.

    planes: (C, H, W) float32, the per-pixel median of the views.
    spread: (H, W) float32, each pixel's robust sigma of the metric's distance from the
    views to that median (1.4826 x the median distance); None from a single view.
    """

    planes: np.ndarray
    spread: np.ndarray | None

    @property
    def scene_sigma(self) -> float | None:
        """The typical pixel's sigma: the median over pixels, so noisy spots barely move it."""
        return None if self.spread is None else float(np.median(self.spread))


def _checked_frame(image: np.ndarray, metric: ColourMetric) -> np.ndarray:
    """A BGR (or, for luma, grey) uint8 frame (H, W[, 3]) checked, as the compiled pipeline
    takes it: for luma its grey plane (1, H, W), else the BGR image, C-contiguous."""
    if image.dtype != np.uint8:
        raise SegmentationError(f"frames must be uint8, got {image.dtype}")
    if image.ndim == 2:
        if metric is not ColourMetric.LUMA:
            raise SegmentationError(f"the {metric.value} metric needs colour frames, got grey")
        return np.ascontiguousarray(image)[None]
    if image.ndim != 3 or image.shape[2] != 3:
        raise SegmentationError(f"frames must be (H, W, 3) BGR or (H, W) grey, got {image.shape}")
    if metric is ColourMetric.LUMA:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)[None]
    return np.ascontiguousarray(image)


@njit(cache=True, nogil=True)
def _planes(frame: np.ndarray, metric: int) -> np.ndarray:
    """A checked frame (see _checked_frame) as the planes (C, H, W) the metric compares."""
    return frame if metric == difference.LUMA else difference.yuv_planes(frame)


def colour_planes(image: np.ndarray, metric: ColourMetric) -> np.ndarray:
    """A BGR (or, for luma, grey) uint8 frame (H, W[, 3]) as the planes (C, H, W) the
    metric compares."""
    return _planes(_checked_frame(image, metric), _METRIC_CODE[metric])


# The whole per-frame pipeline in one compiled call: calls between compiled functions cost
# nothing and their arrays are never boxed, where each stage called from Python cost about
# 1 us. numba's on-disk cache keys this function on this file's source only, not on the
# kernels it calls (difference.py, median.py): `make kernels` (which `make test` and `make
# demo` run) drops every cache once any kernel source changed; without make, delete
# client/video/__pycache__/segmentation.*.nb[ic] (tests/video/test_pipeline.py fails else).
@njit(cache=True, nogil=True)
def _segment_frame(
    frame: np.ndarray,
    background: np.ndarray,
    thresholds: np.ndarray,
    metric: int,
    tolerance: float,
    darkest: float,
    multiresolution: bool,
    median_kind: int,
    keep: int,
    fill: int,
    table: np.ndarray,
    spread: np.ndarray,
    drift_rate: float,
    drift_limit: float,
) -> np.ndarray:
    """Mask (H, W) uint8 of a checked frame (see _checked_frame), drifting the background."""
    planes = _planes(frame, metric)
    distance = difference.distance(planes, background, metric, tolerance, darkest, thresholds)
    if multiresolution:
        packed = difference.multiresolution_threshold_packed(distance, thresholds)
    else:
        packed = difference.threshold_packed(distance, thresholds)
    mask = median.unpack_mask(median.filtered(packed, median_kind, keep, fill, table, spread))
    if drift_rate > 0:
        difference.drift_background(background, planes, mask, drift_rate, drift_limit)
    return mask


def _kernel_settings(config: SegmenterConfig) -> tuple:
    """_segment_frame's arguments after the arrays, for a config (typed as it compiles)."""
    kind = _MEDIAN_KIND[config.median]
    return (
        _METRIC_CODE[config.metric],
        float(config.shadow_tolerance),
        float(config.darkest_shadow),
        bool(config.multiresolution),
        kind,
        int(config.median_keep),
        int(config.median_fill),
        median.row_count_table(16 if kind == 16 else 8),  # the 8-pixel one unused unless exact
        median.spread_table(),
        float(config.drift_rate),
        float(config.threshold),
    )


def grouped_median(values: np.ndarray) -> np.ndarray:
    """Median along axis 0 of integer samples, interpolated inside its unit-wide bin.

    Distances are whole levels, so a plain median of small noise jumps between 0, 1 and 2;
    the grouped-data median spreads each level over [v - 0.5, v + 0.5] and is continuous.
    """
    count = values.shape[0]
    lower = np.partition(values, (count - 1) // 2, axis=0)[(count - 1) // 2]
    below = np.count_nonzero(values < lower, axis=0)
    at = np.count_nonzero(values == lower, axis=0)
    return (lower.astype(np.float32) - 0.5 + (count / 2 - below) / at).astype(np.float32)


def background_model(views: Sequence[np.ndarray], metric: ColourMetric) -> BackgroundModel:
    """The empty scene from one or more views; the noise from two or more."""
    if not views:
        raise SegmentationError("no views to capture the background from")
    if len({view.shape for view in views}) > 1:
        raise SegmentationError("the background views differ in size; capture them anew")
    stack = np.stack([colour_planes(view, metric) for view in views])
    if len(stack) == 1:
        return BackgroundModel(stack[0].astype(np.float32), None)
    planes = np.median(stack, axis=0).astype(np.float32)
    code, unsuppressed = _METRIC_CODE[metric], np.zeros((0, 0), np.uint8)  # no thresholds
    distances = np.stack(
        [
            difference.distance(view, planes, code, 0.0, difference.SHADOW_MIN_RATIO, unsuppressed)
            for view in stack
        ]
    )
    return BackgroundModel(planes, np.float32(1.4826) * grouped_median(distances))


class Segmenter:
    """Holds the captured background; the UI drives it frame by frame."""

    def __init__(self, config: SegmenterConfig = SegmenterConfig()) -> None:
        self._configure(config)
        self._model: BackgroundModel | None = None
        self._background: np.ndarray | None = None
        self._thresholds: np.ndarray | None = None

    @property
    def config(self) -> SegmenterConfig:
        """Changed only through set_threshold and a capture, which keep the kernel's
        settings in step with it."""
        return self._config

    def _configure(self, config: SegmenterConfig) -> None:
        self._config = config
        self._settings = _kernel_settings(config)

    @property
    def background(self) -> np.ndarray | None:
        """The current background planes (C, H, W) float32, drift included."""
        return self._background

    @property
    def thresholds(self) -> np.ndarray | None:
        """The per-pixel threshold map (H, W) uint8 in use, once a background is captured."""
        return self._thresholds

    def set_threshold(self, threshold: int) -> None:
        self._configure(replace(self.config, threshold=int(threshold)))
        if self._model is not None:
            self._thresholds = self._threshold_map(self._model)

    def capture_background(self, image: np.ndarray) -> None:
        """Take `image` (BGR, or grey for the luma metric) as the empty scene; drops drift."""
        self.use_background(background_model([image], self.config.metric))

    def capture_background_views(self, views: Sequence[np.ndarray]) -> None:
        """The empty scene from several views: their median, and a threshold from their noise."""
        self.use_background(background_model(views, self.config.metric))

    def use_background(self, model: BackgroundModel) -> None:
        """Adopt a captured model (built for this metric); drops drift."""
        count, height, width = model.planes.shape
        needed = 1 if self.config.metric is ColourMetric.LUMA else 3
        if count != needed:  # the compiled pipeline would read past the planes
            raise SegmentationError(
                f"a background of {count} plane(s) does not serve the"
                f" {self.config.metric.value} metric, which compares {needed}; capture it with"
                " this segmenter"
            )
        word = 16 if self.config.median is MedianFilter.EXACT_16 else 8
        if width % word or (self.config.multiresolution and height % difference.BLOCK):
            raise SegmentationError(
                f"frame size {width}x{height} does not fit: the median works on {word} pixels"
                " at a time and multiresolution on 8x8 blocks; use a CU-SeeMe frame size"
            )
        if model.scene_sigma is not None:
            self._configure(
                replace(self.config, threshold=self.config.threshold_for(model.scene_sigma))
            )
        self._model = model
        self._background = model.planes.copy()
        self._thresholds = self._threshold_map(model)

    def _threshold_map(self, model: BackgroundModel) -> np.ndarray:
        thresholds = np.full(model.planes.shape[1:], self.config.threshold, np.uint8)
        if self.config.per_pixel_noise and model.spread is not None:
            own = np.clip(np.ceil(self.config.noise_k * model.spread), 0, 255).astype(np.uint8)
            np.maximum(thresholds, own, out=thresholds)
        return thresholds

    def segment(self, image: np.ndarray) -> np.ndarray:
        """Foreground mask (H, W) uint8, 1 = foreground, for a frame like the background."""
        if self._background is None or self._thresholds is None:
            raise SegmentationError("no background yet: capture the empty scene first")
        frame = _checked_frame(image, self._config.metric)
        if image.shape[:2] != self._background.shape[1:]:
            (height, width), (height_b, width_b) = image.shape[:2], self._background.shape[1:]
            raise SegmentationError(
                f"frame size {width}x{height} differs from the background's {width_b}x{height_b};"
                " recapture the background after resizing"
            )
        return _segment_frame(frame, self._background, self._thresholds, *self._settings)


def threshold_from_noise(
    background: np.ndarray, sample: np.ndarray, config: SegmenterConfig = SegmenterConfig()
) -> int:
    """A visibility threshold from two grey views of the scene, by the config's noise rule.

    The noise of their difference (what a frame shows against a one-view background) is
    estimated robustly (1.4826 x median absolute deviation, so a few foreground pixels barely
    move it; a large figure inflates it); the floor stays above quantisation and
    compression error.
    """
    diff = sample.astype(np.float32) - background.astype(np.float32)
    return config.threshold_for(1.4826 * float(np.median(np.abs(diff - np.median(diff)))))
