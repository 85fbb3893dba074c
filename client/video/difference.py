"""Background differencing kernels: colour planes, distance images, thresholds, coarse-to-fine,
drift.

Colour planes are stored planar, (C, H, W): C = 1 for luma, 3 for YUV. Each plane is read
contiguously, so LLVM vectorises the kernels without de-interleaving (interleaved (H, W, C)
ones ran 1.5-2x slower). Backgrounds are float32 planes so a slow running average can update
them; frames are uint8 planes of the same shape in the same colour space. Distance images
are uint8, saturating at 255, on the same scale as 8-bit luma so one threshold (the UI's
visibility control) serves every metric. Thresholds are per-pixel uint8 maps (H, W): a
constant map is the paper's single threshold, a varying one a per-pixel noise model.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# Normalised chroma (U/Y, V/Y) is scaled so that at mid-grey (Y = 128) it equals UV distance.
NORMALISED_CHROMA_SCALE = 128.0
# Luma floor for normalised chroma: below it U/Y amplifies sensor noise without bound.
NORMALISED_CHROMA_MIN_LUMA = 16.0
# Darkest a shadow may make the background, as a luma ratio (MOG2's default shadow tau):
# the shading-tolerant metrics' band, and the UV metric's shadow suppression's default.
SHADOW_MIN_RATIO = 0.5
# Shadow suppression is for frames with shadows. Where it would drop under this share of the
# pixels above their thresholds there are none to speak of, and what it drops is figure (dark
# clothes on a grey floor). On the segmentation benchmark's training sequences it would drop
# 0-1.6 % of them in the shadowless synthetic ones (5th to 95th percentile of frames) and
# 31-44 % in vtest's (benchmarks/RESULTS.md).
SHADOW_FRAME_SHARE = 0.1
# The codec's square size; the coarse level of multiresolution differencing works on it.
BLOCK = 8
# OpenCV's BGR-to-YUV in 14-bit fixed point (BT.601: Y's B, G, R weights, then U's and V's
# scale of B - Y and R - Y), so ours gives its planes bit for bit.
_YUV_ONE = 1 << 14
_Y_FROM_B, _Y_FROM_G, _Y_FROM_R = 1868, 9617, 4899
_U_FROM_B_MINUS_Y, _V_FROM_R_MINUS_Y = 8061, 14369


@njit(cache=True, nogil=True, fastmath=True)
def _descaled(fixed: np.float32) -> np.float32:
    """A 14-bit fixed-point value rounded to the nearest level, as OpenCV descales, and
    clamped to 0..255. The sums stay whole numbers below 2^24, where float32 is exact, and
    the scale is a power of two, so this is the integer arithmetic exactly; float32 runs
    twice as fast as int32 here."""
    level = np.floor((fixed + np.float32(_YUV_ONE // 2)) * np.float32(1.0 / _YUV_ONE))
    return min(max(level, np.float32(0.0)), np.float32(255.0))


@njit(cache=True, nogil=True, fastmath=True)
def yuv_planes(image: np.ndarray) -> np.ndarray:
    """A contiguous 8-bit BGR image (H, W, 3) as YUV planes (3, H, W) uint8: exactly
    cv2.COLOR_BGR2YUV's values, in the planar layout the kernels read."""
    height, width = image.shape[:2]
    count = height * width
    bgr = image.reshape(-1)
    out = np.empty(3 * count, np.uint8)
    mid = np.float32(128 * _YUV_ONE)
    for i in range(count):
        blue, green, red = (
            np.float32(bgr[3 * i]),
            np.float32(bgr[3 * i + 1]),
            np.float32(bgr[3 * i + 2]),
        )
        luma = _descaled(
            blue * np.float32(_Y_FROM_B)
            + green * np.float32(_Y_FROM_G)
            + red * np.float32(_Y_FROM_R)
        )
        out[i] = np.uint8(luma)
        out[count + i] = np.uint8(_descaled((blue - luma) * np.float32(_U_FROM_B_MINUS_Y) + mid))
        out[2 * count + i] = np.uint8(_descaled((red - luma) * np.float32(_V_FROM_R_MINUS_Y) + mid))
    return out.reshape(3, height, width)


# The per-pixel kernels index flat views of contiguous planes (pixel i of plane c at
# c * count + i), stay in float32 with fastmath and select rather than branch, so LLVM
# vectorises them: float64 constants or branches made them 3-8x slower.
@njit(cache=True, nogil=True, fastmath=True)
def _saturate(value: np.float32) -> np.uint8:
    return np.uint8(min(value + np.float32(0.5), np.float32(255.0)))


@njit(cache=True, nogil=True, fastmath=True)
def _yuv(planes: np.ndarray, i: int, count: int) -> tuple[np.float32, np.float32, np.float32]:
    """Pixel i of flat YUV planes of `count` pixels each, as float32 (Y, U, V)."""
    return (
        np.float32(planes[i]), np.float32(planes[count + i]), np.float32(planes[2 * count + i])
    )  # fmt: skip


@njit(cache=True, nogil=True, fastmath=True)
def luma_distance(frame: np.ndarray, background: np.ndarray) -> np.ndarray:
    """|Y - Yb| per pixel; frame (1, H, W) uint8, background (1, H, W) float32."""
    height, width = frame.shape[1:]
    f, b = frame.reshape(-1), background.reshape(-1)
    out = np.empty(height * width, np.uint8)
    for i in range(height * width):
        out[i] = _saturate(abs(np.float32(f[i]) - b[i]))
    return out.reshape(height, width)


@njit(cache=True, nogil=True, fastmath=True)
def _uv(f: np.ndarray, b: np.ndarray, i: int, count: int) -> np.float32:
    """max(|dY|, |(dU, dV)|) of pixel i of flat YUV planes."""
    fy, fu, fv = _yuv(f, i, count)
    by, bu, bv = _yuv(b, i, count)
    d_u, d_v = fu - bu, fv - bv
    return max(abs(fy - by), np.sqrt(d_u * d_u + d_v * d_v))


@njit(cache=True, nogil=True, fastmath=True)
def _centred(f: np.ndarray, b: np.ndarray, i: int, count: int) -> tuple[np.float32, ...]:
    """Pixel i of flat YUV frame and background planes as (Y, U - 128, V - 128) each: the
    vectors that dimming scales."""
    offset = np.float32(128.0)
    fy, fu, fv = _yuv(f, i, count)
    by, bu, bv = _yuv(b, i, count)
    return fy, fu - offset, fv - offset, by, bu - offset, bv - offset


@njit(cache=True, nogil=True, fastmath=True)
def _dimming(f: np.ndarray, b: np.ndarray, i: int, count: int) -> tuple[np.float32, np.float32]:
    """Pixel i of flat YUV planes (U and V offset by 128) as the background dimmed: the
    factor a that brings the background closest to the frame, and the distance left.

    Dimming a colour c by a factor a scales (Y, U - 128, V - 128) by a, so the projection
    of the frame on the background vector gives a, and what remains is a colour change.
    """
    fy, fu, fv, by, bu, bv = _centred(f, b, i, count)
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
    height, width = frame.shape[1:]
    count = height * width
    f, b = frame.reshape(-1), background.reshape(-1)
    out = np.empty(count, np.uint8)
    for i in range(count):
        out[i] = _saturate(_uv(f, b, i, count))
    return out.reshape(height, width)


@njit(cache=True, nogil=True, fastmath=True)
def _is_shadow(
    f: np.ndarray, b: np.ndarray, i: int, count: int, tolerance: np.float32, darkest: np.float32
) -> bool:
    """Is pixel i the background dimmed by a factor in [darkest, 1), to within `tolerance`
    levels of colour distortion? Multiplied out (no division, no root): with p = f.b and
    n = |b|^2 the factor is p / n and the distortion^2 is |f|^2 - p^2 / n."""
    fy, fu, fv, by, bu, bv = _centred(f, b, i, count)
    p = fy * by + fu * bu + fv * bv
    n = by * by + bu * bu + bv * bv
    distortion_n = (fy * fy + fu * fu + fv * fv) * n - p * p
    in_band = (p >= darkest * n) & (p < n)
    return in_band & (distortion_n <= tolerance * tolerance * n)


@njit(cache=True, nogil=True, fastmath=True)
def uv_shadowless_distance(
    frame: np.ndarray,
    background: np.ndarray,
    tolerance: float,
    darkest: float,
    thresholds: np.ndarray,
) -> np.ndarray:
    """UV distance, but 0 where the frame is the background dimmed by a factor in
    [darkest, 1) to within `tolerance` levels of colour distortion: a shadow. That is only
    in a frame with shadows, where such pixels are at least SHADOW_FRAME_SHARE of those above
    their `thresholds` (H, W); in any other frame it is the plain UV distance.

    It is the kind of shadow test OpenCV's MOG2 makes (its tau is `darkest`). A figure
    darker than the background is still seen where its colour differs by more than the
    tolerance; where it does not (dark grey clothes on grey pavement) it is lost, so the
    tolerance stays a few levels, and `darkest` above the deepest shadows the scene has
    keeps dark figures that are not that dim a copy of the ground.
    """
    height, width = frame.shape[1:]
    count = height * width
    f, b, limits = frame.reshape(-1), background.reshape(-1), thresholds.reshape(-1)
    out = np.empty(count, np.uint8)
    lit = np.empty(count, np.uint8)
    limit, low = np.float32(tolerance), np.float32(darkest)
    for i in range(count):
        out[i] = _saturate(_uv(f, b, i, count))
        lit[i] = ~_is_shadow(f, b, i, count, limit, low)
    # Separate loops, each simple enough to vectorise.
    above = shadowed = np.int32(0)
    for i in range(count):
        over = np.int32(out[i] > limits[i])
        above += over
        shadowed += over & np.int32(1 - lit[i])
    if shadowed >= SHADOW_FRAME_SHARE * above:
        for i in range(count):
            out[i] *= lit[i]
    return out.reshape(height, width)


@njit(cache=True, nogil=True, fastmath=True)
def normalised_chroma_distance(frame: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Shading-tolerant distance over YUV planes (U, V offset by 128).

    Darkening a colour by a factor a scales Y, U - 128 and V - 128 alike, so (U/Y, V/Y) stays
    put under shadows. A pixel darker than the background by a factor in [SHADOW_MIN_RATIO, 1)
    may be shadow: only its normalised chroma counts. Any other pixel counts its luma
    difference too, so grey-on-grey figures and highlights are still seen.
    """
    height, width = frame.shape[1:]
    count = height * width
    f, b = frame.reshape(-1), background.reshape(-1)
    out = np.empty(count, np.uint8)
    low = np.float32(SHADOW_MIN_RATIO)
    floor, scale = np.float32(NORMALISED_CHROMA_MIN_LUMA), np.float32(NORMALISED_CHROMA_SCALE)
    for i in range(count):
        luma, u, v, luma_b, u_b, v_b = _centred(f, b, i, count)
        inverse, inverse_b = (
            np.float32(1.0) / max(luma, floor),
            np.float32(1.0) / max(luma_b, floor),
        )
        d_u = u * inverse - u_b * inverse_b
        d_v = v * inverse - v_b * inverse_b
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
    height, width = frame.shape[1:]
    count = height * width
    f, b = frame.reshape(-1), background.reshape(-1)
    out = np.empty(count, np.uint8)
    for i in range(count):
        dimming, distortion = _dimming(f, b, i, count)
        out[i] = _saturate(distortion if _in_shadow_band(dimming) else _uv(f, b, i, count))
    return out.reshape(height, width)


# The metrics as codes, for the compiled pipeline (client.video.segmentation maps its enum).
LUMA, UV, NORMALISED_CHROMA, SHADOW_TOLERANT = range(4)


@njit(cache=True, nogil=True)
def distance(
    frame: np.ndarray,
    background: np.ndarray,
    metric: int,
    tolerance: float,
    darkest: float,
    thresholds: np.ndarray,
) -> np.ndarray:
    """The distance image of metric `metric` (one of the codes above); with UV and a
    tolerance above 0, shadows down to `darkest` suppressed (uv_shadowless_distance)."""
    if metric == UV:
        if tolerance > 0:
            return uv_shadowless_distance(frame, background, tolerance, darkest, thresholds)
        return uv_distance(frame, background)
    if metric == NORMALISED_CHROMA:
        return normalised_chroma_distance(frame, background)
    if metric == SHADOW_TOLERANT:
        return shadow_tolerant_distance(frame, background)
    return luma_distance(frame, background)


# Multiresolution works on 8 pixels at once as a uint64 word (little-endian: byte i is
# pixel i of the word), so a block's row is one word; bit-twiddling as the paper's tricks.
_HIGH_BITS = np.uint64(0x8080808080808080)
_LOW_SEVEN_BITS = np.uint64(0x7F7F7F7F7F7F7F7F)
_EVEN_BYTES = np.uint64(0x00FF00FF00FF00FF)


@njit(cache=True, nogil=True)
def _bytes_above(x: np.uint64, y: np.uint64) -> np.uint64:
    """x > y byte by byte (unsigned), as each byte's high bit: the borrow out of y - x,
    subtracted per byte (high bits apart) so that no borrow crosses into the next byte."""
    difference = ((y | _HIGH_BITS) - (x & _LOW_SEVEN_BITS)) ^ ((y ^ ~x) & _HIGH_BITS)
    return ((~y & x) | (~(y ^ x) & difference)) & _HIGH_BITS


@njit(cache=True, nogil=True)
def _gathered(flags: np.uint64) -> np.uint8:
    """The 8 bytes' high bits as one byte, byte i's as bit i: the multiply moves each
    flag to its place in the top byte, where no two products overlap."""
    lows = (flags >> np.uint64(7)) & np.uint64(0x0101010101010101)
    return np.uint8((lows * np.uint64(0x0102040810204080)) >> np.uint64(56))


@njit(cache=True, nogil=True)
def _byte_sum(word: np.uint64) -> np.int64:
    """The sum of a word's 8 bytes: pairs into 16-bit lanes (at most 510 each), then one
    multiply adds the four lanes into the top one (at most 2,040)."""
    pairs = (word & _EVEN_BYTES) + ((word >> np.uint64(8)) & _EVEN_BYTES)
    return np.int64((pairs * np.uint64(0x0001000100010001)) >> np.uint64(48))


@njit(cache=True, nogil=True)
def _words(image: np.ndarray) -> np.ndarray:
    """A C-contiguous uint8 image (H, W) as its rows of 8-pixel words (H, W / 8)."""
    return image.reshape(-1).view(np.uint64).reshape(image.shape[0], image.shape[1] // BLOCK)


@njit(cache=True, nogil=True)
def _packed_above(distances: np.uint64, limits: np.uint64) -> np.uint8:
    """8 pixels' distance > threshold, packed to a byte (bit i is pixel i)."""
    return _gathered(_bytes_above(distances, limits))


@njit(cache=True, nogil=True)
def threshold_packed(distance: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """distance > thresholds, packed 8 pixels to a byte (bit i of byte b is pixel 8 b + i).
    Both images C-contiguous, widths a multiple of 8; a word at a time, as multiresolution
    refines its boundary blocks."""
    distances, limits = _words(distance), _words(thresholds)
    out = np.empty(distances.shape, np.uint8)
    for y in range(out.shape[0]):
        for bx in range(out.shape[1]):
            out[y, bx] = _packed_above(distances[y, bx], limits[y, bx])
    return out


@njit(cache=True, nogil=True)
def _coarse_foreground(distances: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Per 8x8 block of word planes (H, W / 8): is the block's mean distance above its
    mean threshold?"""
    rows, cols = distances.shape[0] // BLOCK, distances.shape[1]
    coarse = np.zeros((rows, cols), np.bool_)
    for by in range(rows):
        for bx in range(cols):
            total = np.int64(0)
            for y in range(by * BLOCK, by * BLOCK + BLOCK):
                total += _byte_sum(distances[y, bx]) - _byte_sum(thresholds[y, bx])
            coarse[by, bx] = total > 0
    return coarse


@njit(cache=True, nogil=True)
def multiresolution_threshold_packed(distance: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Coarse-to-fine thresholding: decide whole 8x8 blocks first, refine only boundaries.

    A block is all foreground when it and its 8 neighbours are coarse foreground, all
    background when none of them is, and thresholded pixel by pixel otherwise. Neighbours
    outside the frame count as background, so blocks on the frame's edge are never filled
    blindly. This drops speckle far from the figure and fills pinholes deep inside it.
    Both images must be C-contiguous, with height and width multiples of 8.
    """
    distances, limits = _words(distance), _words(thresholds)
    height, cols = distances.shape
    coarse = _coarse_foreground(distances, limits)
    rows = coarse.shape[0]
    out = np.zeros((height, cols), np.uint8)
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
                    out[y, bx] = _packed_above(distances[y, bx], limits[y, bx])
    return out


@njit(cache=True, nogil=True, fastmath=True)
def _drift_weight(
    mask: np.uint8, luma: np.float32, luma_b: np.float32, rate: np.float32, limit: np.float32
) -> np.float32:
    """rate for a pixel the mask calls background and near the background's luma, else 0."""
    return np.float32(rate) * np.float32((mask == 0) & (abs(luma - luma_b) <= limit))


@njit(cache=True, nogil=True, fastmath=True)
def _move(b: np.ndarray, f: np.ndarray, i: int, step: np.float32) -> None:
    b[i] += step * (np.float32(f[i]) - b[i])


@njit(cache=True, nogil=True, fastmath=True)
def _drift(b: np.ndarray, f: np.ndarray, m: np.ndarray, rate: float, limit: float) -> None:
    """The drift on flat planes of 1 (luma) or 3 (YUV) planes, in place. One statement per
    plane, not a loop over them, so LLVM vectorises (a loop was 2x slower)."""
    count = m.size
    if b.size == count:
        for i in range(count):
            _move(b, f, i, _drift_weight(m[i], np.float32(f[i]), b[i], rate, limit))
        return
    for i in range(count):
        step = _drift_weight(m[i], np.float32(f[i]), b[i], rate, limit)
        _move(b, f, i, step)
        _move(b, f, count + i, step)
        _move(b, f, 2 * count + i, step)


@njit(cache=True, nogil=True)
def drift_background(
    background: np.ndarray, frame: np.ndarray, mask: np.ndarray, rate: float, luma_limit: float
) -> None:
    """The running average of background pixels, in place: those the mask calls background
    and whose luma (plane 0) is within luma_limit of the background's. All C-contiguous.

    The luma condition keeps shading-tolerant metrics from learning shadows into the
    background; slow drift never moves a pixel that far in one frame.
    """
    _drift(
        background.reshape(-1),
        frame.reshape(-1),
        mask.reshape(-1),
        np.float32(rate),
        np.float32(luma_limit),
    )
