"""The differencing kernels against plain references: OpenCV's colour conversion, and the
multiresolution rule written out in numpy."""

from __future__ import annotations

import cv2
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from client.video.difference import BLOCK, multiresolution_threshold_packed, yuv_planes


def test_yuv_planes_are_opencvs_yuv_for_every_colour() -> None:
    codes = np.arange(1 << 24, dtype=np.uint32)
    every_colour = np.stack([codes >> 16, codes >> 8, codes], axis=-1).astype(np.uint8)
    image = every_colour.reshape(4096, 4096, 3)
    expected = cv2.cvtColor(image, cv2.COLOR_BGR2YUV).transpose(2, 0, 1)
    assert np.array_equal(yuv_planes(image), expected)


def multiresolution_reference(distance: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """The rule as its docstring states it: blocks whose mean distance beats their mean
    threshold are coarse foreground; a block with all 9 of its 3x3 block neighbourhood
    coarse (outside the frame counts as not) is filled, one with none is cleared, and the
    rest are thresholded pixel by pixel."""
    height, width = distance.shape
    rows, cols = height // BLOCK, width // BLOCK
    excess = distance.astype(np.int64) - thresholds
    coarse = excess.reshape(rows, BLOCK, cols, BLOCK).sum(axis=(1, 3)) > 0
    padded = np.pad(coarse, 1).astype(np.int64)
    hits = sum(padded[dy : dy + rows, dx : dx + cols] for dy in range(3) for dx in range(3))
    per_pixel = np.kron(hits, np.ones((BLOCK, BLOCK), np.int64))
    mask = np.where(per_pixel == 9, True, np.where(per_pixel == 0, False, distance > thresholds))
    return np.packbits(mask, axis=1, bitorder="little")


@st.composite
def distance_and_thresholds(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = draw(st.integers(1, 4)), draw(st.integers(1, 4))
    shape = (rows * BLOCK, cols * BLOCK)
    # Mostly low distances with a bright patch, so blocks of every kind occur; any byte
    # may still appear, for the bytewise compare and sums at their extremes.
    levels = st.one_of(st.integers(0, 40), st.integers(0, 255))
    distance = draw(arrays(np.uint8, shape, elements=levels))
    top, left = draw(st.integers(0, shape[0] - 1)), draw(st.integers(0, shape[1] - 1))
    distance[top : top + draw(st.integers(1, 24)), left : left + draw(st.integers(1, 24))] = draw(
        st.integers(0, 255)
    )
    if draw(st.booleans()):
        thresholds = draw(arrays(np.uint8, shape, elements=st.one_of(st.integers(8, 30), levels)))
    else:  # every block's mean within a level of its threshold's: the coarse test's edge
        thresholds = distance.copy()
        corners = distance[::BLOCK, ::BLOCK].astype(np.int64) + draw(st.integers(-1, 1))
        thresholds[::BLOCK, ::BLOCK] = np.clip(corners, 0, 255)
    return distance, thresholds


@settings(max_examples=400, deadline=None)
@given(distance_and_thresholds())
def test_multiresolution_follows_its_rule(images: tuple[np.ndarray, np.ndarray]) -> None:
    distance, thresholds = images
    expected = multiresolution_reference(distance, thresholds)
    assert np.array_equal(multiresolution_threshold_packed(distance, thresholds), expected)


def test_multiresolution_compares_every_pair_of_levels() -> None:
    # One block row, so no block has all 9 neighbours and none is filled; rows 1-7 far
    # above threshold make every block coarse foreground, so none is cleared. Every block
    # is refined pixel by pixel, and row 0 holds every (distance, threshold) pair of bytes.
    distance_levels, threshold_levels = np.meshgrid(np.arange(256), np.arange(256))
    distance = np.full((BLOCK, distance_levels.size), 255, np.uint8)
    thresholds = np.zeros_like(distance)
    distance[0], thresholds[0] = distance_levels.ravel(), threshold_levels.ravel()
    expected = np.packbits(distance > thresholds, axis=1, bitorder="little")
    assert np.array_equal(multiresolution_threshold_packed(distance, thresholds), expected)
