"""Binary 3x3 median filters on bit-packed masks, after the paper's "Foreground Segmentation".

Masks are packed 8 pixels to a byte along rows, least significant bit first: bit i of byte b
in a row is pixel x = 8 b + i. Widths must be multiples of 8, as both CU-SeeMe frame sizes are.

The median of a binary 3x3 window is 1 exactly when at least 5 of its 9 pixels are 1. The
exact filter counts them the way the paper does, with a lookup table over 8 pixels at a time:
a row's 10-bit window (8 pixels and one neighbour each side) indexes a table whose entry holds
the 8 horizontal 3-pixel counts as 4-bit fields. Adding the entries of three rows gives the 8
window counts (at most 9, so fields never carry), and adding 3 to each field sets its top bit
exactly when the count reaches 5.

Borders replicate the edge pixels: a window reaching past the image reads the nearest edge
pixel instead.
"""

from __future__ import annotations

import numpy as np
from numba import njit


def pack_mask(mask: np.ndarray) -> np.ndarray:
    """A 0/1 (or bool) mask (H, W) -> packed rows (H, W // 8) uint8."""
    require_packable_width(mask.shape[1])
    return np.packbits(mask.astype(bool), axis=1, bitorder="little")


def unpack_mask(packed: np.ndarray) -> np.ndarray:
    """Packed rows (H, W // 8) -> 0/1 mask (H, W) uint8."""
    return np.unpackbits(packed, axis=1, bitorder="little")


def require_packable_width(width: int) -> None:
    if width % 8:
        raise ValueError(f"mask width {width} is not a multiple of 8; pad or crop the frame")


def _row_count_table() -> np.ndarray:
    """Entry w (10-bit window, bit 0 = left neighbour) -> 8 horizontal 3-counts, 4 bits each."""
    windows = np.arange(1024, dtype=np.uint32)
    table = np.zeros(1024, np.uint32)
    for k in range(8):
        count = ((windows >> k) & 1) + ((windows >> (k + 1)) & 1) + ((windows >> (k + 2)) & 1)
        table |= count << (4 * k)
    return table


ROW_COUNT_TABLE = _row_count_table()


@njit(cache=True, nogil=True)
def _row_window(row: np.ndarray, b: int) -> int:
    """The 10-bit window around byte b of a packed row, edges replicated."""
    current = np.int64(row[b])
    left = (np.int64(row[b - 1]) >> 7) if b > 0 else (current & 1)
    right = (np.int64(row[b + 1]) & 1) if b + 1 < row.shape[0] else (current >> 7)
    return left | (current << 1) | (right << 9)


@njit(cache=True, nogil=True)
def _majority_byte(counts: int) -> np.uint8:
    """Eight 4-bit counts -> a byte whose bit k says count k >= 5."""
    bits = ((counts + 0x33333333) & 0x88888888) >> 3
    bits = (bits | (bits >> 3)) & 0x03030303
    bits = (bits | (bits >> 6)) & 0x000F000F
    return np.uint8((bits | (bits >> 12)) & 0xFF)


@njit(cache=True, nogil=True)
def median3x3_packed(packed: np.ndarray, table: np.ndarray = ROW_COUNT_TABLE) -> np.ndarray:
    """Exact binary 3x3 median of a packed mask, by counting with a lookup table."""
    height, row_bytes = packed.shape
    out = np.empty_like(packed)
    for y in range(height):
        above = packed[max(y - 1, 0)]
        below = packed[min(y + 1, height - 1)]
        for b in range(row_bytes):
            counts = (
                np.int64(table[_row_window(above, b)])
                + np.int64(table[_row_window(packed[y], b)])
                + np.int64(table[_row_window(below, b)])
            )
            out[y, b] = _majority_byte(counts)
    return out


@njit(cache=True, nogil=True)
def _majority3(a: int, b: int, c: int) -> int:
    return (a & b) | (a & c) | (b & c)


@njit(cache=True, nogil=True)
def separable_median_packed(packed: np.ndarray) -> np.ndarray:
    """The paper's approximation: a 1x3 median along rows, then a 3x1 median down columns.

    Each 1D binary median of 3 is a bitwise majority, so 8 pixels go at once.
    """
    height, row_bytes = packed.shape
    across = np.empty_like(packed)
    for y in range(height):
        row = packed[y]
        for b in range(row_bytes):
            current = np.int64(row[b])
            left_carry = (np.int64(row[b - 1]) >> 7) if b > 0 else (current & 1)
            right_carry = (np.int64(row[b + 1]) & 1) if b + 1 < row_bytes else (current >> 7)
            left = ((current << 1) | left_carry) & 0xFF
            right = (current >> 1) | (right_carry << 7)
            across[y, b] = _majority3(left, current, right)
    out = np.empty_like(packed)
    for y in range(height):
        above = across[max(y - 1, 0)]
        below = across[min(y + 1, height - 1)]
        for b in range(row_bytes):
            out[y, b] = _majority3(above[b], across[y, b], below[b])
    return out
