"""Background differencing kernels: distance images, thresholds, coarse-to-fine, drift.

Backgrounds are float32 planes (H, W, C) so a slow running average can update them; frames
are uint8 planes of the same shape in the same colour space (C = 1 for luma, 3 for YUV).
Distance images are uint8, saturating at 255, on the same scale as 8-bit luma so one
threshold (the UI's visibility control) serves every metric. Thresholds are per-pixel uint8
maps (H, W): a constant map is the paper's single threshold, a varying one a per-pixel
noise model.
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


# The per-pixel kernels index flat views of contiguous planes, stay in float32 with fastmath
# and select rather than branch, so LLVM vectorises them: (y, x, c) indexing, float64
# constants or branches made them 3-8x slower.
@njit(cache=True, nogil=True, fastmath=True)
def _saturate(value: np.float32) -> np.uint8:
    return np.uint8(min(value + np.float32(0.5), np.float32(255.0)))


@njit(cache=True, nogil=True, fastmath=True)
def luma_distance(frame: np.ndarray, background: np.ndarray) -> np.ndarray:
    """|Y - Yb| per pixel; frame (H, W, 1) uint8, background (H, W, 1) float32."""
    height, width = frame.shape[:2]
    f, b = frame.reshape(-1), background.reshape(-1)
    out = np.empty(height * width, np.uint8)
    for i in range(height * width):
        out[i] = _saturate(abs(np.float32(f[i]) - b[i]))
    return out.reshape(height, width)


@njit(cache=True, nogil=True, fastmath=True)
def _uv(f: np.ndarray, b: np.ndarray, i: int) -> np.float32:
    """max(|dY|, |(dU, dV)|) of pixel i of flat YUV planes."""
    d_luma = abs(np.float32(f[3 * i]) - b[3 * i])
    d_u = np.float32(f[3 * i + 1]) - b[3 * i + 1]
    d_v = np.float32(f[3 * i + 2]) - b[3 * i + 2]
    return max(d_luma, np.sqrt(d_u * d_u + d_v * d_v))


@njit(cache=True, nogil=True, fastmath=True)
def _centred(f: np.ndarray, b: np.ndarray, i: int) -> tuple[np.float32, ...]:
    """Pixel i of flat YUV frame and background planes as (Y, U - 128, V - 128) each: the
    vectors that dimming scales."""
    offset = np.float32(128.0)
    return (
        np.float32(f[3 * i]), np.float32(f[3 * i + 1]) - offset, np.float32(f[3 * i + 2]) - offset,
        b[3 * i], b[3 * i + 1] - offset, b[3 * i + 2] - offset,
    )  # fmt: skip


@njit(cache=True, nogil=True, fastmath=True)
def _dimming(f: np.ndarray, b: np.ndarray, i: int) -> tuple[np.float32, np.float32]:
    """Pixel i of flat YUV planes (U and V offset by 128) as the background dimmed: the
    factor a that brings the background closest to the frame, and the distance left.

    Dimming a colour c by a factor a scales (Y, U - 128, V - 128) by a, so the projection
    of the frame on the background vector gives a, and what remains is a colour change.
    """
    fy, fu, fv, by, bu, bv = _centred(f, b, i)
    a = (fy * by + fu * bu + fv * bv) / max(by * by + bu * bu + bv * bv, np.float32(1.0))
    ey, eu, ev = fy - a * by, fu - a * bu, fv - a * bv
    return a, np.sqrt(ey * ey + eu * eu + ev * ev)


@njit(cache=True, nogil=True, fastmath=True)
def _in_shadow_band(dimming: np.float32) -> bool:
    return (dimming >= np.float32(SHADOW_MIN_RATIO)) & (dimming < np.float32(1.0))


@njit(cache=True, nogil=True, fastmath=True)
def uv_distance(frame: np.ndarray, background: np.ndarray) -> np.ndarray:
    """max(|dY|, |(dU, dV)|) per pixel over YUV planes.

    Chroma alone would miss a grey figure in front of a grey wall, so it adds evidence to
    the luma difference rather than replacing it.
    """
    height, width = frame.shape[:2]
    f, b = frame.reshape(-1), background.reshape(-1)
    out = np.empty(height * width, np.uint8)
    for i in range(height * width):
        out[i] = _saturate(_uv(f, b, i))
    return out.reshape(height, width)


@njit(cache=True, nogil=True, fastmath=True)
def _is_shadow(f: np.ndarray, b: np.ndarray, i: int, tolerance: np.float32) -> bool:
    """Is pixel i the background dimmed by a factor in [SHADOW_MIN_RATIO, 1), to within
    `tolerance` levels of colour distortion? Multiplied out (no division, no root): with
    p = f.b and n = |b|^2 the factor is p / n and the distortion^2 is |f|^2 - p^2 / n."""
    fy, fu, fv, by, bu, bv = _centred(f, b, i)
    p = fy * by + fu * bu + fv * bv
    n = by * by + bu * bu + bv * bv
    distortion_n = (fy * fy + fu * fu + fv * fv) * n - p * p
    in_band = (p >= np.float32(SHADOW_MIN_RATIO) * n) & (p < n)
    return in_band & (distortion_n <= tolerance * tolerance * n)


@njit(cache=True, nogil=True, fastmath=True)
def uv_shadowless_distance(
    frame: np.ndarray, background: np.ndarray, tolerance: float
) -> np.ndarray:
    """UV distance, but 0 where the frame is the background dimmed by a factor in
    [SHADOW_MIN_RATIO, 1) to within `tolerance` levels of colour distortion: a shadow.

    It is the kind of shadow test OpenCV's MOG2 makes. A figure darker than the background
    is still seen where its colour differs by more than the tolerance; where it does not
    (dark grey clothes on grey pavement) it is lost, so the tolerance stays a few levels.
    """
    height, width = frame.shape[:2]
    f, b = frame.reshape(-1), background.reshape(-1)
    out = np.empty(height * width, np.uint8)
    limit = np.float32(tolerance)
    for i in range(height * width):
        lit = np.float32(~_is_shadow(f, b, i, limit))
        out[i] = _saturate(_uv(f, b, i) * lit)
    return out.reshape(height, width)


@njit(cache=True, nogil=True, fastmath=True)
def normalised_chroma_distance(frame: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Shading-tolerant distance over YUV planes (U, V offset by 128).

    Darkening a colour by a factor a scales Y, U - 128 and V - 128 alike, so (U/Y, V/Y) stays
    put under shadows. A pixel darker than the background by a factor in [SHADOW_MIN_RATIO, 1)
    may be shadow: only its normalised chroma counts. Any other pixel counts its luma
    difference too, so grey-on-grey figures and highlights are still seen.
    """
    height, width = frame.shape[:2]
    f, b = frame.reshape(-1), background.reshape(-1)
    out = np.empty(height * width, np.uint8)
    offset, low = np.float32(128.0), np.float32(SHADOW_MIN_RATIO)
    floor, scale = np.float32(NORMALISED_CHROMA_MIN_LUMA), np.float32(NORMALISED_CHROMA_SCALE)
    for i in range(height * width):
        luma, luma_b = np.float32(f[3 * i]), b[3 * i]
        inverse, inverse_b = (
            np.float32(1.0) / max(luma, floor),
            np.float32(1.0) / max(luma_b, floor),
        )
        d_u = (np.float32(f[3 * i + 1]) - offset) * inverse - (b[3 * i + 1] - offset) * inverse_b
        d_v = (np.float32(f[3 * i + 2]) - offset) * inverse - (b[3 * i + 2] - offset) * inverse_b
        chroma = scale * np.sqrt(d_u * d_u + d_v * d_v)
        shading = low * luma_b <= luma and luma < luma_b
        d_luma = np.float32(0.0) if shading else abs(luma - luma_b)
        out[i] = _saturate(max(d_luma, chroma))
    return out.reshape(height, width)


@njit(cache=True, nogil=True, fastmath=True)
def shadow_tolerant_distance(frame: np.ndarray, background: np.ndarray) -> np.ndarray:
    """UV distance, except where the frame is the background dimmed by a factor in
    [SHADOW_MIN_RATIO, 1): then the colour distortion left after the best dimming, in
    levels, so a shadow counts by its colour change, not by how much darker it is. Unlike
    normalised chroma nothing is divided by luma, so dark pixels' noise is not amplified.
    """
    height, width = frame.shape[:2]
    f, b = frame.reshape(-1), background.reshape(-1)
    out = np.empty(height * width, np.uint8)
    for i in range(height * width):
        dimming, distortion = _dimming(f, b, i)
        out[i] = _saturate(distortion if _in_shadow_band(dimming) else _uv(f, b, i))
    return out.reshape(height, width)


@njit(cache=True, nogil=True)
def _packed_byte(distance: np.ndarray, y: int, b: int, thresholds: np.ndarray) -> int:
    """Byte b of row y: bit i is distance[y, 8 b + i] > thresholds[y, 8 b + i]."""
    byte = 0
    for i in range(8):
        if distance[y, 8 * b + i] > thresholds[y, 8 * b + i]:
            byte |= 1 << i
    return byte


def threshold_packed(distance: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """distance > thresholds, packed 8 pixels to a byte (bit i of byte b is pixel 8 b + i).

    numpy's packbits does it 6x faster than a per-bit loop."""
    return np.packbits(distance > thresholds, axis=1, bitorder="little")


@njit(cache=True, nogil=True)
def _coarse_foreground(distance: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Per 8x8 block: is the block's mean distance above its mean threshold?"""
    rows, cols = distance.shape[0] // BLOCK, distance.shape[1] // BLOCK
    coarse = np.zeros((rows, cols), np.bool_)
    for by in range(rows):
        for bx in range(cols):
            total = 0
            for y in range(by * BLOCK, by * BLOCK + BLOCK):
                for x in range(bx * BLOCK, bx * BLOCK + BLOCK):
                    total += np.int32(distance[y, x]) - np.int32(thresholds[y, x])
            coarse[by, bx] = total > 0
    return coarse


@njit(cache=True, nogil=True)
def multiresolution_threshold_packed(distance: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Coarse-to-fine thresholding: decide whole 8x8 blocks first, refine only boundaries.

    A block is all foreground when it and its 8 neighbours are coarse foreground, all
    background when none of them is, and thresholded pixel by pixel otherwise. Neighbours
    outside the frame count as background, so blocks on the frame's edge are never filled
    blindly. This drops
    speckle far from the figure and fills pinholes deep inside it.
    Height and width must be multiples of 8.
    """
    coarse = _coarse_foreground(distance, thresholds)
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
                    out[y, bx] = _packed_byte(distance, y, bx, thresholds)
    return out


@njit(cache=True, nogil=True, fastmath=True)
def _drift_weight(
    mask: np.uint8, luma: np.float32, luma_b: np.float32, rate: np.float32, limit: np.float32
) -> np.float32:
    """rate for a pixel the mask calls background and near the background's luma, else 0."""
    return np.float32(rate) * np.float32((mask == 0) & (abs(luma - luma_b) <= limit))


@njit(cache=True, nogil=True, fastmath=True)
def _drift(b: np.ndarray, f: np.ndarray, m: np.ndarray, rate: float, limit: float) -> np.ndarray:
    """The drift on flat planes of 1 (luma) or 3 (YUV) channels, into a new array."""
    out = np.empty_like(b)
    if b.size == m.size:
        for i in range(m.size):
            luma = np.float32(f[i])
            out[i] = b[i] + _drift_weight(m[i], luma, b[i], rate, limit) * (luma - b[i])
        return out
    for i in range(m.size):
        step = _drift_weight(m[i], np.float32(f[3 * i]), b[3 * i], rate, limit)
        for c in (3 * i, 3 * i + 1, 3 * i + 2):  # a fixed count: LLVM unrolls and vectorises
            out[c] = b[c] + step * (np.float32(f[c]) - b[c])
    return out


def drift_background(
    background: np.ndarray, frame: np.ndarray, mask: np.ndarray, rate: float, luma_limit: float
) -> np.ndarray:
    """The running average of background pixels: those the mask calls background and
    whose luma (plane 0) is within luma_limit of the background's. Returns a new array.

    The luma condition keeps shading-tolerant metrics from learning shadows into the
    background; slow drift never moves a pixel that far in one frame. A loop per plane
    count, writing a fresh array, lets LLVM vectorise (in place with a channel loop it was
    5x slower).
    """
    flat = _drift(
        background.reshape(-1),
        frame.reshape(-1),
        mask.reshape(-1),
        np.float32(rate),
        np.float32(luma_limit),
    )
    return flat.reshape(background.shape)
