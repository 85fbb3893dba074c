"""The segmenter on scenes whose truth is known by construction."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from client.video.capture import FrameSize, SyntheticScene
from client.video.difference import (
    SHADOW_FRAME_SHARE,
    SHADOW_MIN_RATIO,
    shadow_tolerant_distance,
    uv_distance,
    uv_shadowless_distance,
)
from client.video.segmentation import (
    ColourMetric,
    MedianFilter,
    SegmentationError,
    Segmenter,
    SegmenterConfig,
    background_model,
    grouped_median,
    threshold_from_noise,
)

# BT.601 luma weights (B, G, R), as cv2.COLOR_BGR2GRAY uses.
LUMA_WEIGHTS = np.array([0.114, 0.587, 0.299])


def upper_tail(z: float) -> float:
    return 0.5 * math.erfc(z / math.sqrt(2))


def difference_sigma(noise_sigma: float) -> float:
    """Std of Y(frame) - Y(background): both carry channel noise, channel rounding and
    luma rounding, independently."""
    weights_sq = float(np.sum(LUMA_WEIGHTS**2))
    per_image = noise_sigma**2 * weights_sq + weights_sq / 12 + 1 / 12
    return math.sqrt(2 * per_image)


def expected_median_errors(truth: np.ndarray, wrong_vote: np.ndarray) -> np.ndarray:
    """P(3x3 median output != truth) per pixel, given independent per-pixel threshold errors.

    A pixel's output is wrong when at least 5 of its 9 window votes go to the other label.
    A window pixel votes for the other label if its label differs and its threshold was
    right, or its label agrees and its threshold was wrong. Edge replication makes one
    source pixel cast several votes, so the vote count is built source by source.
    """
    height, width = truth.shape
    ys, xs = np.mgrid[0:height, 0:width]
    distribution = np.zeros((height, width, 10))
    distribution[..., 0] = 1.0
    seen: list[tuple[np.ndarray, np.ndarray]] = []
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            sy, sx = np.clip(ys + dy, 0, height - 1), np.clip(xs + dx, 0, width - 1)
            repeats = np.zeros((height, width), np.int64)
            first = np.ones((height, width), bool)
            for oy, ox in seen:
                first &= ~((oy == sy) & (ox == sx))
            seen.append((sy, sx))
            for ey in (-1, 0, 1):
                for ex in (-1, 0, 1):
                    ry = np.clip(ys + ey, 0, height - 1)
                    rx = np.clip(xs + ex, 0, width - 1)
                    repeats += (ry == sy) & (rx == sx)
            same = truth[sy, sx] == truth
            p = np.where(same, wrong_vote[sy, sx], 1.0 - wrong_vote[sy, sx])
            for votes in np.unique(repeats[first]):
                where = first & (repeats == votes)
                shifted = np.zeros_like(distribution)
                shifted[..., votes:] = distribution[..., :-votes]
                mixed = distribution * (1 - p)[..., None] + shifted * p[..., None]
                distribution[where] = mixed[where]
    return distribution[..., 5:].sum(axis=-1)


def f_measure(tp: float, fp: float, fn: float) -> float:
    return 2 * tp / (2 * tp + fp + fn)


def test_synthetic_scene_recovers_its_mask_as_well_as_the_noise_allows() -> None:
    noise, threshold, frames = 12.0, 25, 12
    scene = SyntheticScene(seed=7, noise_sigma=noise)
    sigma_d = difference_sigma(noise)
    # d > t means |dY| >= t + 1 on integers; the continuous cut sits halfway.
    false_alarm = 2 * upper_tail((threshold + 0.5) / sigma_d)
    # Figure and background luma differ by at least MIN_LUMA_CONTRAST: a bound on misses.
    miss = upper_tail((SyntheticScene.MIN_LUMA_CONTRAST - threshold - 0.5) / sigma_d)
    segmenter = Segmenter(SegmenterConfig(threshold=threshold))
    segmenter.capture_background(scene.frame(-1).bgr)
    tp = fp = fn = 0
    expected_tp = expected_fp = expected_fn = 0.0
    for index in range(0, 6 * frames, 6):
        truth = scene.truth(index)
        mask = segmenter.segment(scene.frame(index).bgr)
        tp += int(np.sum(mask & truth))
        fp += int(np.sum(mask & (1 - truth)))
        fn += int(np.sum((1 - mask) & truth))
        wrong = expected_median_errors(truth, np.where(truth == 1, miss, false_alarm))
        expected_fn += float(np.sum(wrong * truth))
        expected_fp += float(np.sum(wrong * (1 - truth)))
        expected_tp += float(np.sum(truth)) - float(np.sum(wrong * truth))
    # Errors are sums of many nearly independent rare events: allow 4 sigma of Poisson spread.
    slack = 4 * math.sqrt(expected_fp + expected_fn)
    floor = f_measure(expected_tp - slack, expected_fp + slack, expected_fn + slack)
    assert false_alarm > 0.01  # the noise is real: thresholding alone makes visible speckle
    assert f_measure(tp, fp, fn) >= floor


@pytest.mark.parametrize("size", list(FrameSize))
@pytest.mark.parametrize(
    "filter_", [MedianFilter.EXACT, MedianFilter.EXACT_16, MedianFilter.SEPARABLE]
)
def test_noise_free_scene_gives_the_median_of_its_truth(
    size: FrameSize, filter_: MedianFilter
) -> None:
    # Without noise every figure pixel differs by >= 50 > threshold and every background
    # pixel by 0, so the mask is the filtered truth. OpenCV's medianBlur (which replicates
    # edges) is the independent reference; the separable filter must match it wherever the
    # 3x3 window is decisive.
    scene = SyntheticScene(seed=11, size=size)
    segmenter = Segmenter(SegmenterConfig(threshold=25, median=filter_))
    segmenter.capture_background(scene.frame(-1).bgr)
    truth = scene.truth(20)
    mask = segmenter.segment(scene.frame(20).bgr)
    reference = cv2.medianBlur(truth * 255, 3) // 255
    if filter_ is not MedianFilter.SEPARABLE:
        assert np.array_equal(mask, reference)
    else:
        counts = cv2.boxFilter(
            truth, cv2.CV_32S, (3, 3), normalize=False, borderType=cv2.BORDER_REPLICATE
        )
        decisive = (counts >= 7) | (counts <= 2)
        assert np.array_equal(mask[decisive], reference[decisive])


def isoluminant_scene() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Grey (128) background and a magenta square of the same luma: BGR (200, 77, 200) has
    Y = 0.114*200 + 0.587*77 + 0.299*200 = 127.8, but U = 0.492 (B - Y) = 35 and
    V = 0.877 (R - Y) = 63."""
    background = np.full((32, 32, 3), 128, np.uint8)
    frame = background.copy()
    truth = np.zeros((32, 32), np.uint8)
    frame[8:24, 8:24] = (200, 77, 200)
    truth[8:24, 8:24] = 1
    return background, frame, truth


@pytest.mark.parametrize(
    ("metric", "detects"),
    [
        (ColourMetric.LUMA, False),
        (ColourMetric.UV, True),
        (ColourMetric.NORMALISED_CHROMA, True),
        (ColourMetric.SHADOW_TOLERANT, True),
    ],
)
def test_colour_metrics_see_an_isoluminant_figure(metric: ColourMetric, detects: bool) -> None:
    background, frame, truth = isoluminant_scene()
    segmenter = Segmenter(SegmenterConfig(metric=metric, median=MedianFilter.NONE))
    segmenter.capture_background(background)
    mask = segmenter.segment(frame)
    assert np.array_equal(mask, truth) if detects else not mask.any()


@pytest.mark.parametrize(
    ("factor", "metric", "detects"),
    [
        (0.7, ColourMetric.LUMA, True),
        (0.7, ColourMetric.NORMALISED_CHROMA, False),  # a shadow: chroma over luma unchanged
        (0.35, ColourMetric.NORMALISED_CHROMA, True),  # darker than any shadow band allows
        (0.7, ColourMetric.SHADOW_TOLERANT, False),
        (0.35, ColourMetric.SHADOW_TOLERANT, True),
    ],
)
def test_shading_tolerant_metrics_ignore_shadows_but_not_dark_figures(
    factor: float, metric: ColourMetric, detects: bool
) -> None:
    # Scaling BGR by a scales Y, U - 128 and V - 128 by a (YUV is linear with a 128 offset),
    # so U/Y and V/Y stay put; the luma drop is 30% (0.7) or 65% (0.35) of about 140 levels.
    background = np.empty((32, 32, 3), np.uint8)
    background[:] = (60, 120, 200)
    frame = background.copy()
    frame[8:24, 8:24] = np.rint(np.array((60, 120, 200)) * factor).astype(np.uint8)
    segmenter = Segmenter(SegmenterConfig(metric=metric, median=MedianFilter.NONE))
    segmenter.capture_background(background)
    mask = segmenter.segment(frame)
    assert mask[8:24, 8:24].all() if detects else not mask.any()


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 40), st.integers(0, 40), st.integers(24, 40), st.integers(24, 40))
def test_multiresolution_matches_pixel_thresholding_on_clean_large_figures(
    x0: int, y0: int, width: int, height: int
) -> None:
    # A figure at least 24 px across fills a block next to every block it touches, and a
    # partly covered block always has a neighbour outside the figure (or outside the frame),
    # so coarse-to-fine refines exactly the blocks the figure partly covers.
    background = np.full((80, 80), 100, np.uint8)
    frame = background.copy()
    frame[y0 : y0 + height, x0 : x0 + width] = 180
    masks = []
    for multiresolution in (False, True):
        config = SegmenterConfig(median=MedianFilter.NONE, multiresolution=multiresolution)
        segmenter = Segmenter(config)
        segmenter.capture_background(background)
        masks.append(segmenter.segment(frame))
    assert np.array_equal(masks[0], masks[1])
    assert np.array_equal(masks[1], (frame != background).astype(np.uint8))


def test_multiresolution_drops_far_speckle_and_fills_deep_pinholes() -> None:
    background = np.full((64, 64), 100, np.uint8)
    frame = background.copy()
    frame[16:48, 16:48] = 200  # a figure of 4x4 blocks
    frame[31, 31] = 100  # a pinhole in a block whose neighbours are all figure
    frame[2, 60] = 200  # a lone speck, far from the figure
    config = SegmenterConfig(median=MedianFilter.NONE, multiresolution=True)
    segmenter = Segmenter(config)
    segmenter.capture_background(background)
    mask = segmenter.segment(frame)
    assert mask[31, 31] == 1
    assert mask[2, 60] == 0
    assert mask[16:48, 16:48].all()


def ramp_frames(scene: SyntheticScene, steps: int, per_step: float) -> list[np.ndarray]:
    base = scene.background().astype(np.float32)
    return [np.clip(np.rint(base + k * per_step), 0, 255).astype(np.uint8) for k in range(steps)]


def test_drift_follows_a_slowly_brightening_background_and_capture_clears_it() -> None:
    # A ramp of r levels per frame leaves a running average of rate a lagging by r (1-a)/a
    # in steady state: 0.2 * 0.95 / 0.05 = 3.8 levels, well under the threshold of 24,
    # while the scene itself moves 0.2 * 299 = 60 levels.
    scene = SyntheticScene(seed=2)
    frames = ramp_frames(scene, steps=300, per_step=0.2)
    drifting = Segmenter(SegmenterConfig(threshold=24, drift_rate=0.05))
    frozen = Segmenter(SegmenterConfig(threshold=24))
    for segmenter in (drifting, frozen):
        segmenter.capture_background(frames[0])
        for frame in frames[:-1]:
            segmenter.segment(frame)
    assert drifting.segment(frames[-1]).mean() < 0.01
    assert frozen.segment(frames[-1]).mean() > 0.99
    lag = np.abs(drifting.background[0] - scene_luma(frames[-1]))
    assert lag.max() <= 0.2 * 0.95 / 0.05 + 1.5
    drifting.capture_background(frames[0])
    assert np.array_equal(drifting.background[0], scene_luma(frames[0]))


def scene_luma(bgr: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)


def test_median_keep_spares_a_thin_limb_the_median_wears_off() -> None:
    background = np.full((16, 16), 100, np.uint8)
    frame = background.copy()
    frame[4:12, 4:8] = 200  # a body
    frame[2:14, 10] = 200  # a limb one pixel wide, as a far figure's are at 160x120
    frame[14, 2] = 200  # speckle
    masks = {}
    for keep in (5, 3):
        segmenter = Segmenter(SegmenterConfig(median_keep=keep))
        segmenter.capture_background(background)
        masks[keep] = segmenter.segment(frame)
    truth = (frame == 200).astype(np.uint8)
    assert not masks[5][:, 9:].any()
    assert np.array_equal(masks[3][3:13, 10], truth[3:13, 10])  # its two end pixels see 2
    assert masks[3][14, 2] == 0
    # The median rounds the body's corners off (4 ones in their windows); keep 3 leaves them.
    assert np.array_equal(masks[3][:, 3:9], truth[:, 3:9])
    assert masks[5][:, 3:9].sum() == truth[:, 3:9].sum() - 4


def test_drift_leaves_background_under_the_figure_alone() -> None:
    background = np.full((16, 16), 100, np.uint8)
    frame = background.copy()
    frame[4:12, 4:12] = 200
    # No median: it would round the square's corners off and let them drift.
    segmenter = Segmenter(SegmenterConfig(median=MedianFilter.NONE, drift_rate=0.5))
    segmenter.capture_background(background)
    for _ in range(10):
        segmenter.segment(frame)
    assert np.all(segmenter.background[0, 4:12, 4:12] == 100)


def test_drift_does_not_learn_shadows_the_metric_tolerates() -> None:
    # A 0.7 shadow on luma ~140 drops it ~42 levels: background to normalised chroma, but
    # beyond the threshold (24) in luma, so drift must leave it out of the average.
    background = np.empty((16, 16, 3), np.uint8)
    background[:] = (60, 120, 200)
    shadowed = background.copy()
    shadowed[4:12, 4:12] = np.rint(np.array((60, 120, 200)) * 0.7).astype(np.uint8)
    config = SegmenterConfig(metric=ColourMetric.NORMALISED_CHROMA, drift_rate=0.5)
    segmenter = Segmenter(config)
    segmenter.capture_background(background)
    for _ in range(10):
        assert not segmenter.segment(shadowed).any()
    luma = cv2.cvtColor(background, cv2.COLOR_BGR2YUV)[..., 0]
    assert np.array_equal(segmenter.background[0], luma.astype(np.float32))


def yuv(bgr: np.ndarray) -> np.ndarray:
    """OpenCV's YUV, as the kernels' planes (3, H, W)."""
    return np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2YUV).transpose(2, 0, 1))


colours = st.tuples(st.integers(40, 255), st.integers(40, 255), st.integers(40, 255))


@settings(max_examples=200, deadline=None)
@given(colours, st.floats(0.55, 0.98))
def test_shadow_tolerant_distance_ignores_any_dimming_in_the_shadow_band(
    colour: tuple[int, int, int], factor: float
) -> None:
    # Dimming scales (Y, U - 128, V - 128) alike, so the dimmed background is the frame up to
    # rounding: half a level per BGR channel, then half a level per YUV plane, twice.
    background = np.full((1, 8, 3), colour, np.uint8)
    frame = np.rint(background * factor).astype(np.uint8)
    distance = shadow_tolerant_distance(yuv(frame), yuv(background).astype(np.float32))
    assert distance.max() <= 3


@settings(max_examples=200, deadline=None)
@given(colours, colours)
def test_shadow_tolerant_distance_counts_any_brightening_in_full(
    colour: tuple[int, int, int], other: tuple[int, int, int]
) -> None:
    # Outside the shadow band it is UV distance: at least the luma difference.
    background, frame = (np.full((1, 8, 3), c, np.uint8) for c in (colour, other))
    frame_yuv, background_yuv = yuv(frame), yuv(background).astype(np.float32)
    if frame_yuv[0, 0, 0] < background_yuv[0, 0, 0]:
        frame_yuv, background_yuv = background_yuv.astype(np.uint8), frame_yuv.astype(np.float32)
    distance = shadow_tolerant_distance(frame_yuv, background_yuv)
    luma_step = abs(float(frame_yuv[0, 0, 0]) - float(background_yuv[0, 0, 0]))
    assert distance.min() >= min(luma_step, 255) - 0.5


def shadow_reference(frame: np.ndarray, background: np.ndarray, tolerance: float, darkest: float):
    """The shadow test in float64, by its definition: the dimming factor a = f.b / |b|^2
    of (Y, U - 128, V - 128), then the distance |f - a b| left. Returns (is shadow, how
    close the pixel lies to a boundary of the test, in the test's own units)."""
    offset = np.array([0.0, 128.0, 128.0])[:, None, None]
    f = frame.astype(np.float64) - offset
    b = background.astype(np.float64) - offset
    a = np.sum(f * b, axis=0) / np.maximum(np.sum(b * b, axis=0), 1e-9)
    distortion = np.linalg.norm(f - a * b, axis=0)
    shadow = (a >= darkest) & (a < 1.0) & (distortion <= tolerance)
    margin = np.minimum.reduce(
        [abs(a - darkest) * 100, abs(a - 1.0) * 100, abs(distortion - tolerance)]
    )
    return shadow, margin


@settings(max_examples=400, deadline=None)
@given(
    colours, colours, st.one_of(st.none(), st.floats(0.2, 1.0)), st.floats(0.5, 8.0),
    st.floats(0.05, 0.95),
)  # fmt: skip
def test_uv_shadowless_distance_is_zero_on_shadows_and_uv_elsewhere(
    colour: tuple[int, int, int],
    other: tuple[int, int, int],
    dimming: float | None,
    tolerance: float,
    darkest: float,
) -> None:
    # The frame is another colour, or the background dimmed (a shadow's candidate) give or
    # take 4 levels a channel: random colours alone are almost never shadows.
    if dimming is not None:
        jitter = np.array(other) % 9 - 4
        other = tuple(np.clip(np.rint(np.array(colour) * dimming) + jitter, 0, 255))
    background, frame = (yuv(np.full((1, 8, 3), c, np.uint8)) for c in (colour, other))
    shadow, margin = shadow_reference(frame, background, tolerance, darkest)
    if margin.min() < 0.05:
        return  # float32 and float64 may round a pixel on the boundary either way
    # Thresholds of 0: when the pixels (all alike) are a shadow, all that changed is shadow.
    distance = uv_shadowless_distance(
        frame, background.astype(np.float32), tolerance, darkest, np.zeros((1, 8), np.uint8)
    )
    plain = uv_distance(frame, background.astype(np.float32))
    assert np.array_equal(distance, np.where(shadow, 0, plain))


@settings(max_examples=200, deadline=None)
@given(colours, st.floats(0.55, 0.98))
def test_uv_shadowless_distance_ignores_a_dimmed_background(
    colour: tuple[int, int, int], factor: float
) -> None:
    # The dimmed background is the frame up to rounding: at most 3 levels (see above).
    background = np.full((1, 8, 3), colour, np.uint8)
    frame = np.rint(background * factor).astype(np.uint8)
    distance = uv_shadowless_distance(
        yuv(frame), yuv(background).astype(np.float32), 3.5, SHADOW_MIN_RATIO,
        np.zeros((1, 8), np.uint8),
    )  # fmt: skip
    assert not distance.any()


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 64), st.integers(0, 64), st.integers(0, 64))
def test_shadows_are_suppressed_only_in_a_frame_with_enough_of_them(
    shadows: int, figure: int, unchanged: int
) -> None:
    """Below SHADOW_FRAME_SHARE of the pixels above their threshold, the shadow-like ones
    count as changed: in a scene without shadows they are figure (the synthetic sequences'
    only losses to suppression)."""
    assume(shadows + figure + unchanged > 0)
    pavement, coat = (110, 140, 120), (90, 30, 20)
    dimmed = tuple(np.rint(np.array(pavement) * 0.8).astype(int))
    row = [dimmed] * shadows + [coat] * figure + [pavement] * unchanged
    width = -len(row) % 8 + len(row)  # the kernels take whole 8-pixel words
    row += [pavement] * (width - len(row))
    background = yuv(np.full((1, width, 3), pavement, np.uint8)).astype(np.float32)
    frame = yuv(np.array([row], np.uint8))
    thresholds = np.full((1, width), 12, np.uint8)
    distance = uv_shadowless_distance(frame, background, 6.0, 0.7, thresholds)
    plain = uv_distance(frame, background)
    assert (plain[0, : shadows + figure] > 12).all()  # the shadows and the coat changed
    suppressed = shadows >= SHADOW_FRAME_SHARE * (shadows + figure)
    in_shadow = np.arange(width) < shadows
    assert np.array_equal(distance[0], np.where(in_shadow & suppressed, 0, plain[0]))


def test_shadow_suppression_drops_a_cast_shadow_but_keeps_a_dark_figure() -> None:
    # Grey-green pavement; a shadow (the pavement at 0.6) and a dark blue coat beside it.
    background = np.empty((32, 64, 3), np.uint8)
    background[:] = (110, 140, 120)
    frame = background.copy()
    frame[8:24, 8:24] = np.rint(np.array((110, 140, 120)) * 0.6).astype(np.uint8)
    frame[8:24, 40:56] = (90, 30, 20)
    masks = {}
    for tolerance in (0.0, 3.0):
        config = SegmenterConfig(
            metric=ColourMetric.UV, median=MedianFilter.NONE, shadow_tolerance=tolerance
        )
        segmenter = Segmenter(config)
        segmenter.capture_background(background)
        masks[tolerance] = segmenter.segment(frame)
    assert masks[0.0][8:24, 8:24].all()  # plain UV sees the shadow
    assert not masks[3.0][:, :32].any()  # suppression drops it
    assert masks[3.0][8:24, 40:56].all() and masks[3.0][:, 32:].sum() == 16 * 16


def test_a_higher_darkest_shadow_keeps_a_figure_that_is_the_ground_dimmed_deeply() -> None:
    # Grey pavement; a soft shadow (the pavement at 0.85) and a dark grey coat that is the
    # pavement at 0.6, which colour alone cannot tell from a deep shadow.
    background = np.full((32, 64, 3), 150, np.uint8)
    frame = background.copy()
    frame[8:24, 8:24] = round(150 * 0.85)
    frame[8:24, 40:56] = round(150 * 0.6)
    masks = {}
    for darkest in (SHADOW_MIN_RATIO, 0.7):
        config = SegmenterConfig(
            metric=ColourMetric.UV, median=MedianFilter.NONE, shadow_tolerance=3.0,
            darkest_shadow=darkest,
        )  # fmt: skip
        segmenter = Segmenter(config)
        segmenter.capture_background(background)
        masks[darkest] = segmenter.segment(frame)
    assert not masks[SHADOW_MIN_RATIO].any()  # both read as shadows down to 0.5
    assert not masks[0.7][:, :32].any()  # the soft shadow still goes
    assert masks[0.7][8:24, 40:56].all() and masks[0.7].sum() == 16 * 16


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(0, 40), min_size=1, max_size=60), st.integers(0, 200))
def test_grouped_median_lies_in_the_median_bin_and_moves_with_the_data(
    samples: list[int], shift: int
) -> None:
    values = np.array(samples, np.uint8).reshape(-1, 1, 1)
    lower = np.sort(values[:, 0, 0])[(len(samples) - 1) // 2]
    estimate = float(grouped_median(values)[0, 0])
    assert lower - 0.5 < estimate <= lower + 0.5
    shifted = float(grouped_median(values + np.uint8(shift))[0, 0])
    assert shifted == pytest.approx(estimate + shift, abs=1e-4)


def empty_views(scene: SyntheticScene, count: int) -> list[np.ndarray]:
    """Negative frame indices show the empty scene, each with its own noise draw."""
    return [scene.frame(-1 - i).bgr for i in range(count)]


def test_many_views_give_their_median_and_a_threshold_from_their_noise() -> None:
    noise, count = 6.0, 31
    scene = SyntheticScene(seed=4, noise_sigma=noise)
    config = SegmenterConfig(capture_views=count, noise_k=3.0, noise_floor=8)
    segmenter = Segmenter(config)
    segmenter.capture_background_views(empty_views(scene, count))
    sigma = difference_sigma(noise) / math.sqrt(2)  # one image's luma noise, rounding included
    # The median of n normal draws has standard error sqrt(pi / 2) sigma / sqrt(n).
    error = segmenter.background[0] - scene_luma(scene.clean_frame(-1))
    assert np.sqrt(np.mean(error**2)) <= 1.2 * math.sqrt(math.pi / 2 / count) * sigma
    # The threshold is k times the views' own spread about that median.
    assert abs(segmenter.config.threshold - 3 * sigma) <= 0.1 * 3 * sigma + 1
    assert np.all(segmenter.thresholds == segmenter.config.threshold)


def flickering_scene() -> tuple[slice, list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Views and frames of a scene whose left 24 columns carry strong extra noise (a
    flickering screen); the frames used are those whose figure stays clear of them.
    Returns the region, the views, the frames and their truths."""
    scene = SyntheticScene(seed=9, noise_sigma=2.0)
    flicker = slice(0, 24)
    rng = np.random.default_rng(9)

    def flickered(image: np.ndarray) -> np.ndarray:
        out = image.astype(np.float32)
        out[:, flicker] += rng.normal(0.0, 16.0, size=out[:, flicker].shape)
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)

    views = [flickered(view) for view in empty_views(scene, 30)]
    clear = [i for i in range(0, 90, 3) if not scene.truth(i)[:, flicker].any()][:10]
    assert len(clear) == 10
    frames = [flickered(scene.frame(index).bgr) for index in clear]
    return flicker, views, frames, [scene.truth(index) for index in clear]


@pytest.mark.parametrize("metric", [ColourMetric.LUMA, ColourMetric.UV])
def test_per_pixel_noise_silences_a_flickering_region_and_keeps_the_figure(
    metric: ColourMetric,
) -> None:
    flicker, views, frames, truths = flickering_scene()
    false_alarms, recalls = {}, {}
    for per_pixel in (False, True):
        config = SegmenterConfig(metric=metric, capture_views=30, per_pixel_noise=per_pixel)
        segmenter = Segmenter(config)
        segmenter.capture_background_views(views)
        masks = [segmenter.segment(frame) for frame in frames]
        false_alarms[per_pixel] = np.mean([mask[:, flicker].mean() for mask in masks])
        recalls[per_pixel] = np.sum([np.sum(m & t) for m, t in zip(masks, truths, strict=True)]) / (
            np.sum(truths)
        )
        quiet = segmenter.thresholds[:, 40:]
        # Only noisy pixels are raised: the quiet scene keeps the global threshold.
        assert np.median(quiet) == segmenter.config.threshold
    # Luma noise of 16 per channel (sigma about 11) against a threshold set by the quiet
    # scene (floor 8) fires often; k = 3 of the pixel's own sigma fires rarely.
    assert false_alarms[False] > 0.2
    assert false_alarms[True] < false_alarms[False] / 10
    # The figure differs by at least 50 levels in luma, far above either threshold.
    assert recalls[True] > 0.99 and recalls[False] > 0.99


def test_the_visibility_threshold_still_moves_a_per_pixel_map() -> None:
    flicker, views, _, _ = flickering_scene()
    segmenter = Segmenter(SegmenterConfig(capture_views=30, per_pixel_noise=True))
    segmenter.capture_background_views(views)
    raised = segmenter.thresholds.copy()
    segmenter.set_threshold(200)
    assert np.all(segmenter.thresholds >= 200)
    segmenter.set_threshold(0)
    own = segmenter.thresholds
    assert own[:, flicker].min() > 0 and np.array_equal(np.maximum(own, raised), raised)


def test_threshold_from_noise_tracks_the_noise() -> None:
    # Two noisy views of the empty scene differ by noise of difference_sigma: k = 3 puts
    # the threshold at about 3 times that.
    scene = SyntheticScene(seed=4, noise_sigma=10.0)
    first, second = (scene_luma(scene.frame(i).bgr) for i in (-1, -2))
    expected = 3 * difference_sigma(10.0)
    assert abs(threshold_from_noise(first, second) - expected) <= 0.1 * expected + 1


def test_set_threshold_changes_what_counts_as_foreground() -> None:
    background = np.full((8, 8), 100, np.uint8)
    frame = np.full((8, 8), 130, np.uint8)
    segmenter = Segmenter(SegmenterConfig(threshold=40))
    segmenter.capture_background(background)
    assert not segmenter.segment(frame).any()
    segmenter.set_threshold(20)
    assert segmenter.segment(frame).all()
    with pytest.raises(ValueError, match=r"outside 0\.\.255"):
        segmenter.set_threshold(300)


def test_misuse_gets_clear_errors() -> None:
    segmenter = Segmenter(SegmenterConfig(metric=ColourMetric.UV))
    with pytest.raises(SegmentationError, match="capture the empty scene first"):
        segmenter.segment(np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(SegmentationError, match="needs colour frames"):
        segmenter.capture_background(np.zeros((8, 8), np.uint8))
    segmenter.capture_background(np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(SegmentationError, match="recapture the background"):
        segmenter.segment(np.zeros((16, 8, 3), np.uint8))
    with pytest.raises(SegmentationError, match="uint8"):
        segmenter.segment(np.zeros((8, 8, 3), np.float32))
    with pytest.raises(SegmentationError, match=r"1 plane\(s\) does not serve the uv metric"):
        segmenter.use_background(background_model([np.zeros((8, 8), np.uint8)], ColourMetric.LUMA))
    with pytest.raises(SegmentationError, match="no views"):
        segmenter.capture_background_views([])
    with pytest.raises(SegmentationError, match="differ in size"):
        segmenter.capture_background_views(
            [np.zeros((8, 8, 3), np.uint8)] * 2 + [np.zeros((8, 16, 3), np.uint8)]
        )
    with pytest.raises(ValueError, match="capture_views 0"):
        SegmenterConfig(capture_views=0)
    with pytest.raises(ValueError, match="k must be > 0"):
        SegmenterConfig(noise_k=0.0)
    with pytest.raises(ValueError, match="works with the uv metric, not luma"):
        SegmenterConfig(shadow_tolerance=3.0)
    with pytest.raises(ValueError, match=r"shadow_tolerance -1\.0 is outside"):
        SegmenterConfig(metric=ColourMetric.UV, shadow_tolerance=-1.0)
    with pytest.raises(ValueError, match=r"darkest_shadow 1\.0 is outside \(0, 1\)"):
        SegmenterConfig(metric=ColourMetric.UV, shadow_tolerance=3.0, darkest_shadow=1.0)
    with pytest.raises(ValueError, match=r"darkest_shadow works with shadow suppression"):
        SegmenterConfig(metric=ColourMetric.UV, darkest_shadow=0.7)
    with pytest.raises(ValueError, match="keep=1, fill=5: need 2 <= keep"):
        SegmenterConfig(median_keep=1)
    with pytest.raises(ValueError, match="work with an exact median, not separable"):
        SegmenterConfig(median=MedianFilter.SEPARABLE, median_fill=7)
    with pytest.raises(SegmentationError, match="12x8 does not fit"):
        segmenter.capture_background(np.zeros((8, 12, 3), np.uint8))
    with pytest.raises(SegmentationError, match="16 pixels at a time"):
        Segmenter(SegmenterConfig(median=MedianFilter.EXACT_16)).capture_background(
            np.zeros((8, 24), np.uint8)
        )
    coarse = Segmenter(SegmenterConfig(multiresolution=True))
    with pytest.raises(SegmentationError, match="8x12 does not fit"):
        coarse.capture_background(np.zeros((12, 8), np.uint8))
