"""G.711 µ-law: hand-worked vectors, table properties, and ffmpeg as a PCMU peer."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from protocol import mulaw, rtp

VECTORS = json.loads((Path(__file__).parents[2] / "protocol/vectors/mulaw.json").read_text())
ALL_CODES = bytes(range(256))


def check_sender_report(rtcp: list[bytes], packets: list[rtp.RtpPacket]) -> None:
    """ffmpeg's RTCP: an SR from the stream's SSRC, stamped with the wall clock."""
    reports = [p for d in rtcp for p in rtp.decode_rtcp(d) if isinstance(p, rtp.SenderReport)]
    assert reports and {r.ssrc for r in reports} == {packets[0].ssrc}
    ntp_seconds = reports[0].ntp_timestamp / 2**32 - 2_208_988_800
    assert abs(ntp_seconds - time.time()) < 60


@pytest.mark.parametrize("vector", VECTORS["encode"], ids=lambda v: str(v["sample"]))
def test_encode_vectors(vector: dict) -> None:
    assert mulaw.encode(np.array([vector["sample"]])).hex() == vector["code"]


@pytest.mark.parametrize("vector", VECTORS["decode"], ids=lambda v: v["code"])
def test_decode_vectors(vector: dict) -> None:
    assert mulaw.decode(bytes.fromhex(vector["code"])).tolist() == [vector["sample"]]


def test_decoding_is_odd_and_encoding_monotonic() -> None:
    levels = mulaw.decode(ALL_CODES).astype(np.int32)
    np.testing.assert_array_equal(levels[:128], -levels[128:])  # code c and c|0x80 mirror
    samples = np.arange(-32768, 32768)
    decoded = mulaw.decode(mulaw.encode(samples)).astype(np.int32)
    assert (np.diff(decoded) >= 0).all()
    assert len(np.unique(decoded)) == 255  # 256 codes, two of them zero


def test_every_code_survives_decode_then_encode() -> None:
    codes = np.frombuffer(ALL_CODES, np.uint8)
    again = np.frombuffer(mulaw.encode(mulaw.decode(ALL_CODES)), np.uint8)
    np.testing.assert_array_equal(again[codes != 0x7F], codes[codes != 0x7F])
    assert again[0x7F] == 0xFF  # negative zero re-encodes as zero


@given(st.binary(max_size=2000))
def test_any_bytes_decode_one_sample_each(payload: bytes) -> None:
    """Every byte string is PCMU (the decoder has no error path): one sample per byte, each
    the G.711 level of its code."""
    samples = mulaw.decode(payload)
    assert samples.dtype == np.int16 and samples.shape == (len(payload),)
    by_code = {code: int(mulaw.decode(bytes([code]))[0]) for code in set(payload)}
    assert samples.tolist() == [by_code[code] for code in payload]


@given(hnp.arrays(np.int16, st.integers(0, 400)))
def test_round_trip_error_is_within_half_a_step(samples: np.ndarray) -> None:
    x = samples.astype(np.int32)
    error = np.abs(mulaw.decode(mulaw.encode(samples)).astype(np.int32) - x)
    clipped = np.maximum(np.abs(x) - 32635, 0)
    # A step at exponent e is 8 << e and |x| + 132 >= 128 << e, so half a step <= (|x|+132)/32.
    assert (error <= (np.minimum(np.abs(x), 32635) + 132) / 32 + clipped).all()


def test_packet_constants() -> None:
    assert (mulaw.PAYLOAD_TYPE, mulaw.CLOCK_RATE, mulaw.SAMPLES_PER_PACKET) == (0, 8000, 160)


SINE = ["-f", "lavfi", "-i", "sine=frequency=440:sample_rate=8000", "-t", "2"]


def test_ffmpeg_pcmu_stream_decodes_as_ffmpeg_decodes_it(ffmpeg, ffmpeg_rtp) -> None:
    datagrams, rtcp = ffmpeg_rtp(*SINE, "-c:a", "pcm_mulaw", "-ar", "8000", "-ac", "1")
    packets = [rtp.decode_rtp(d) for d in datagrams]
    check_sender_report(rtcp, packets)
    assert {p.payload_type for p in packets} == {mulaw.PAYLOAD_TYPE}
    packets.sort(key=lambda p: p.sequence)
    assert [p.timestamp - packets[0].timestamp for p in packets[1:3]] == [
        len(packets[0].payload),
        len(packets[0].payload) + len(packets[1].payload),
    ]  # the timestamp counts 8 kHz samples
    ours = mulaw.decode(b"".join(p.payload for p in packets))
    reference = ffmpeg(*SINE, "-c:a", "pcm_mulaw", "-f", "mulaw", "-")
    theirs = np.frombuffer(
        ffmpeg("-f", "mulaw", "-ar", "8000", "-ac", "1", "-i", "-", "-f", "s16le", "-",
               stdin=reference), np.int16)  # fmt: skip
    assert len(ours) == 16000
    np.testing.assert_array_equal(ours, theirs)


def test_our_encoding_of_a_sine_matches_ffmpeg_to_one_level(ffmpeg) -> None:
    linear = np.frombuffer(ffmpeg(*SINE, "-f", "s16le", "-"), np.int16)
    theirs = np.frombuffer(ffmpeg(*SINE, "-c:a", "pcm_mulaw", "-f", "mulaw", "-"), np.uint8)
    ours = np.frombuffer(mulaw.encode(linear), np.uint8)
    rank = np.argsort(np.argsort(mulaw.DECODE_TABLE, kind="stable"), kind="stable")
    assert np.abs(rank[ours].astype(int) - rank[theirs]).max() <= 1
    assert (ours == theirs).mean() > 0.9  # ffmpeg rounds to the nearest level, G.711 by interval
