"""Segmenter.segment, one compiled call, against the public stage kernels called one by one.

The masks and the drifted background must be bit for bit those of the stages composed in
Python, on every configuration, over real video (OpenCV's vtest.avi at 160x120). The stages
are today's kernels, so this also fails when numba's cache holds a compiled pipeline older
than the kernels it calls (it checks only segmentation.py's own source).
"""

from __future__ import annotations

import itertools
from pathlib import Path

import cv2
import numpy as np
import pytest

from client.video import difference, median
from client.video.segmentation import (
    BackgroundModel,
    ColourMetric,
    MedianFilter,
    Segmenter,
    SegmenterConfig,
    background_model,
)

STALE = (
    "if client/video/difference.py or median.py changed since segmentation.py, numba's"
    " cache may hold an old compiled pipeline: run `make kernels`, which drops it"
)
VTEST = Path("/usr/share/doc/opencv-doc/examples/data/vtest.avi")
VIEWS, FIRST, STEP, FRAMES = 30, 60, 4, 24  # people walk through frames 60..152

DISTANCE = {
    ColourMetric.LUMA: difference.luma_distance,
    ColourMetric.UV: difference.uv_distance,
    ColourMetric.NORMALISED_CHROMA: difference.normalised_chroma_distance,
    ColourMetric.SHADOW_TOLERANT: difference.shadow_tolerant_distance,
}
# (metric, shadow tolerance, darkest shadow, grey frames): luma also takes grey frames as
# they come.
PLAIN = difference.SHADOW_MIN_RATIO
METRICS = [
    (ColourMetric.LUMA, 0.0, PLAIN, False),
    (ColourMetric.LUMA, 0.0, PLAIN, True),
    (ColourMetric.UV, 0.0, PLAIN, False),
    (ColourMetric.UV, 4.0, PLAIN, False),
    (ColourMetric.UV, 6.0, 0.7, False),
    (ColourMetric.NORMALISED_CHROMA, 0.0, PLAIN, False),
    (ColourMetric.SHADOW_TOLERANT, 0.0, PLAIN, False),
]
MEDIANS = [
    (kind, keep, fill)
    for kind in (MedianFilter.EXACT, MedianFilter.EXACT_16)
    for keep, fill in ((5, 5), (4, 7), (2, 8), (5, 6))
] + [(MedianFilter.SEPARABLE, 5, 5), (MedianFilter.NONE, 5, 5)]
CASES = [
    (
        SegmenterConfig(
            metric=metric, shadow_tolerance=tolerance, darkest_shadow=darkest,
            multiresolution=multiresolution,
            median=kind, median_keep=keep, median_fill=fill, drift_rate=drift,
            capture_views=VIEWS, noise_k=1.0, noise_floor=12, per_pixel_noise=True,
        ),
        grey,
    )
    for (metric, tolerance, darkest, grey), multiresolution, (kind, keep, fill), drift
    in itertools.product(METRICS, (False, True), MEDIANS, (0.0, 0.05))
]  # fmt: skip


def describe(config: SegmenterConfig, grey: bool) -> str:
    return (
        f"{config.metric.value}{'-grey' if grey else ''}-tol{config.shadow_tolerance:g}"
        f"-dark{config.darkest_shadow:g}"
        f"-{'multires' if config.multiresolution else 'pixels'}-{config.median.value}"
        f"{config.median_keep}{config.median_fill}-drift{config.drift_rate:g}"
    )


@pytest.fixture(scope="module")
def frames() -> list[np.ndarray]:
    if not VTEST.exists():
        pytest.skip(f"{VTEST} is missing: install opencv-doc (apt) for its sample video")
    capture = cv2.VideoCapture(str(VTEST))
    out = []
    while len(out) < FIRST + STEP * FRAMES:
        ok, frame = capture.read()
        assert ok, f"{VTEST} ended after {len(out)} frames"
        out.append(cv2.resize(frame, (160, 120), interpolation=cv2.INTER_AREA))
    return out


@pytest.fixture(scope="module")
def models(frames: list[np.ndarray]) -> dict[tuple[ColourMetric, bool], BackgroundModel]:
    """A 30-view model per metric and frame kind, shared by the configurations."""
    return {
        (metric, grey): background_model([as_input(view, grey) for view in frames[:VIEWS]], metric)
        for metric, _, _, grey in METRICS
    }


def as_input(frame: np.ndarray, grey: bool) -> np.ndarray:
    return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if grey else frame


def staged(
    config: SegmenterConfig, image: np.ndarray, background: np.ndarray, thresholds: np.ndarray
) -> np.ndarray:
    """One frame through the stages as separate calls, drifting `background` in place."""
    if config.metric is ColourMetric.LUMA:
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        planes = grey[None]
    else:
        planes = difference.yuv_planes(image)
    if config.shadow_tolerance > 0:
        distance = difference.uv_shadowless_distance(
            planes, background, config.shadow_tolerance, config.darkest_shadow, thresholds
        )
    else:
        distance = DISTANCE[config.metric](planes, background)
    if config.multiresolution:
        packed = difference.multiresolution_threshold_packed(distance, thresholds)
    else:
        packed = difference.threshold_packed(distance, thresholds)
        assert np.array_equal(packed, np.packbits(distance > thresholds, axis=1, bitorder="little"))
    if config.median is MedianFilter.SEPARABLE:
        packed = median.separable_median_packed(packed)
    elif config.median is not MedianFilter.NONE:
        pixels = 16 if config.median is MedianFilter.EXACT_16 else 8
        packed = median.median3x3_packed(packed, pixels, config.median_keep, config.median_fill)
    mask = median.unpack_mask(packed)
    assert np.array_equal(mask, np.unpackbits(packed, axis=1, bitorder="little"))
    if config.drift_rate > 0:
        difference.drift_background(background, planes, mask, config.drift_rate, config.threshold)
    return mask


@pytest.mark.parametrize(
    "config, grey", CASES, ids=[describe(config, grey) for config, grey in CASES]
)
def test_segment_is_the_stages_bit_for_bit(
    config: SegmenterConfig,
    grey: bool,
    frames: list[np.ndarray],
    models: dict[tuple[ColourMetric, bool], BackgroundModel],
) -> None:
    segmenter = Segmenter(config)
    segmenter.use_background(models[(config.metric, grey)])
    assert segmenter.background is not None and segmenter.thresholds is not None
    background, thresholds = segmenter.background.copy(), segmenter.thresholds
    config = segmenter.config  # with the threshold the views' noise set, the drift's limit
    foreground = 0
    for index in range(FIRST, FIRST + STEP * FRAMES, STEP):
        image = as_input(frames[index], grey)
        expected = staged(config, image, background, thresholds)
        mask = segmenter.segment(image)
        assert mask.dtype == np.uint8 and mask.shape == image.shape[:2]
        where = np.argwhere(mask != expected)
        assert not len(where), (
            f"frame {index}: {len(where)} pixels differ from {where[0]} ({STALE})"
        )
        assert np.array_equal(segmenter.background, background), f"frame {index}: drift ({STALE})"
        foreground += int(mask.sum())
    # The comparison saw figures, not empty masks (each frame's figures cover ~1-5 %).
    assert 0.002 < foreground / (FRAMES * mask.size) < 0.5
    if config.drift_rate > 0:
        assert not np.array_equal(background, models[(config.metric, grey)].planes)
