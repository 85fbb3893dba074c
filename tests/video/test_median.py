"""The LUT median against a direct 3x3 count, and the separable approximation's honest limits.

Border rule under test: windows reaching past the image read the nearest edge pixel.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from client.video.median import (
    LEAST_COUNT,
    MEDIAN_COUNT,
    MOST_COUNT,
    median3x3_packed,
    pack_mask,
    separable_median_packed,
    unpack_mask,
)


def window_counts(mask: np.ndarray) -> np.ndarray:
    """Ones in each pixel's 3x3 window, edges replicated."""
    padded = np.pad(mask.astype(np.int32), 1, mode="edge")
    height, width = mask.shape
    return sum(padded[dy : dy + height, dx : dx + width] for dy in range(3) for dx in range(3))


def reference_median(mask: np.ndarray) -> np.ndarray:
    return (window_counts(mask) >= 5).astype(np.uint8)


def reference_keep_fill(mask: np.ndarray, keep: int, fill: int) -> np.ndarray:
    """A one stays with >= keep ones in its window, a zero turns with >= fill."""
    counts = window_counts(mask)
    return np.where(mask == 1, counts >= keep, counts >= fill).astype(np.uint8)


def separable(mask: np.ndarray) -> np.ndarray:
    return unpack_mask(separable_median_packed(pack_mask(mask)))


def lut_median(mask: np.ndarray, pixels: int = 8) -> np.ndarray:
    return unpack_mask(median3x3_packed(pack_mask(mask), pixels))


def masks_of_width(multiple: int) -> st.SearchStrategy[np.ndarray]:
    return st.tuples(st.integers(1, 24), st.integers(1, 48 // multiple)).flatmap(
        lambda shape: arrays(np.uint8, (shape[0], multiple * shape[1]), elements=st.integers(0, 1))
    )


masks = masks_of_width(8)


@settings(max_examples=300, deadline=None)
@given(masks)
def test_lut_median_equals_direct_count(mask: np.ndarray) -> None:
    assert np.array_equal(lut_median(mask), reference_median(mask))


@settings(max_examples=300, deadline=None)
@given(masks_of_width(16))
def test_16_pixel_lut_median_equals_direct_count(mask: np.ndarray) -> None:
    assert np.array_equal(lut_median(mask, 16), reference_median(mask))


@settings(max_examples=400, deadline=None)
@given(
    masks_of_width(16),
    st.integers(LEAST_COUNT, MEDIAN_COUNT),
    st.integers(MEDIAN_COUNT, MOST_COUNT),
    st.sampled_from([8, 16]),
)
def test_keep_and_fill_counts_equal_direct_count(
    mask: np.ndarray, keep: int, fill: int, pixels: int
) -> None:
    packed = pack_mask(mask)
    result = unpack_mask(median3x3_packed(packed, pixels, keep, fill))
    assert np.array_equal(result, reference_keep_fill(mask, keep, fill))


@settings(max_examples=100, deadline=None)
@given(
    st.integers(1, 24),
    st.integers(1, 6),
    st.floats(0.0, 1.0),
    st.integers(0, 2**32 - 1),
    st.integers(LEAST_COUNT, MEDIAN_COUNT),
    st.integers(MEDIAN_COUNT, MOST_COUNT),
)
def test_keep_and_fill_on_dense_and_sparse_masks(
    rows: int, row_bytes: int, p: float, seed: int, keep: int, fill: int
) -> None:
    # Dense masks reach the largest counts (9 ones plus the keep bonus), where a field
    # could carry into its neighbour.
    mask = (np.random.default_rng(seed).random((rows, 16 * row_bytes)) < p).astype(np.uint8)
    expected = reference_keep_fill(mask, keep, fill)
    for pixels in (8, 16):
        assert np.array_equal(
            unpack_mask(median3x3_packed(pack_mask(mask), pixels, keep, fill)), expected
        )


def test_a_lower_keep_spares_a_thin_line_and_still_drops_lone_pixels() -> None:
    mask = np.zeros((8, 16), np.uint8)
    mask[1:7, 3] = 1  # a 1-pixel wide limb: 2 or 3 ones in each window along it
    mask[4, 12] = 1  # speckle
    assert not lut_median(mask).any()
    kept = unpack_mask(median3x3_packed(pack_mask(mask), 16, keep=3))
    assert np.array_equal(kept[:, 3], np.r_[0, 0, 1, 1, 1, 1, 0, 0])  # the ends have 2
    assert kept[:, 4:].sum() == 0 and kept[:, :3].sum() == 0


def test_a_higher_fill_leaves_a_concave_corner_open() -> None:
    mask = np.ones((8, 16), np.uint8)
    mask[:4, :8] = 0  # an L: the inner corner pixel (3, 7) sees 5 ones
    assert lut_median(mask)[3, 7] == 1
    assert unpack_mask(median3x3_packed(pack_mask(mask), 16, fill=6))[3, 7] == 0


@pytest.mark.parametrize("keep, fill", [(1, 5), (6, 6), (5, 4), (5, 9), (3, 2)])
def test_window_counts_out_of_range_are_refused(keep: int, fill: int) -> None:
    with pytest.raises(ValueError, match=f"keep={keep}, fill={fill}"):
        median3x3_packed(pack_mask(np.zeros((4, 16), np.uint8)), 16, keep, fill)


def test_16_pixel_tables_need_widths_in_sixteens() -> None:
    with pytest.raises(ValueError, match="multiple of 16"):
        median3x3_packed(pack_mask(np.zeros((4, 24), np.uint8)), 16)
    with pytest.raises(ValueError, match="8 or 16"):
        median3x3_packed(pack_mask(np.zeros((4, 32), np.uint8)), 32)


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 24), st.integers(1, 6), st.floats(0.0, 1.0), st.integers(0, 2**32 - 1))
def test_lut_median_on_dense_and_sparse_masks(
    rows: int, row_bytes: int, p: float, seed: int
) -> None:
    mask = (np.random.default_rng(seed).random((rows, 16 * row_bytes)) < p).astype(np.uint8)
    assert np.array_equal(lut_median(mask), reference_median(mask))
    assert np.array_equal(lut_median(mask, 16), reference_median(mask))


@settings(max_examples=200, deadline=None)
@given(masks)
def test_separable_agrees_wherever_the_window_is_decisive(mask: np.ndarray) -> None:
    # With >= 7 ones at most one row triple can lose its majority, so both rows' majorities
    # and then the column majority stay 1; <= 2 ones is the mirror case. Disagreement can
    # only happen at counts 3..6.
    counts = window_counts(mask)
    decisive = (counts >= 7) | (counts <= 2)
    assert np.array_equal(separable(mask)[decisive], reference_median(mask)[decisive])


@settings(max_examples=100, deadline=None)
@given(masks, st.booleans())
def test_separable_is_exact_on_masks_varying_along_one_axis(mask: np.ndarray, rows: bool) -> None:
    # If every row is constant, a window holds each of its 3 rows 3 times: count >= 5 iff
    # at least 2 of the 3 rows are 1, which is exactly the column majority.
    one_axis = (
        np.repeat(mask[:, :1], mask.shape[1], axis=1) if rows else np.tile(mask[:1], (len(mask), 1))
    )
    assert np.array_equal(separable(one_axis), reference_median(one_axis))


@settings(max_examples=100, deadline=None)
@given(masks)
def test_both_filters_are_self_dual(mask: np.ndarray) -> None:
    inverse = 1 - mask
    assert np.array_equal(separable(inverse), 1 - separable(mask))
    assert np.array_equal(lut_median(inverse), 1 - lut_median(mask))


def test_separable_really_differs_from_the_median() -> None:
    # A plus sign: the centre window holds 5 ones (median 1), but only its middle row has a
    # majority, so the column majority of the row majorities is 0.
    plus = np.zeros((3, 8), np.uint8)
    plus[1, 0:3] = 1
    plus[0, 1] = plus[2, 1] = 1
    assert reference_median(plus)[1, 1] == 1
    assert separable(plus)[1, 1] == 0


def test_pack_rejects_width_not_multiple_of_8() -> None:
    with pytest.raises(ValueError, match="multiple of 8"):
        pack_mask(np.zeros((4, 12), np.uint8))
