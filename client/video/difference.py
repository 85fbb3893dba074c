"""Background differencing kernels: distance images, thresholds, coarse-to-fine, drift.

Backgrounds are float32 planes (H, W, C) so a slow running average can update them; frames
are uint8 planes of the same shape in the same colour space (C = 1 for luma, 3 for YUV).
Distance images are uint8, saturating at 255, on the same scale as 8-bit luma so one
threshold (the UI's visibility control) serves every metric.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# Normalised chroma (U/Y, V/Y) is scaled so that at mid-grey (Y = 128) it equals UV distance.
NORMALISED_CHROMA_SCALE = 128.0
# Luma floor for normalised chroma: below it U/Y amplifies sensor noise without bound.
NORMALISED_CHROMA_MIN_LUMA = 16.0
# Darkest a shadow may make the background, as a luma ratio (MOG2's default shadow tau).
SHADOW_MIN_RATIO = 0.5
# The codec's square size; the coarse level of multiresolution differencing works on it.
BLOCK = 8


@njit(cache=True, nogil=True)
def _saturate(value: float) -> np.uint8:
    return np.uint8(min(value + 0.5, 255.0))


@njit(cache=True, nogil=True)
def luma_distance(frame: np.ndarray, background: np.ndarray) -> np.ndarray:
    """|Y - Yb| per pixel; frame (H, W, 1) uint8, background (H, W, 1) float32."""
    height, width = frame.shape[:2]
    out = np.empty((height, width), np.uint8)
    for y in range(height):
        for x in range(width):
            out[y, x] = _saturate(abs(np.float32(frame[y, x, 0]) - background[y, x, 0]))
    return out


@njit(cache=True, nogil=True)
def uv_distance(frame: np.ndarray, background: np.ndarray) -> np.ndarray:
    """max(|dY|, |(dU, dV)|) per pixel over YUV planes.

    Chroma alone would miss a grey figure in front of a grey wall, so it adds evidence to
    the luma difference rather than replacing it.
    """
    height, width = frame.shape[:2]
    out = np.empty((height, width), np.uint8)
    for y in range(height):
        for x in range(width):
            d_luma = abs(np.float32(frame[y, x, 0]) - background[y, x, 0])
            d_u = np.float32(frame[y, x, 1]) - background[y, x, 1]
            d_v = np.float32(frame[y, x, 2]) - background[y, x, 2]
            out[y, x] = _saturate(max(d_luma, np.sqrt(d_u * d_u + d_v * d_v)))
    return out


@njit(cache=True, nogil=True)
def normalised_chroma_distance(frame: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Shading-tolerant distance over YUV planes (U, V offset by 128).

    Darkening a colour by a factor a scales Y, U - 128 and V - 128 alike, so (U/Y, V/Y) stays
    put under shadows. A pixel darker than the background by a factor in [SHADOW_MIN_RATIO, 1)
    may be shadow: only its normalised chroma counts. Any other pixel counts its luma
    difference too, so grey-on-grey figures and highlights are still seen.
    """
    height, width = frame.shape[:2]
    out = np.empty((height, width), np.uint8)
    for y in range(height):
        for x in range(width):
            luma = np.float32(frame[y, x, 0])
            luma_b = background[y, x, 0]
            scale = max(luma, NORMALISED_CHROMA_MIN_LUMA)
            scale_b = max(luma_b, NORMALISED_CHROMA_MIN_LUMA)
            d_u = (np.float32(frame[y, x, 1]) - 128.0) / scale - (
                background[y, x, 1] - 128.0
            ) / scale_b
            d_v = (np.float32(frame[y, x, 2]) - 128.0) / scale - (
                background[y, x, 2] - 128.0
            ) / scale_b
            chroma = NORMALISED_CHROMA_SCALE * np.sqrt(d_u * d_u + d_v * d_v)
            shading = SHADOW_MIN_RATIO * luma_b <= luma < luma_b
            d_luma = 0.0 if shading else abs(luma - luma_b)
            out[y, x] = _saturate(max(d_luma, chroma))
    return out


@njit(cache=True, nogil=True)
def _packed_byte(distance: np.ndarray, y: int, b: int, threshold: int) -> int:
    """Byte b of row y: bit i is distance[y, 8 b + i] > threshold."""
    byte = 0
    for i in range(8):
        if distance[y, 8 * b + i] > threshold:
            byte |= 1 << i
    return byte


@njit(cache=True, nogil=True)
def threshold_packed(distance: np.ndarray, threshold: int) -> np.ndarray:
    """distance > threshold, packed 8 pixels to a byte (bit i of byte b is pixel 8 b + i)."""
    height, width = distance.shape
    out = np.zeros((height, width // 8), np.uint8)
    for y in range(height):
        for b in range(width // 8):
            out[y, b] = _packed_byte(distance, y, b, threshold)
    return out


@njit(cache=True, nogil=True)
def _coarse_foreground(distance: np.ndarray, threshold: int) -> np.ndarray:
    """Per 8x8 block: is the block's mean distance above the threshold?"""
    rows, cols = distance.shape[0] // BLOCK, distance.shape[1] // BLOCK
    coarse = np.zeros((rows, cols), np.bool_)
    for by in range(rows):
        for bx in range(cols):
            total = 0
            for y in range(by * BLOCK, by * BLOCK + BLOCK):
                for x in range(bx * BLOCK, bx * BLOCK + BLOCK):
                    total += distance[y, x]
            coarse[by, bx] = total > threshold * BLOCK * BLOCK
    return coarse


@njit(cache=True, nogil=True)
def multiresolution_threshold_packed(distance: np.ndarray, threshold: int) -> np.ndarray:
    """Coarse-to-fine thresholding: decide whole 8x8 blocks first, refine only boundaries.

    A block is all foreground when it and its 8 neighbours are coarse foreground, all
    background when none of them is, and thresholded pixel by pixel otherwise. Neighbours
    outside the frame count as background, so blocks on the frame's edge are never filled
    blindly. This drops
    speckle far from the figure and fills pinholes deep inside it.
    Height and width must be multiples of 8.
    """
    coarse = _coarse_foreground(distance, threshold)
    rows, cols = coarse.shape
    out = np.zeros((distance.shape[0], cols), np.uint8)
    for by in range(rows):
        for bx in range(cols):
            hits = 0
            for ny in range(max(by - 1, 0), min(by + 2, rows)):
                for nx in range(max(bx - 1, 0), min(bx + 2, cols)):
                    hits += coarse[ny, nx]
            for y in range(by * BLOCK, by * BLOCK + BLOCK):
                if hits == 9:
                    out[y, bx] = 0xFF
                elif hits > 0:
                    out[y, bx] = _packed_byte(distance, y, bx, threshold)
    return out


@njit(cache=True, nogil=True)
def drift_background(
    background: np.ndarray, frame: np.ndarray, mask: np.ndarray, rate: float, luma_limit: float
) -> None:
    """Running average, in place, of background pixels: those the mask calls background and
    whose luma (plane 0) is within luma_limit of the background's.

    The luma condition keeps shading-tolerant metrics from learning shadows into the
    background; slow drift never moves a pixel that far in one frame.
    """
    height, width, channels = background.shape
    for y in range(height):
        for x in range(width):
            if mask[y, x] == 0 and abs(frame[y, x, 0] - background[y, x, 0]) <= luma_limit:
                for c in range(channels):
                    background[y, x, c] += rate * (np.float32(frame[y, x, c]) - background[y, x, c])
