"""The CU-SeeMe video codec: 4-bit grey 8x8 squares with row-predictive codes.

Format: `/work/shared/reference/cuseeme-video.md` (summarised in `protocol/SPEC.md`). Pixels are
0..15 (0 white, 15 black). The encoder always picks codes in the historical order, which is also
the smallest encoding of each row, so its bytes match the historical encoder's. On top of the
format, `CuSeeMeEncoder` does conditional replenishment with a tolerance and a staggered refresh.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numba import njit

from protocol.errors import ProtocolError

PAYLOAD_TYPE = 96
"""Dynamic RTP payload type for CU-SeeMe video."""
RTP_CLOCK_RATE = 90_000
FRAME_TYPE_SMALL = 1
FRAME_TYPE_LARGE = 2
FRAME_SIZES: dict[int, tuple[int, int]] = {
    FRAME_TYPE_SMALL: (120, 160),
    FRAME_TYPE_LARGE: (240, 320),
}
"""Frame type -> (height, width) in pixels."""
SQUARE = 8
MAX_SQUARE_BYTES = 38
MIN_SQUARE_BYTES = 6
DEFAULT_MAX_PAYLOAD = 1024
"""About 1 KB of squares per packet, as the historical client sent."""
TRANSPARENT = 0
"""With segmentation on, pixel value 0 means transparent."""

_WORD = 0xFFFFFFFF
_ROW0_PREDICTION = 0x88888888
_NIBBLES = 0x11111111
_NO_DATA_CODES = (1, 4, 7, 10, 13)
_ONE_BIT_CODES = (14, 11, 8, 5, 2)
_TWO_BIT_CODES = (3, 6, 9, 12, 15)
_DATA_BYTES = (4, 0, 1, 2, 0, 1, 2, 0, 1, 2, 0, 1, 2, 0, 1, 2)

_DECODE_OK = 0
_DECODE_BAD_ID = 1
_DECODE_TRUNCATED = 2
_DECODE_PROBLEMS = {
    _DECODE_BAD_ID: "square id {value} is not below the square count",
    _DECODE_TRUNCATED: "square at byte {value} runs past the end of the payload",
}


@njit(cache=True, nogil=True)
def _base_word(code: int) -> int:
    base = 2 - (code - 1) // 3 - (code - 1) % 3
    return (base * _NIBBLES) & _WORD


@njit(cache=True, nogil=True)
def _choose_code(delta: int) -> tuple[int, int]:
    """(code, data bits) for a row whose difference from its prediction is `delta`."""
    for code in _NO_DATA_CODES:
        if _base_word(code) == delta:
            return code, 0
    for code in _ONE_BIT_CODES:
        extra = (delta - _base_word(code)) & _WORD
        if extra & 0xEEEEEEEE == 0:
            data = 0
            for pixel in range(8):
                data |= ((extra >> (28 - 4 * pixel)) & 1) << (7 - pixel)
            return code, data
    for code in _TWO_BIT_CODES:
        extra = (delta - _base_word(code)) & _WORD
        if extra & 0xCCCCCCCC == 0:
            data = 0
            for pixel in range(8):
                data |= ((extra >> (28 - 4 * pixel)) & 3) << (14 - 2 * pixel)
            return code, data
    return 0, 0


@njit(cache=True, nogil=True)
def _extra_word(code: int, data: int) -> int:
    """The row's extra bits, each at the bottom of its pixel's nibble."""
    extra = 0
    bits = (code - 1) % 3
    for pixel in range(8):
        if bits == 1:
            extra |= ((data >> (7 - pixel)) & 1) << (28 - 4 * pixel)
        else:
            extra |= ((data >> (14 - 2 * pixel)) & 3) << (28 - 4 * pixel)
    return extra


@njit(cache=True, nogil=True)
def _encode_squares(rows: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Encode squares (rows[n, 8] as words) into one buffer; also return each square's end."""
    out = np.empty(rows.shape[0] * MAX_SQUARE_BYTES, np.uint8)
    ends = np.empty(rows.shape[0], np.int64)
    pos = 0
    for s in range(rows.shape[0]):
        out[pos] = (ids[s] >> 8) & 0xFF
        out[pos + 1] = ids[s] & 0xFF
        codes_at = pos + 2
        pos += 6
        prediction = _ROW0_PREDICTION
        for r in range(8):
            row = np.int64(rows[s, r])
            code, data = _choose_code((row - prediction) & _WORD)
            if r % 2 == 0:
                out[codes_at + r // 2] = code << 4
            else:
                out[codes_at + r // 2] |= code
            if code == 0:
                data = row
            n_bytes = _DATA_BYTES[code]
            for b in range(n_bytes):
                out[pos + b] = (data >> (8 * (n_bytes - 1 - b))) & 0xFF
            pos += n_bytes
            prediction = row
        ends[s] = pos
    return out[:pos], ends


@njit(cache=True, nogil=True)
def _decode_squares(
    payload: np.ndarray, n_squares: int, ids: np.ndarray, rows: np.ndarray
) -> tuple[int, int, int]:
    """Parse squares after the frame type into ids/rows; (count, problem, problem value)."""
    pos = 2
    count = 0
    end = payload.shape[0]
    while pos < end:
        start = pos
        if pos + MIN_SQUARE_BYTES > end:
            return count, _DECODE_TRUNCATED, start
        square_id = (np.int64(payload[pos]) << 8) | payload[pos + 1]
        if square_id >= n_squares:
            return count, _DECODE_BAD_ID, square_id
        codes_at = pos + 2
        pos += 6
        prediction = _ROW0_PREDICTION
        for r in range(8):
            code_byte = np.int64(payload[codes_at + r // 2])
            code = (code_byte >> 4) if r % 2 == 0 else (code_byte & 0xF)
            n_bytes = _DATA_BYTES[code]
            if pos + n_bytes > end:
                return count, _DECODE_TRUNCATED, start
            data = 0
            for b in range(n_bytes):
                data = (data << 8) | payload[pos + b]
            pos += n_bytes
            if code == 0:
                row = data
            else:
                row = (prediction + _base_word(code) + _extra_word(code, data)) & _WORD
            rows[count, r] = row
            prediction = row
        ids[count] = square_id
        count += 1
    return count, _DECODE_OK, 0


@njit(cache=True, nogil=True)
def _gather_rows(image: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Row words of the given squares of a 4-bit image."""
    per_row = image.shape[1] // SQUARE
    rows = np.empty((ids.shape[0], SQUARE), np.uint32)
    for i in range(ids.shape[0]):
        y0 = (ids[i] // per_row) * SQUARE
        x0 = (ids[i] % per_row) * SQUARE
        for r in range(SQUARE):
            word = 0
            for p in range(SQUARE):
                word = (word << 4) | (image[y0 + r, x0 + p] & 0xF)
            rows[i, r] = word
    return rows


@njit(cache=True, nogil=True)
def _scatter_rows(image: np.ndarray, ids: np.ndarray, rows: np.ndarray) -> None:
    """Write squares given as row words into a 4-bit image."""
    per_row = image.shape[1] // SQUARE
    for i in range(ids.shape[0]):
        y0 = (ids[i] // per_row) * SQUARE
        x0 = (ids[i] % per_row) * SQUARE
        for r in range(SQUARE):
            word = rows[i, r]
            for p in range(SQUARE):
                image[y0 + r, x0 + p] = (word >> (28 - 4 * p)) & 0xF


@njit(cache=True, nogil=True)
def _square_differences(image: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Per square: sum of |pixel differences| plus a penalty for horizontally adjacent changes.

    The penalty makes a compact changed patch (an edge moving) count more than the same total
    spread as sensor noise, as Cornell's tolerance did.
    """
    per_row = image.shape[1] // SQUARE
    n = (image.shape[0] // SQUARE) * per_row
    scores = np.zeros(n, np.int64)
    for s in range(n):
        y0 = (s // per_row) * SQUARE
        x0 = (s % per_row) * SQUARE
        score = 0
        for r in range(SQUARE):
            previous = 0
            for p in range(SQUARE):
                diff = abs(np.int64(image[y0 + r, x0 + p]) - np.int64(reference[y0 + r, x0 + p]))
                score += diff + min(diff, previous)
                previous = diff
        scores[s] = score
    return scores


@njit(cache=True, nogil=True)
def _payload_cuts(ends: np.ndarray, room: int) -> np.ndarray:
    """Greedy cut points (square indices) so each payload's squares fit in `room` bytes."""
    cuts = [0]
    start = 0
    for s in range(ends.shape[0]):
        if ends[s] - start > room:
            start = ends[s - 1]
            cuts.append(s)
    cuts.append(ends.shape[0])
    return np.array(cuts, np.int64)


def frame_type_for(shape: tuple[int, ...]) -> int:
    """The frame type of a (height, width) image; ValueError for any other size."""
    for frame_type, size in FRAME_SIZES.items():
        if tuple(shape) == size:
            return frame_type
    raise ValueError(f"image shape {tuple(shape)} is not 120x160 or 240x320 (height x width)")


def _checked_pixels(image: np.ndarray) -> np.ndarray:
    values = np.asarray(image)
    if values.size and (values.min() < 0 or values.max() > 15):
        raise ValueError(f"pixel values {values.min()}..{values.max()} are not 4-bit (0..15)")
    return np.ascontiguousarray(values, np.uint8)


def square_count(frame_type: int) -> int:
    height, width = FRAME_SIZES[frame_type]
    return (height // SQUARE) * (width // SQUARE)


def apply_segmentation(image: np.ndarray, foreground: np.ndarray | None) -> np.ndarray:
    """Pixels to send: with a mask, background becomes 0 (transparent), foreground 0s become 1."""
    pixels = np.asarray(image, np.uint8)
    if foreground is None:
        return pixels
    return np.where(foreground, np.maximum(pixels, 1), TRANSPARENT).astype(np.uint8)


def encode_squares(image: np.ndarray, square_ids: np.ndarray | None = None) -> bytes:
    """One payload (frame type + squares) holding the given squares (default: all) of `image`."""
    pixels = _checked_pixels(image)
    frame_type = frame_type_for(pixels.shape)
    ids = _square_ids(frame_type, square_ids)
    body, _ = _encode_squares(_gather_rows(pixels, ids), ids)
    return frame_type.to_bytes(2, "big") + body.tobytes()


def encode_square(square: np.ndarray, square_id: int) -> bytes:
    """The bytes of one square (id, codes, row data) from its 8x8 pixels."""
    pixels = _checked_pixels(square)
    if pixels.shape != (SQUARE, SQUARE):
        raise ValueError(f"a square is 8x8 pixels, not {pixels.shape}")
    if not 0 <= square_id < square_count(FRAME_TYPE_LARGE):
        raise ValueError(f"square id {square_id} is outside 0..1199")
    rows = _gather_rows(pixels, np.zeros(1, np.int64))
    body, _ = _encode_squares(rows, np.array([square_id], np.int64))
    return body.tobytes()


def _square_ids(frame_type: int, square_ids: np.ndarray | None) -> np.ndarray:
    count = square_count(frame_type)
    if square_ids is None:
        return np.arange(count, dtype=np.int64)
    ids = np.asarray(square_ids, np.int64)
    if ids.size and not 0 <= ids.min() <= ids.max() < count:
        raise ValueError(f"square ids must lie in 0..{count - 1}")
    return ids


@dataclass(frozen=True)
class DecodedSquares:
    """The squares of one payload: ids and their 8x8 pixels."""

    frame_type: int
    square_ids: np.ndarray
    rows: np.ndarray
    """Row words, shape (n, 8): pixel 0 in bits 31-28."""

    @property
    def pixels(self) -> np.ndarray:
        """Shape (n, 8, 8) uint8."""
        shifts = np.arange(28, -1, -4, dtype=np.uint32)
        return ((self.rows[:, :, None] >> shifts) & 0xF).astype(np.uint8)


def decode_payload(payload: bytes) -> DecodedSquares:
    """Parse a CU-SeeMe payload; ProtocolError on a bad frame type, id or truncation."""
    if len(payload) < 2:
        raise ProtocolError("cuseeme.frame_type", f"payload of {len(payload)} bytes is too short")
    frame_type = int.from_bytes(payload[:2], "big")
    if frame_type not in FRAME_SIZES:
        raise ProtocolError("cuseeme.frame_type", f"frame type {frame_type} is not 1 or 2")
    buffer = np.frombuffer(payload, np.uint8)
    capacity = (len(payload) - 2) // MIN_SQUARE_BYTES
    ids = np.empty(capacity, np.int64)
    rows = np.empty((capacity, SQUARE), np.uint32)
    count, problem, value = _decode_squares(buffer, square_count(frame_type), ids, rows)
    if problem != _DECODE_OK:
        raise ProtocolError("cuseeme.square", _DECODE_PROBLEMS[problem].format(value=value))
    return DecodedSquares(frame_type, ids[:count], rows[:count])


class CuSeeMeCanvas:
    """A receiver's picture of one sender: squares from payloads land in place."""

    def __init__(self, frame_type: int = FRAME_TYPE_SMALL) -> None:
        self.image = np.zeros(FRAME_SIZES[frame_type], np.uint8)

    def apply(self, payload: bytes) -> DecodedSquares:
        """Decode `payload` into the image (resizing it when the frame type changes)."""
        squares = decode_payload(payload)
        if self.image.shape != FRAME_SIZES[squares.frame_type]:
            self.image = np.zeros(FRAME_SIZES[squares.frame_type], np.uint8)
        _scatter_rows(self.image, squares.square_ids, squares.rows)
        return squares


@dataclass(frozen=True)
class EncodedFrame:
    """One frame's payloads (each a whole CU-SeeMe payload) and the squares they carry."""

    payloads: tuple[bytes, ...]
    square_ids: np.ndarray


class CuSeeMeEncoder:
    """Conditional replenishment: send squares that changed past `tolerance`, plus a refresh.

    A square goes out when its difference (see `_square_differences`) from the version last
    sent exceeds `tolerance`, and at the latest every `refresh_frames` frames; square s is
    refreshed on frames f with (f + s) % refresh_frames == 0, so each frame refreshes an even
    share. The first frame sends every square.
    """

    def __init__(
        self,
        frame_type: int = FRAME_TYPE_SMALL,
        tolerance: int = 24,
        refresh_frames: int = 30,
        max_payload: int = DEFAULT_MAX_PAYLOAD,
    ) -> None:
        if max_payload < 2 + MAX_SQUARE_BYTES:
            raise ValueError(f"max_payload {max_payload} cannot hold one square (40 bytes)")
        if refresh_frames < 1:
            raise ValueError(f"refresh_frames must be at least 1, not {refresh_frames}")
        self.frame_type = frame_type
        self.tolerance = tolerance
        self.refresh_frames = refresh_frames
        self.max_payload = max_payload
        self.frame_index = 0
        self._sent = np.zeros(FRAME_SIZES[frame_type], np.uint8)
        self._square_slots = np.arange(square_count(frame_type)) % refresh_frames

    def encode(self, image: np.ndarray, foreground: np.ndarray | None = None) -> EncodedFrame:
        """Payloads for the next frame of `image` (4-bit), with an optional foreground mask."""
        pixels = _checked_pixels(apply_segmentation(image, foreground))
        if frame_type_for(pixels.shape) != self.frame_type:
            raise ValueError(f"image shape {pixels.shape} does not match frame type")
        due = (self.frame_index + self._square_slots) % self.refresh_frames == 0
        changed = _square_differences(pixels, self._sent) > self.tolerance
        send = due | changed if self.frame_index else np.ones_like(due)
        ids = np.flatnonzero(send).astype(np.int64)
        rows = _gather_rows(pixels, ids)
        _scatter_rows(self._sent, ids, rows)
        self.frame_index += 1
        return EncodedFrame(self._split(_encode_squares(rows, ids)), ids)

    def _split(self, encoded: tuple[np.ndarray, np.ndarray]) -> tuple[bytes, ...]:
        body, ends = encoded
        if not len(ends):
            return ()
        header = self.frame_type.to_bytes(2, "big")
        cuts = _payload_cuts(ends, self.max_payload - 2)
        offsets = np.concatenate(([0], ends))[cuts]
        return tuple(
            header + body[start:end].tobytes() for start, end in itertools.pairwise(offsets)
        )


def to_luma(image: np.ndarray) -> np.ndarray:
    """8-bit display luma of 4-bit pixels (0 white, 15 black)."""
    return (255 - 17 * np.asarray(image, np.int32)).astype(np.uint8)


def from_luma(luma: np.ndarray) -> np.ndarray:
    """4-bit pixels of 8-bit luma, rounding to the nearest level."""
    return ((255 - np.asarray(luma, np.int32) + 8) // 17).astype(np.uint8)
