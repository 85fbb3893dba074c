"""Binary 3x3 median filters on bit-packed masks, after the paper's "Foreground Segmentation".

Masks are packed 8 pixels to a byte along rows, least significant bit first: bit i of byte b
in a row is pixel x = 8 b + i. Widths must be multiples of 8, as both CU-SeeMe frame sizes are.

The median of a binary 3x3 window is 1 exactly when at least 5 of its 9 pixels are 1. The
exact filter counts them the way the paper does, with lookup tables over 8 or 16 pixels at a
time: a row's 10-bit (or 18-bit) window, the pixels and one neighbour each side, indexes a
table whose entry holds their horizontal 3-pixel counts as 4-bit fields. Adding the entries
of three rows gives the window counts (at most 9, so fields never carry), and adding 3 to
each field sets its top bit exactly when the count reaches 5. The 16-pixel table halves the
lookups but is 2 MB, which the paper already warns costs cache.

The exact filter also takes two counts instead of the median's one (an option, the median by
default): a foreground pixel stays when its window holds at least `keep` ones, a background
pixel turns foreground when it holds at least `fill`. keep = fill = 5 is the median.

Borders replicate the edge pixels: a window reaching past the image reads the nearest edge
pixel instead.
"""

from __future__ import annotations

import functools

import numpy as np
from numba import njit


def pack_mask(mask: np.ndarray) -> np.ndarray:
    """A 0/1 (or bool) mask (H, W) -> packed rows (H, W // 8) uint8."""
    require_packable_width(mask.shape[1])
    return np.packbits(mask.astype(bool), axis=1, bitorder="little")


@njit(cache=True, nogil=True)
def _pixel_bytes(byte: np.uint8) -> np.uint64:
    """A packed byte's 8 pixels as the bytes of a word, 0 or 1 each (bit k to byte k): the
    nibbles, pairs and bits moved apart in three shifts."""
    word = np.uint64(byte)
    word = (word | (word << np.uint64(28))) & np.uint64(0x0000000F0000000F)
    word = (word | (word << np.uint64(14))) & np.uint64(0x0003000300030003)
    return (word | (word << np.uint64(7))) & np.uint64(0x0101010101010101)


@njit(cache=True, nogil=True)
def unpack_mask(packed: np.ndarray) -> np.ndarray:
    """C-contiguous packed rows (H, W // 8) -> 0/1 mask (H, W) uint8: np.unpackbits's
    result, without a call back into numpy from the compiled pipeline."""
    flat = packed.reshape(-1)
    out = np.empty(flat.size, np.uint64)
    for i in range(flat.size):
        out[i] = _pixel_bytes(flat[i])
    return out.view(np.uint8).reshape(packed.shape[0], 8 * packed.shape[1])


def require_packable_width(width: int, pixels: int = 8) -> None:
    if width % pixels:
        raise ValueError(f"mask width {width} is not a multiple of {pixels}; pad or crop the frame")


def require_window_counts(keep: int, fill: int) -> None:
    if not LEAST_COUNT <= keep <= MEDIAN_COUNT <= fill <= MOST_COUNT:
        raise ValueError(
            f"median window counts keep={keep}, fill={fill}: need {LEAST_COUNT} <= keep <="
            f" {MEDIAN_COUNT} <= fill <= {MOST_COUNT}"
        )


@functools.cache
def row_count_table(pixels: int) -> np.ndarray:
    """Entry w (a window of `pixels` + 2 bits, bit 0 = left neighbour) -> the `pixels`
    horizontal 3-counts, 4 bits each. 8 pixels: 1,024 entries (8 KB); 16: 262,144 (2 MB)."""
    windows = np.arange(1 << (pixels + 2), dtype=np.uint64)
    table = np.zeros(len(windows), np.uint64)
    for k in range(pixels):
        count = ((windows >> k) & 1) + ((windows >> (k + 1)) & 1) + ((windows >> (k + 2)) & 1)
        table |= count << (4 * k)
    return table


@njit(cache=True, nogil=True)
def _row_window(row: np.ndarray, b: int, bits: int) -> np.uint64:
    """The (bits + 2)-bit window around word b of a packed row, edges replicated."""
    one, top = np.uint64(1), np.uint64(bits - 1)
    current = np.uint64(row[b])
    left = (np.uint64(row[b - 1]) >> top) if b > 0 else (current & one)
    right = (np.uint64(row[b + 1]) & one) if b + 1 < row.shape[0] else (current >> top)
    return left | (current << one) | (right << np.uint64(bits + 1))


# The window counts the exact filter can take: a one's count gets fill - keep extra and
# every count 8 - fill, so a field reaches its top bit at `fill`, without underflow and
# without a carry into the next field (at most 9 + (fill - keep) + (8 - fill) = 17 - keep).
LEAST_COUNT, MOST_COUNT = 2, 8
MEDIAN_COUNT = 5


@functools.cache
def spread_table() -> np.ndarray:
    """Byte -> its 8 bits as 4-bit fields (bit k to bit 4 k), as the counts are laid out."""
    table = np.zeros(256, np.uint64)
    for k in range(8):
        table |= ((np.arange(256, dtype=np.uint64) >> np.uint64(k)) & np.uint64(1)) << np.uint64(
            4 * k
        )
    return table


@njit(cache=True, nogil=True)
def _top_bits_word(fields: np.uint64) -> np.uint64:
    """Up to sixteen 4-bit fields -> a word whose bit k is field k's top bit."""
    bits = (fields & np.uint64(0x8888888888888888)) >> np.uint64(3)
    bits = (bits | (bits >> np.uint64(3))) & np.uint64(0x0303030303030303)
    bits = (bits | (bits >> np.uint64(6))) & np.uint64(0x000F000F000F000F)
    bits = (bits | (bits >> np.uint64(12))) & np.uint64(0x000000FF000000FF)
    return (bits | (bits >> np.uint64(24))) & np.uint64(0xFFFF)


@njit(cache=True, nogil=True)
def _spread(word: np.uint64, spread: np.ndarray) -> np.uint64:
    """A word's (up to 16) pixels as 4-bit fields, 0 or 1 each."""
    low = spread[word & np.uint64(0xFF)]
    return low | (spread[word >> np.uint64(8)] << np.uint64(32))


@njit(cache=True, nogil=True)
def _median_words(
    words: np.ndarray, table: np.ndarray, bits: int, keep: int, fill: int, spread: np.ndarray
) -> np.ndarray:
    """Each pixel from its window count: a one stays at >= keep ones, a zero turns at >= fill.
    A one's count gets fill - keep added, so one test at `fill` decides both."""
    height, count = words.shape
    out = np.empty_like(words)
    ones = np.uint64(0x1111111111111111)
    offsets, bonus = np.uint64(8 - fill) * ones, np.uint64(fill - keep)
    for y in range(height):
        above = words[max(y - 1, 0)]
        below = words[min(y + 1, height - 1)]
        for b in range(count):
            counts = (
                table[_row_window(above, b, bits)]
                + table[_row_window(words[y], b, bits)]
                + table[_row_window(below, b, bits)]
                + offsets
            )
            if keep != fill:
                counts += bonus * _spread(np.uint64(words[y, b]), spread)
            out[y, b] = _top_bits_word(counts)
    return out


@njit(cache=True, nogil=True)
def _exact_median(
    packed: np.ndarray, table: np.ndarray, pixels: int, keep: int, fill: int, spread: np.ndarray
) -> np.ndarray:
    """The exact filter on a C-contiguous packed mask, with `table` = row_count_table(pixels)."""
    if pixels == 8:
        return _median_words(packed, table, 8, keep, fill, spread)
    height, row_bytes = packed.shape
    words = packed.reshape(-1).view(np.uint16).reshape(height, row_bytes // 2)  # little-endian
    out = _median_words(words, table, 16, keep, fill, spread)
    return out.reshape(-1).view(np.uint8).reshape(height, row_bytes)


def median3x3_packed(
    packed: np.ndarray,
    pixels_per_lookup: int = 8,
    keep: int = MEDIAN_COUNT,
    fill: int = MEDIAN_COUNT,
) -> np.ndarray:
    """Exact binary 3x3 median of a packed mask, counting with a lookup table over 8 or 16
    pixels at a time (16 needs a width that is a multiple of 16, as both frame sizes are).

    With keep < 5 or fill > 5 (LEAST_COUNT <= keep <= 5 <= fill <= MOST_COUNT) a foreground
    pixel needs only `keep` ones in its window to stay and a background one `fill` to turn.
    """
    require_window_counts(keep, fill)
    if pixels_per_lookup not in (8, 16):
        raise ValueError(f"lookup tables cover 8 or 16 pixels, not {pixels_per_lookup}")
    require_packable_width(8 * packed.shape[1], pixels_per_lookup)
    return _exact_median(
        np.ascontiguousarray(packed),
        row_count_table(pixels_per_lookup),
        pixels_per_lookup,
        keep,
        fill,
        spread_table(),
    )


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


# The filters as codes for the compiled pipeline: an exact one is its table's pixel count.
UNFILTERED, SEPARABLE = 0, 1


@njit(cache=True, nogil=True)
def filtered(
    packed: np.ndarray, kind: int, keep: int, fill: int, table: np.ndarray, spread: np.ndarray
) -> np.ndarray:
    """A C-contiguous packed mask through filter `kind`: UNFILTERED, SEPARABLE, or 8 or 16
    for the exact one over `table` = row_count_table(kind), window counts checked already."""
    if kind == UNFILTERED:
        return packed
    if kind == SEPARABLE:
        return separable_median_packed(packed)
    return _exact_median(packed, table, kind, keep, fill, spread)
