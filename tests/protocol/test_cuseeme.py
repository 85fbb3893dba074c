"""CU-SeeMe video: the historical vectors, lossless round trips, hostile payloads, replenishment."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from protocol import cuseeme, rtp
from protocol.cuseeme import CuSeeMeCanvas, CuSeeMeEncoder
from protocol.errors import ProtocolError

VECTORS = json.loads(
    (Path(__file__).parents[2] / "protocol" / "vectors" / "cuseeme.json").read_text()
)


def pixels_of(rows: list[str]) -> np.ndarray:
    return np.array([[int(digit, 16) for digit in row] for row in rows], np.uint8)


@pytest.mark.parametrize("vector", VECTORS["encode"], ids=lambda v: v["bytes"][:24])
def test_encoder_reproduces_historical_bytes(vector: dict) -> None:
    square = cuseeme.encode_square(pixels_of(vector["pixels"]), vector["square_id"])
    assert square.hex() == vector["bytes"]


@pytest.mark.parametrize("vector", VECTORS["decode"], ids=lambda v: v["payload"][:24])
def test_decoder_reproduces_historical_pixels(vector: dict) -> None:
    squares = cuseeme.decode_payload(bytes.fromhex(vector["payload"]))
    assert squares.frame_type == cuseeme.FRAME_TYPE_SMALL
    assert squares.square_ids.tolist() == [vector["square_id"]]
    np.testing.assert_array_equal(squares.pixels[0], pixels_of(vector["pixels"]))


def test_worked_example_from_the_format_description() -> None:
    rows = ["88888888", "99999999", "9A9A9A9A", "AAAA8888",
            "2468ACEF", "02468ACD", "2457ABDF", "10346ABC"]  # fmt: skip
    expected = bytes.fromhex("0015 7459 0D2F 55 EE44 2468ACEF C9 C939")
    assert cuseeme.encode_square(pixels_of(rows), 21) == expected
    canvas = CuSeeMeCanvas()
    canvas.apply(b"\x00\x01" + expected)
    np.testing.assert_array_equal(canvas.image[8:16, 8:16], pixels_of(rows))  # x=1, y=1


def test_row_arithmetic_wraps_across_nibbles() -> None:
    # P = 0x0000000E, R = 0x22222230: R - P = 0x22222222, code 1 with no data.
    square = pixels_of(["0000000E", "22222230"] + ["22222230"] * 6)
    encoded = cuseeme.encode_square(square, 0)
    assert encoded[2] & 0x0F == 1  # row 1's code
    np.testing.assert_array_equal(cuseeme.decode_payload(b"\x00\x01" + encoded).pixels[0], square)


frames = st.sampled_from([cuseeme.FRAME_TYPE_SMALL, cuseeme.FRAME_TYPE_LARGE]).flatmap(
    lambda t: hnp.arrays(np.uint8, cuseeme.FRAME_SIZES[t], elements=st.integers(0, 15))
)


@settings(max_examples=40, deadline=None)
@given(frames)
def test_whole_frame_round_trip_is_lossless(image: np.ndarray) -> None:
    canvas = CuSeeMeCanvas(cuseeme.frame_type_for(image.shape))
    canvas.apply(cuseeme.encode_squares(image))
    np.testing.assert_array_equal(canvas.image, image)


@settings(max_examples=40, deadline=None)
@given(frames, st.data())
def test_segmented_round_trip(image: np.ndarray, data: st.DataObject) -> None:
    mask = data.draw(hnp.arrays(np.bool_, image.shape))
    encoder = CuSeeMeEncoder(cuseeme.frame_type_for(image.shape))
    canvas = CuSeeMeCanvas(encoder.frame_type)
    for payload in encoder.encode(image, mask).payloads:
        canvas.apply(payload)
    assert not canvas.image[~mask].any()  # background is transparent (0)
    np.testing.assert_array_equal(canvas.image[mask], np.maximum(image[mask], 1))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 299), st.integers(0, 15), st.integers(0, 2**32 - 1))))
def test_arbitrary_smooth_and_noisy_squares(squares: list[tuple[int, int, int]]) -> None:
    """Squares mixing flat, ramp and random rows exercise every code class."""
    image = np.zeros((120, 160), np.uint8)
    for square_id, level, seed in squares:
        rng = np.random.default_rng(seed)
        y, x = divmod(square_id, 20)
        block = (level + np.arange(8)[:, None] * rng.integers(-2, 3)) % 16
        block = (block + rng.integers(0, 1 + rng.integers(0, 4), (8, 8))) % 16
        image[8 * y : 8 * y + 8, 8 * x : 8 * x + 8] = block
    ids = np.unique([s for s, _, _ in squares]).astype(np.int64)
    decoded = cuseeme.decode_payload(cuseeme.encode_squares(image, ids))
    canvas = np.zeros_like(image)
    for square_id, block in zip(decoded.square_ids, decoded.pixels, strict=True):
        y, x = divmod(int(square_id), 20)
        canvas[8 * y : 8 * y + 8, 8 * x : 8 * x + 8] = block
    np.testing.assert_array_equal(canvas, np.where(_square_mask(ids), image, 0))


def _square_mask(ids: np.ndarray) -> np.ndarray:
    mask = np.zeros(300, bool)
    mask[ids] = True
    return np.kron(mask.reshape(15, 20), np.ones((8, 8), bool))


@pytest.mark.parametrize(
    "payload, where",
    [
        (b"", "cuseeme.frame_type"),
        (b"\x00", "cuseeme.frame_type"),
        (b"\x00\x03" + bytes(6), "cuseeme.frame_type"),
        (b"\x00\x01\x01\x2c" + bytes.fromhex("77777777"), "cuseeme.square"),  # id 300
        (b"\x00\x02\x04\xb0" + bytes.fromhex("77777777"), "cuseeme.square"),  # id 1200
        (b"\x00\x01\x00\x00\x77\x77", "cuseeme.square"),  # codes truncated
        (b"\x00\x01\x00\x00\x00\x77\x77\x77\x12\x34\x56", "cuseeme.square"),  # literal cut
        (b"\x00\x01\x00\x00\x77\x77\x77\x77\x00", "cuseeme.square"),  # trailing stray byte
    ],
)
def test_hostile_payloads_raise_protocol_error(payload: bytes, where: str) -> None:
    with pytest.raises(ProtocolError) as caught:
        cuseeme.decode_payload(payload)
    assert caught.value.where == where


def test_empty_square_list_and_large_ids_are_valid() -> None:
    assert cuseeme.decode_payload(b"\x00\x01").square_ids.size == 0
    large = cuseeme.decode_payload(b"\x00\x02\x04\xaf" + bytes.fromhex("77777777"))
    assert large.square_ids.tolist() == [1199]
    assert (large.pixels == 8).all()


@given(data=st.binary(max_size=200))
def test_decoder_rejects_random_bytes_only_with_protocol_error(only_protocol_error, data) -> None:
    only_protocol_error(cuseeme.decode_payload, data)
    only_protocol_error(cuseeme.decode_payload, b"\x00\x01" + data)


@settings(deadline=None)
@given(image=frames, data=st.data())
def test_decoder_survives_mutated_payloads(only_protocol_error, mutations, image, data) -> None:
    ids = np.arange(0, cuseeme.square_count(cuseeme.frame_type_for(image.shape)), 37)
    for mutated in mutations(cuseeme.encode_squares(image, ids), data):
        only_protocol_error(cuseeme.decode_payload, mutated)


def moving_scene(frame: int) -> np.ndarray:
    """A grey ramp with a dark 16x16 block sliding right 2 pixels per frame."""
    image = np.tile((np.arange(160) // 12).astype(np.uint8), (120, 1))
    x = (2 * frame) % 140
    image[50:66, x : x + 16] = 15
    return image


def test_static_scene_sends_only_the_staggered_refresh() -> None:
    encoder = CuSeeMeEncoder(refresh_frames=10)
    image = moving_scene(0)
    assert len(encoder.encode(image).square_ids) == 300
    counts = [len(encoder.encode(image).square_ids) for _ in range(20)]
    assert counts == [30] * 20  # 300 squares / 10 frames, evenly spread
    refreshed = np.concatenate([encoder.encode(image).square_ids for _ in range(10)])
    assert sorted(refreshed.tolist()) == list(range(300))  # each square once per cycle


def test_changed_squares_are_sent_and_receiver_tracks_sender() -> None:
    encoder = CuSeeMeEncoder(tolerance=0, refresh_frames=1000)
    canvas = CuSeeMeCanvas()
    for frame in range(40):
        image = moving_scene(frame)
        for payload in encoder.encode(image).payloads:
            canvas.apply(payload)
        np.testing.assert_array_equal(canvas.image, image)


def test_tolerance_ignores_small_noise_but_not_edges() -> None:
    encoder = CuSeeMeEncoder(tolerance=24, refresh_frames=1000)
    image = moving_scene(0)
    encoder.encode(image)
    noisy = image.copy()
    noisy[::4, ::4] = np.minimum(noisy[::4, ::4] + 1, 15)  # 4 of 64 pixels per square, by 1
    assert len(encoder.encode(noisy).square_ids) == 0
    edge = noisy.copy()
    edge[0:8, 0:4] = 15  # a solid patch in square 0
    assert encoder.encode(edge).square_ids.tolist() == [0]


def test_payloads_fit_the_mtu_and_form_one_rtp_frame() -> None:
    encoder = CuSeeMeEncoder(cuseeme.FRAME_TYPE_LARGE, max_payload=500)
    image = np.random.default_rng(5).integers(0, 16, (240, 320), dtype=np.uint8)
    frame = encoder.encode(image)
    assert all(len(p) <= 500 for p in frame.payloads) and len(frame.payloads) > 50
    packets = rtp.packetize_frame(frame.payloads, cuseeme.PAYLOAD_TYPE, 9, 100, 3000)
    canvas = CuSeeMeCanvas(cuseeme.FRAME_TYPE_LARGE)
    received = [rtp.decode_rtp(p.encode()) for p in packets]
    for packet in received:
        canvas.apply(packet.payload)
    np.testing.assert_array_equal(canvas.image, image)
    assert [p.marker for p in received].count(True) == 1 and received[-1].marker
    assert {p.timestamp for p in received} == {3000}


def test_luma_mapping_is_white_zero_black_fifteen() -> None:
    levels = np.arange(16, dtype=np.uint8)
    np.testing.assert_array_equal(cuseeme.to_luma(levels), 255 - 17 * levels)
    np.testing.assert_array_equal(cuseeme.from_luma(cuseeme.to_luma(levels)), levels)


@pytest.mark.parametrize(
    "call",
    [
        lambda: cuseeme.encode_squares(np.zeros((100, 160), np.uint8)),
        lambda: cuseeme.encode_squares(np.full((120, 160), 16, np.uint8)),
        lambda: cuseeme.encode_squares(np.full((120, 160), 256, np.int32)),
        lambda: cuseeme.encode_squares(np.zeros((120, 160), np.uint8), np.array([300])),
        lambda: cuseeme.encode_square(np.zeros((8, 8), np.uint8), 1200),
        lambda: CuSeeMeEncoder().encode(np.zeros((240, 320), np.uint8)),
    ],
)
def test_encoder_refuses_bad_images_and_ids(call) -> None:
    with pytest.raises(ValueError, match=r"shape|4-bit|ids|outside|frame type"):
        call()
