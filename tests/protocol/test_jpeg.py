"""RFC 2435 JPEG over RTP: tables against libjpeg, reassembly, hostile payloads, ffmpeg peer."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import jpeg, rtp
from protocol.errors import ProtocolError
from protocol.jpeg import JpegDepacketizer


def gradient_image(width: int = 160, height: int = 120) -> np.ndarray:
    y, x = np.mgrid[0:height, 0:width]
    return np.dstack([x * 255 // width, y * 255 // height, (x ^ y) & 0xFF]).astype(np.uint8)


def libjpeg(image: np.ndarray, quality: int = 75, *options: int) -> bytes:
    ok, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality, *options])
    assert ok
    return encoded.tobytes()


def segments(data: bytes, marker: int) -> list[bytes]:
    """Bodies of every `marker` segment before the scan."""
    found, pos = [], 2
    while data[pos + 1] != 0xDA:
        length = struct.unpack_from(">H", data, pos + 2)[0]
        if data[pos + 1] == marker:
            found.append(data[pos + 4 : pos + 2 + length])
        pos += 2 + length
    return found


def libjpeg_tables(data: bytes, marker: int, header: int) -> dict[int, bytes]:
    """Tables in DQT (header 1 byte, 64 values) or DHT (1 + 16 counts + values) segments."""
    tables = {}
    for body in segments(data, marker):
        pos = 0
        while pos < len(body):
            size = 64 if marker == 0xDB else 16 + sum(body[pos + 1 : pos + 17])
            tables[body[pos]] = body[pos + header : pos + 1 + size]
            pos += 1 + size
    return tables


@pytest.mark.parametrize("quality", [1, 10, 25, 49, 50, 51, 75, 90, 99])
def test_q_factor_tables_equal_libjpeg_quality_tables(quality: int) -> None:
    tables = libjpeg_tables(libjpeg(gradient_image(), quality), 0xDB, 1)
    assert jpeg.quantisation_tables(quality) == (tables[0], tables[1])


def test_standard_huffman_tables_equal_libjpeg_defaults() -> None:
    tables = libjpeg_tables(libjpeg(gradient_image()), 0xC4, 0)
    assert {tc: counts + values for tc, counts, values in jpeg.HUFFMAN_TABLES} == {
        tc: table[1:] for tc, table in tables.items()
    }


def send(payloads: list[bytes], timestamp: int = 9000) -> list[rtp.RtpPacket]:
    packets = rtp.packetize_frame(payloads, jpeg.PAYLOAD_TYPE, 77, 1, timestamp)
    return [rtp.decode_rtp(p.encode()) for p in packets]


def reassemble(packets: list[rtp.RtpPacket], depacketizer: JpegDepacketizer | None = None):
    depacketizer = depacketizer or JpegDepacketizer()
    frames = [depacketizer.push(p) for p in packets]
    assert all(f is None for f in frames[:-1])
    return frames[-1]


OPTIONS = {
    "420": (),
    "422": (cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422),
    "restart": (cv2.IMWRITE_JPEG_RST_INTERVAL, 3),
}


@pytest.mark.parametrize("layout", OPTIONS)
@pytest.mark.parametrize("q", [50, 80, 255])
def test_reassembled_jpeg_decodes_to_the_original_pixels(layout: str, q: int) -> None:
    original = libjpeg(gradient_image(320, 240), 80 if q == 255 else q, *OPTIONS[layout])
    payloads = jpeg.packetize_jpeg(original, max_payload=400, q=q)
    assert len(payloads) > 3
    first = jpeg.decode_fragment(payloads[0])
    expected_type = {"420": 1, "422": 0, "restart": 65}[layout]
    assert (first.jpeg_type, first.q, first.width, first.height) == (expected_type, q, 320, 240)
    rebuilt = reassemble(send(payloads))
    np.testing.assert_array_equal(jpeg.decode_pixels(rebuilt), jpeg.decode_pixels(original))


@settings(max_examples=30, deadline=None)
@given(
    size=st.tuples(st.integers(1, 20), st.integers(1, 15)),
    quality=st.integers(1, 99),
    in_band=st.booleans(),
    layout=st.sampled_from(sorted(OPTIONS)),
    max_payload=st.integers(160, 1400),
    seed=st.integers(0, 2**32 - 1),
)
def test_packetise_reassemble_round_trip(size, quality, in_band, layout, max_payload, seed):
    width, height = 16 * size[0], 16 * size[1]
    noise = np.random.default_rng(seed).integers(0, 64, (height, width, 3), dtype=np.uint8)
    original = libjpeg(gradient_image(width, height) // 2 + noise, quality, *OPTIONS[layout])
    payloads = jpeg.packetize_jpeg(original, max_payload, q=255 if in_band else quality)
    assert all(len(p) <= max_payload for p in payloads)
    rebuilt = reassemble(send(payloads))
    np.testing.assert_array_equal(jpeg.decode_pixels(rebuilt), jpeg.decode_pixels(original))


@given(order=st.permutations(range(len(jpeg.packetize_jpeg(libjpeg(gradient_image()), 300)))))
def test_fragments_in_any_order_within_a_frame_complete_it(order: list[int]) -> None:
    """The marker packet may come first: the frame completes with whichever fragment is last."""
    original = libjpeg(gradient_image())
    packets = send(jpeg.packetize_jpeg(original, max_payload=300))
    depacketizer = JpegDepacketizer()
    rebuilt = reassemble([packets[i] for i in order], depacketizer)
    np.testing.assert_array_equal(jpeg.decode_pixels(rebuilt), jpeg.decode_pixels(original))
    assert depacketizer.dropped_frames == 0


def test_late_packets_of_an_earlier_frame_are_ignored() -> None:
    original = libjpeg(gradient_image())
    depacketizer = JpegDepacketizer()
    first = send(jpeg.packetize_jpeg(original, max_payload=300), timestamp=0)
    second = send(jpeg.packetize_jpeg(original, max_payload=300), timestamp=9000)
    assert reassemble(first[:2] + first[3:], depacketizer) is None  # fragment 2 is late
    # Frame 2 starts (dropping frame 1); frame 1's straggler and a duplicate of frame 2's
    # first packet must not disturb it.
    arrivals = [second[0], first[2], *second[1:-1], second[0], second[-1]]
    assert reassemble(arrivals, depacketizer) is not None
    assert reassemble(second[:1], depacketizer) is None  # a late duplicate of a shown frame
    assert depacketizer.dropped_frames == 1


def test_timestamps_restarting_far_back_start_a_new_frame() -> None:
    """Only a little older is 'late': a sender that restarted its clock is still shown."""
    original = libjpeg(gradient_image())
    depacketizer = JpegDepacketizer()
    restarted = 10 * jpeg.CLOCK_RATE
    assert reassemble(send(jpeg.packetize_jpeg(original), restarted), depacketizer) is not None
    assert reassemble(send(jpeg.packetize_jpeg(original), restarted - 1), depacketizer) is None
    far_back = restarted - jpeg.LATE_TICKS - 1
    assert reassemble(send(jpeg.packetize_jpeg(original), far_back), depacketizer) is not None


def test_lost_fragment_drops_only_that_frame() -> None:
    depacketizer = JpegDepacketizer()
    original = libjpeg(gradient_image())
    first = send(jpeg.packetize_jpeg(original, max_payload=300), timestamp=0)
    assert reassemble(first[:1] + first[2:], depacketizer) is None
    second = send(jpeg.packetize_jpeg(original, max_payload=300), timestamp=9000)
    truncated = second[:-1]  # the marker packet is lost: the next frame's arrival ends this one
    third = send(jpeg.packetize_jpeg(original, max_payload=300), timestamp=18000)
    assert [depacketizer.push(p) for p in truncated] == [None] * len(truncated)
    assert reassemble(third, depacketizer) is not None
    assert depacketizer.dropped_frames == 2


def test_in_band_tables_of_length_zero_reuse_the_last_ones() -> None:
    depacketizer = JpegDepacketizer()
    original = libjpeg(gradient_image())
    reassemble(send(jpeg.packetize_jpeg(original), timestamp=0), depacketizer)
    reuse = [jpeg.decode_fragment(p) for p in jpeg.packetize_jpeg(original)]
    payloads = [f.encode() for f in [jpeg.JpegFragment(**{**reuse[0].__dict__, "tables": ()})]]
    payloads += [f.encode() for f in reuse[1:]]
    rebuilt = reassemble(send(payloads, timestamp=9000), depacketizer)
    np.testing.assert_array_equal(jpeg.decode_pixels(rebuilt), jpeg.decode_pixels(original))
    assert reassemble(send(payloads, timestamp=0)) is None  # a fresh receiver has no tables


@pytest.mark.parametrize(
    "payload, where",
    [
        (b"\x00" * 7, "jpeg.header"),
        (bytes.fromhex("00000000 02 32 14 0f"), "jpeg.type"),
        (bytes.fromhex("00000000 81 32 14 0f"), "jpeg.type"),
        (bytes.fromhex("00000000 01 00 14 0f"), "jpeg.q"),
        (bytes.fromhex("00000000 01 32 00 0f"), "jpeg.size"),
        (bytes.fromhex("00000000 41 32 14 0f 0003"), "jpeg.restart"),
        (bytes.fromhex("00000000 01 ff 14 0f 0000"), "jpeg.qtable"),
        (bytes.fromhex("00000000 01 ff 14 0f 0000 0080") + bytes(64), "jpeg.qtable"),
        (bytes.fromhex("00000000 01 ff 14 0f 0000 0041") + bytes(65), "jpeg.qtable"),
        (bytes.fromhex("00000000 01 ff 14 0f 0000 00c0") + bytes(192), "jpeg.qtable"),
    ],
)
def test_hostile_fragments_raise_protocol_error(payload: bytes, where: str) -> None:
    with pytest.raises(ProtocolError) as caught:
        jpeg.decode_fragment(payload)
    assert caught.value.where == where


def test_undecodable_bytes_fail_with_protocol_error() -> None:
    with pytest.raises(ProtocolError):
        jpeg.decode_pixels(b"not a jpeg")


def push_all(depacketizer: JpegDepacketizer, payloads: list[bytes]) -> None:
    for packet in send(payloads):
        jpeg_bytes = depacketizer.push(packet)
        if jpeg_bytes is not None:
            jpeg.decode_pixels(jpeg_bytes)


VALID = jpeg.packetize_jpeg(libjpeg(gradient_image(64, 48), 60, *OPTIONS["restart"]), 120, q=255)


@given(data=st.binary(max_size=200))
def test_fragment_decoder_rejects_random_bytes_only_with_protocol_error(only_protocol_error, data):
    only_protocol_error(jpeg.decode_fragment, data)


@settings(deadline=None)
@given(data=st.data())
def test_depacketizer_survives_mutated_streams(only_protocol_error, mutations, data) -> None:
    payloads = [data.draw(st.sampled_from(mutations(p, data))) for p in VALID]
    only_protocol_error(lambda _: push_all(JpegDepacketizer(), payloads), b"")


# ---------------------------------------------------------------- ffmpeg as the sender

TESTSRC = ["-f", "lavfi", "-i", "testsrc=size=160x120:rate=10", "-t", "2"]
MJPEG = ["-c:v", "mjpeg", "-huffman", "default", "-pix_fmt", "yuvj420p"]  # what RFC 2435 carries


def reassemble_ffmpeg_stream(datagrams: list[bytes]) -> list[bytes]:
    depacketizer, frames = JpegDepacketizer(), []
    for datagram in datagrams:
        packet = rtp.decode_rtp(datagram)
        assert packet.payload_type == jpeg.PAYLOAD_TYPE
        frame = depacketizer.push(packet)
        if frame is not None:
            frames.append(frame)
    return frames


def scan_of(data: bytes) -> bytes:
    start = data.index(b"\xff\xda")
    return data[start + 2 + struct.unpack_from(">H", data, start + 2)[0] :]


def test_ffmpeg_mjpeg_stream_reassembles_and_decodes(ffmpeg, ffmpeg_rtp) -> None:
    frames = reassemble_ffmpeg_stream(ffmpeg_rtp(*TESTSRC, *MJPEG)[0])
    assert len(frames) == 20
    # ffmpeg's own file of the same encode: the entropy-coded data must match exactly.
    mjpeg = ffmpeg(*TESTSRC, *MJPEG, "-f", "mjpeg", "-")
    files = [b"\xff\xd8" + part for part in mjpeg.split(b"\xff\xd8")[1:]]
    assert [scan_of(f) for f in frames] == [scan_of(f) for f in files]
    # ... whose luma decodes as ffmpeg decodes it (only IDCT rounding differs) ...
    luma_theirs = np.frombuffer(
        ffmpeg("-f", "mjpeg", "-i", "-", "-f", "rawvideo", "-pix_fmt", "gray", "-", stdin=mjpeg),
        np.uint8,
    ).reshape(-1, 120, 160)
    luma_ours = np.stack([cv2.imdecode(np.frombuffer(f, np.uint8), cv2.IMREAD_GRAYSCALE)
                          for f in frames])  # fmt: skip
    assert np.abs(luma_ours.astype(int) - luma_theirs).max() <= 2
    # ... and whose colours match ffmpeg's decode and testsrc's drawing in 8x8 block means
    # (libjpeg and ffmpeg site and upsample chroma differently, so single pixels differ more).
    ours = block_means(np.stack([jpeg.decode_pixels(f) for f in frames]))
    for reference, stdin in ((["-f", "mjpeg", "-i", "-"], mjpeg), (TESTSRC, b"")):
        raw = ffmpeg(*reference, "-f", "rawvideo", "-pix_fmt", "bgr24", "-", stdin=stdin)
        theirs = block_means(np.frombuffer(raw, np.uint8).reshape(-1, 120, 160, 3))
        assert psnr(ours, theirs) > 32.0


def block_means(frames: np.ndarray) -> np.ndarray:
    return frames.reshape(-1, 15, 8, 20, 8, 3).mean(axis=(2, 4))


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(255**2 / ((a - b) ** 2).mean()))


def test_oversized_frames_are_refused() -> None:
    depacketizer = JpegDepacketizer()
    empty = [jpeg.JpegFragment(offset, 1, 50, 16, 16, b"").encode() for offset in range(4097)]
    with pytest.raises(ProtocolError, match="fragments"):
        for packet in send(empty):
            depacketizer.push(packet)
    big = jpeg.JpegFragment(0, 1, 50, 16, 16, bytes(60000)).encode()
    with pytest.raises(ProtocolError, match="bytes"):
        for sequence in range(80):
            depacketizer.push(rtp.RtpPacket(26, sequence, 18000, 1, big))
