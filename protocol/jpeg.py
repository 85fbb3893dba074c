"""JPEG over RTP (RFC 2435, payload type 26): depacketiser that rebuilds JFIF, and a packetiser.

Types 0 (4:2:2) and 1 (4:2:0), with restart markers as types 64 and 65. Quantisation tables
come from the Q factor (1..127, RFC 2435 appendix A) or in-band (Q 128..255). Huffman tables are
always the JPEG standard ones (ITU T.81 K.3), as the RFC requires.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from protocol.errors import ProtocolError
from protocol.rtp import RtpPacket

PAYLOAD_TYPE = 26
CLOCK_RATE = 90_000
TYPE_422 = 0
TYPE_420 = 1
RESTART_TYPE_OFFSET = 64
MAX_FRAME_BYTES = 1 << 22
"""A frame larger than this (4 MiB) is dropped rather than buffered."""
MAX_FRAGMENTS = 4096
"""A frame in more fragments than this is dropped (bounds memory for empty fragments)."""
LATE_TICKS = 2 * CLOCK_RATE
"""Packets up to 2 s older than the frame in progress are late; older ones start afresh
(a sender that restarted its timestamps must not be ignored for half the 32-bit clock)."""

_MAIN_HEADER = struct.Struct(">I4B")
_RESTART_HEADER = struct.Struct(">HH")
_QUANT_HEADER = struct.Struct(">BBH")
_WHOLE_FRAME_RESTARTS = 0x3FFF

# ITU T.81 table K.1 and K.2, in natural (row-major) order.
_LUMA_QUANT = (
    (16, 11, 10, 16, 24, 40, 51, 61),
    (12, 12, 14, 19, 26, 58, 60, 55),
    (14, 13, 16, 24, 40, 57, 69, 56),
    (14, 17, 22, 29, 51, 87, 80, 62),
    (18, 22, 37, 56, 68, 109, 103, 77),
    (24, 35, 55, 64, 81, 104, 113, 92),
    (49, 64, 78, 87, 103, 121, 120, 101),
    (72, 92, 95, 98, 112, 100, 103, 99),
)
_CHROMA_QUANT = (
    (17, 18, 24, 47, 99, 99, 99, 99),
    (18, 21, 26, 66, 99, 99, 99, 99),
    (24, 26, 56, 99, 99, 99, 99, 99),
    (47, 66, 99, 99, 99, 99, 99, 99),
    *((99,) * 8,) * 4,
)


def _ac_values(prefix: tuple[int, ...], runs: tuple[tuple[int, int], ...]) -> bytes:
    """Huffman values: a listed prefix, then for each (first, last) run size codes first..last."""
    tail = [value for first, last in runs for value in range(first, last + 1)]
    return bytes(prefix) + bytes(tail)


# ITU T.81 tables K.3 to K.6: (class << 4 | id, code counts per length, values).
_LUMA_AC_PREFIX = (
    0x01, 0x02, 0x03, 0x00, 0x04, 0x11, 0x05, 0x12, 0x21, 0x31, 0x41, 0x06, 0x13, 0x51, 0x61,
    0x07, 0x22, 0x71, 0x14, 0x32, 0x81, 0x91, 0xA1, 0x08, 0x23, 0x42, 0xB1, 0xC1, 0x15, 0x52,
    0xD1, 0xF0, 0x24, 0x33, 0x62, 0x72, 0x82, 0x09, 0x0A, 0x16, 0x17, 0x18, 0x19, 0x1A, 0x25,
    0x26, 0x27, 0x28, 0x29, 0x2A, 0x34, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3A,
)  # fmt: skip
_CHROMA_AC_PREFIX = (
    0x00, 0x01, 0x02, 0x03, 0x11, 0x04, 0x05, 0x21, 0x31, 0x06, 0x12, 0x41, 0x51, 0x07, 0x61,
    0x71, 0x13, 0x22, 0x32, 0x81, 0x08, 0x14, 0x42, 0x91, 0xA1, 0xB1, 0xC1, 0x09, 0x23, 0x33,
    0x52, 0xF0, 0x15, 0x62, 0x72, 0xD1, 0x0A, 0x16, 0x24, 0x34, 0xE1, 0x25, 0xF1, 0x17, 0x18,
    0x19, 0x1A, 0x26, 0x27, 0x28, 0x29, 0x2A, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3A,
)  # fmt: skip
_SIZE_RUNS = tuple((row * 16 + 3, row * 16 + 10) for row in range(4, 8))
HUFFMAN_TABLES: tuple[tuple[int, bytes, bytes], ...] = (
    (0x00, bytes((0, 1, 5, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0)), bytes(range(12))),
    (
        0x10,
        bytes((0, 2, 1, 3, 3, 2, 4, 3, 5, 5, 4, 4, 0, 0, 1, 0x7D)),
        _ac_values(
            _LUMA_AC_PREFIX, (*_SIZE_RUNS, (0x83, 0x8A), (0x92, 0x9A), (0xA2, 0xAA), (0xB2, 0xBA),
                              (0xC2, 0xCA), (0xD2, 0xDA), (0xE1, 0xEA), (0xF1, 0xFA)),
        ),
    ),
    (0x01, bytes((0, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0)), bytes(range(12))),
    (
        0x11,
        bytes((0, 2, 1, 2, 4, 4, 3, 4, 7, 5, 4, 4, 0, 1, 2, 0x77)),
        _ac_values(
            _CHROMA_AC_PREFIX, (*_SIZE_RUNS, (0x82, 0x8A), (0x92, 0x9A), (0xA2, 0xAA), (0xB2, 0xBA),
                                (0xC2, 0xCA), (0xD2, 0xDA), (0xE2, 0xEA), (0xF2, 0xFA)),
        ),
    ),
)  # fmt: skip


def _zigzag() -> np.ndarray:
    """Natural (row-major) index of each coefficient in zigzag order."""
    order = []
    for diagonal in range(15):
        rows = range(min(diagonal, 7), max(0, diagonal - 7) - 1, -1)
        cells = [(r, diagonal - r) for r in rows]
        order += cells if diagonal % 2 == 0 else cells[::-1]
    return np.array([8 * r + c for r, c in order])


ZIGZAG = _zigzag()


def quantisation_tables(q: int) -> tuple[bytes, bytes]:
    """(luma, chroma) tables in zigzag order for Q factor 1..99 (RFC 2435 appendix A)."""
    factor = min(max(q, 1), 99)
    scale = 5000 // factor if factor < 50 else 200 - 2 * factor
    tables = []
    for base in (_LUMA_QUANT, _CHROMA_QUANT):
        natural = np.array(base, np.int64).ravel()
        tables.append(np.clip((natural[ZIGZAG] * scale + 50) // 100, 1, 255).astype(np.uint8))
    return tables[0].tobytes(), tables[1].tobytes()


@dataclass(frozen=True)
class JpegFragment:
    """One RTP/JPEG payload: the main header, optional restart and table headers, and data."""

    offset: int
    jpeg_type: int
    q: int
    width: int
    height: int
    data: bytes
    type_specific: int = 0
    restart_interval: int = 0
    restart_count: int = _WHOLE_FRAME_RESTARTS
    tables: tuple[bytes, ...] | None = None
    """In-band quantisation tables (Q >= 128, first fragment): one or two, or () for "reuse"."""

    def encode(self) -> bytes:
        parts = [
            _MAIN_HEADER.pack(
                self.type_specific << 24 | self.offset,
                self.jpeg_type,
                self.q,
                self.width // 8,
                self.height // 8,
            )
        ]
        if self.jpeg_type >= RESTART_TYPE_OFFSET:
            parts.append(_RESTART_HEADER.pack(self.restart_interval, 0xC000 | self.restart_count))
        if self.tables is not None:
            precision = sum(1 << i for i, table in enumerate(self.tables) if len(table) == 128)
            body = b"".join(self.tables)
            parts.append(_QUANT_HEADER.pack(0, precision, len(body)) + body)
        parts.append(self.data)
        return b"".join(parts)


def decode_fragment(payload: bytes) -> JpegFragment:
    """Parse one RTP/JPEG payload (RFC 2435 3.1); ProtocolError names what is wrong."""
    if len(payload) < _MAIN_HEADER.size:
        raise ProtocolError("jpeg.header", f"{len(payload)} bytes, fewer than 8")
    word, jpeg_type, q, width, height = _MAIN_HEADER.unpack_from(payload)
    if jpeg_type & ~RESTART_TYPE_OFFSET not in (TYPE_422, TYPE_420) or jpeg_type > 127:
        raise ProtocolError("jpeg.type", f"type {jpeg_type} is not 0, 1, 64 or 65")
    if q == 0:
        raise ProtocolError("jpeg.q", "Q 0 is reserved")
    if width == 0 or height == 0:
        raise ProtocolError("jpeg.size", f"{width * 8}x{height * 8} is empty")
    pos = _MAIN_HEADER.size
    interval, restart_count = 0, _WHOLE_FRAME_RESTARTS
    if jpeg_type >= RESTART_TYPE_OFFSET:
        if pos + 4 > len(payload):
            raise ProtocolError("jpeg.restart", "restart marker header is truncated")
        interval, flags = _RESTART_HEADER.unpack_from(payload, pos)
        restart_count = flags & 0x3FFF
        pos += 4
    tables = None
    offset = word & 0xFFFFFF
    if q >= 128 and offset == 0:
        tables, pos = _decode_tables(payload, pos)
    return JpegFragment(
        offset=offset,
        jpeg_type=jpeg_type,
        q=q,
        width=width * 8,
        height=height * 8,
        data=bytes(payload[pos:]),
        type_specific=word >> 24,
        restart_interval=interval,
        restart_count=restart_count,
        tables=tables,
    )


def _decode_tables(payload: bytes, pos: int) -> tuple[tuple[bytes, ...], int]:
    if pos + 4 > len(payload):
        raise ProtocolError("jpeg.qtable", "quantisation table header is truncated")
    _, precision, length = _QUANT_HEADER.unpack_from(payload, pos)
    pos += 4
    if pos + length > len(payload):
        raise ProtocolError("jpeg.qtable", f"{length} table bytes run past the payload")
    tables: list[bytes] = []
    end = pos + length
    while pos < end:
        size = 128 if precision >> len(tables) & 1 else 64
        if pos + size > end or len(tables) == 2:
            raise ProtocolError("jpeg.qtable", f"length {length} is not one or two whole tables")
        tables.append(bytes(payload[pos : pos + size]))
        pos += size
    return tuple(tables), pos


def jfif_headers(fragment: JpegFragment, tables: tuple[bytes, ...]) -> bytes:
    """SOI to SOS for a frame described by its first fragment (RFC 2435 appendix B).

    With a single table (as ffmpeg sends when luma and chroma share one), chroma uses it too.
    """
    chroma_table = 1 if len(tables) > 1 else 0
    out = bytearray(b"\xff\xd8")
    dqt = b"".join(bytes([(len(table) == 128) << 4 | i]) + table for i, table in enumerate(tables))
    out += _segment(0xDB, dqt)
    luma_sampling = 0x21 if fragment.jpeg_type & 1 == TYPE_422 else 0x22
    out += _segment(
        0xC0,
        struct.pack(">BHHB", 8, fragment.height, fragment.width, 3)
        + bytes((1, luma_sampling, 0, 2, 0x11, chroma_table, 3, 0x11, chroma_table)),
    )
    for table_class_id, counts, values in HUFFMAN_TABLES:
        out += _segment(0xC4, bytes([table_class_id]) + counts + values)
    if fragment.jpeg_type >= RESTART_TYPE_OFFSET:
        out += _segment(0xDD, struct.pack(">H", fragment.restart_interval))
    out += _segment(0xDA, bytes((3, 1, 0x00, 2, 0x11, 3, 0x11, 0, 63, 0)))
    return bytes(out)


def _segment(marker: int, body: bytes) -> bytes:
    return bytes((0xFF, marker)) + struct.pack(">H", len(body) + 2) + body


class JpegDepacketizer:
    """Reassembles one RTP/JPEG stream into JPEG files, a frame per RTP timestamp.

    A frame's fragments may arrive in any order, its marker packet too: the frame is complete
    once its fragments tile the scan from offset 0 to the end the marker packet gives. A frame
    still incomplete when a newer timestamp arrives is dropped, as RFC 2435 suggests; a packet
    up to LATE_TICKS older than the frame in progress is late, and dropped without disturbing
    it. In-band tables sent with length 0 reuse the last tables seen for that Q.
    """

    def __init__(self) -> None:
        self._timestamp: int | None = None
        self._completed: int | None = None
        self._clear()
        self._tables_by_q: dict[int, tuple[bytes, ...]] = {}
        self.dropped_frames = 0

    def push(self, packet: RtpPacket) -> bytes | None:
        """Add one RTP packet; returns a whole JPEG when `packet` completes a frame."""
        fragment = decode_fragment(packet.payload)
        if self._is_late(packet.timestamp):
            return None
        if packet.timestamp != self._timestamp:
            self._discard_partial()
            self._timestamp = packet.timestamp
        self._size += len(fragment.data)
        if self._size > MAX_FRAME_BYTES or len(self._fragments) >= MAX_FRAGMENTS:
            self._discard_partial()
            raise ProtocolError(
                "jpeg.frame", f"frame exceeds {MAX_FRAME_BYTES} bytes or {MAX_FRAGMENTS} fragments"
            )
        replaced = self._fragments.get(fragment.offset)
        self._stored += len(fragment.data) - (len(replaced.data) if replaced else 0)
        self._fragments[fragment.offset] = fragment
        if packet.marker:
            self._end = fragment.offset + len(fragment.data)
        # The byte count is a cheap necessary condition; the sort runs once per frame.
        if self._end is None or self._stored != self._end or self._tiled_length() != self._end:
            return None
        jpeg = self._assemble()
        self._completed = self._timestamp
        self._timestamp = None
        self._clear()
        if jpeg is None:
            self.dropped_frames += 1
        return jpeg

    def _is_late(self, timestamp: int) -> bool:
        """Is `timestamp` the frame just completed, or a little older than the newest frame?"""
        newest = self._completed if self._timestamp is None else self._timestamp
        if newest is None:
            return False
        behind = (newest - timestamp) % (1 << 32)
        return timestamp == self._completed or 0 < behind <= LATE_TICKS

    def _discard_partial(self) -> None:
        if self._fragments:
            self.dropped_frames += 1
        self._clear()

    def _clear(self) -> None:
        self._fragments, self._end = {}, None
        self._size = self._stored = 0  # bytes pushed (duplicates too), bytes held

    def _tiled_length(self) -> int:
        """The scan length if the fragments tile it from 0 with no gap or overlap, else -1."""
        length = 0
        for offset in sorted(self._fragments):
            if offset != length:
                return -1
            length += len(self._fragments[offset].data)
        return length

    def _assemble(self) -> bytes | None:
        first = self._fragments[0]
        tables = self._tables_for(first)
        if tables is None:
            return None
        scan = b"".join(self._fragments[offset].data for offset in sorted(self._fragments))
        trailer = b"" if scan.endswith(b"\xff\xd9") else b"\xff\xd9"
        return jfif_headers(first, tables) + scan + trailer

    def _tables_for(self, first: JpegFragment) -> tuple[bytes, ...] | None:
        if first.q < 128:
            return quantisation_tables(first.q)
        if first.tables:
            self._tables_by_q[first.q] = first.tables
        return self._tables_by_q.get(first.q)


def decode_pixels(jpeg: bytes) -> np.ndarray:
    """BGR pixels of a JPEG file (OpenCV); ProtocolError if it does not decode."""
    image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ProtocolError("jpeg.image", "OpenCV could not decode the reassembled JPEG")
    return image


# ---------------------------------------------------------------- packetiser


@dataclass(frozen=True)
class _ParsedJpeg:
    jpeg_type: int
    width: int
    height: int
    tables: tuple[bytes, ...]
    restart_interval: int
    scan: bytes


def _segments(jpeg: bytes) -> Iterator[tuple[int, bytes, int]]:
    """(marker, body, end) of each marker segment from SOI up to and including SOS."""
    if jpeg[:2] != b"\xff\xd8":
        raise ValueError("not a JPEG: no SOI marker")
    pos = 2
    while pos + 4 <= len(jpeg):
        marker = jpeg[pos + 1]
        length = struct.unpack_from(">H", jpeg, pos + 2)[0]
        yield marker, jpeg[pos + 4 : pos + 2 + length], pos + 2 + length
        if marker == 0xDA:
            return
        pos += 2 + length
    raise ValueError("JPEG ends before its scan (no SOS marker)")


def _parse_baseline(jpeg: bytes) -> _ParsedJpeg:
    tables: dict[int, bytes] = {}
    jpeg_type, width, height, interval = -1, 0, 0, 0
    for marker, body, end in _segments(jpeg):
        if marker == 0xDB:
            tables.update(_dqt_tables(body))
        elif marker == 0xC0:
            height, width = struct.unpack_from(">HH", body, 1)
            jpeg_type = _type_of_components(body[5:])
        elif marker in (0xC1, 0xC2, 0xC3):
            raise ValueError("only baseline JPEG (SOF0) can be sent over RFC 2435")
        elif marker == 0xDD:
            interval = struct.unpack(">H", body)[0]
        elif marker == 0xDA:
            scan = jpeg[end:]
    if jpeg_type < 0 or sorted(tables) != [0, 1]:
        raise ValueError("JPEG lacks SOF0 or its two quantisation tables")
    if width % 8 or height % 8 or not 0 < width <= 2040 or not 0 < height <= 2040:
        raise ValueError(f"{width}x{height} is not a multiple of 8 up to 2040")
    return _ParsedJpeg(jpeg_type, width, height, (tables[0], tables[1]), interval, scan)


def _dqt_tables(body: bytes) -> Iterator[tuple[int, bytes]]:
    pos = 0
    while pos < len(body):
        size = 128 if body[pos] >> 4 else 64
        yield body[pos] & 0x0F, body[pos + 1 : pos + 1 + size]
        pos += 1 + size


def _type_of_components(counted_components: bytes) -> int:
    """RFC 2435 type from SOF0's component count and component specifications."""
    expected = {0x21: TYPE_422, 0x22: TYPE_420}
    components = counted_components[1:]
    chroma = components[4:5] + components[7:8]
    if (
        counted_components[:1] != b"\x03"
        or len(components) != 9
        or components[1] not in expected
        or chroma != b"\x11\x11"
    ):
        raise ValueError("RFC 2435 carries only YCbCr 4:2:2 or 4:2:0 with 1x1 chroma")
    if (components[2], components[5], components[8]) != (0, 1, 1):
        raise ValueError("RFC 2435 needs luma on table 0 and chroma on table 1")
    return expected[components[1]]


def packetize_jpeg(jpeg: bytes, max_payload: int = 1400, q: int = 255) -> list[bytes]:
    """RTP/JPEG payloads of one baseline JPEG file.

    With q >= 128 the file's own tables go in-band; with q < 128 the receiver rebuilds them from
    q, so the file must have been made with those tables (libjpeg quality q does that).
    """
    parsed = _parse_baseline(jpeg)
    scan = parsed.scan[:-2] if parsed.scan.endswith(b"\xff\xd9") else parsed.scan
    restart = RESTART_TYPE_OFFSET if parsed.restart_interval else 0
    payloads = []
    offset = 0
    while offset < len(scan) or not payloads:
        tables = parsed.tables if q >= 128 and offset == 0 else None
        header_bytes = 8 + (4 if restart else 0) + (4 + len(b"".join(tables)) if tables else 0)
        chunk = scan[offset : offset + max_payload - header_bytes]
        fragment = JpegFragment(
            offset=offset,
            jpeg_type=parsed.jpeg_type + restart,
            q=q,
            width=parsed.width,
            height=parsed.height,
            data=chunk,
            restart_interval=parsed.restart_interval,
            tables=tables,
        )
        payloads.append(fragment.encode())
        offset += len(chunk)
    return payloads
