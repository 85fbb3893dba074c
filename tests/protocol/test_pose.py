"""Pose payload vectors, round trips, fuzz, and dead reckoning on both ends."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocol import pose
from protocol.errors import ProtocolError
from protocol.pose import Pose, RemotePose, SendPolicy

VECTORS = json.loads((Path(__file__).parents[2] / "protocol/vectors/pose.json").read_text())


def pose_of(v: dict) -> Pose:
    return Pose(tuple(v["position"]), tuple(v["facing"]), tuple(v["velocity"]),
                v["room_id"], v["world_version"], v["flags"])  # fmt: skip


@pytest.mark.parametrize("vector", VECTORS["payloads"], ids=lambda v: v["hex"][:8])
def test_pose_vectors_both_ways(vector: dict) -> None:
    assert pose_of(vector).encode().hex() == vector["hex"]
    assert pose.decode_pose(bytes.fromhex(vector["hex"])) == pose_of(vector)


def test_flags_read_from_the_vector() -> None:
    decoded = pose.decode_pose(bytes.fromhex(VECTORS["payloads"][0]["hex"]))
    assert (decoded.segmented, decoded.lurker, decoded.has_video) == (True, False, True)


@pytest.mark.parametrize("vector", VECTORS["invalid"], ids=lambda v: v["what"])
def test_invalid_pose_vectors_rejected(vector: dict) -> None:
    with pytest.raises(ProtocolError):
        pose.decode_pose(bytes.fromhex(vector["hex"]))


f32 = st.floats(-1e6, 1e6, width=32)
vectors3 = st.tuples(f32, f32, f32)
facings = vectors3.filter(lambda v: math.hypot(*v) > 0)
poses = st.builds(Pose, vectors3, facings, vectors3, st.integers(0, 2**32 - 1),
                  st.integers(0, 2**32 - 1), st.integers(0, 7))  # fmt: skip


@given(poses)
def test_pose_round_trip(value: Pose) -> None:
    assert len(value.encode()) == pose.POSE_BYTES
    assert pose.decode_pose(value.encode()) == value


@given(data=st.binary(max_size=64))
def test_decoder_rejects_random_bytes_only_with_protocol_error(only_protocol_error, data) -> None:
    only_protocol_error(pose.decode_pose, data)


@given(value=poses, data=st.data())
def test_decoder_survives_mutated_payloads(only_protocol_error, mutations, value, data) -> None:
    for mutated in mutations(value.encode(), data):
        only_protocol_error(pose.decode_pose, mutated)


WALKER = Pose((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (1.0, 0.0, 0.0), room_id=3)


def test_no_send_while_dead_reckoning_holds() -> None:
    policy = SendPolicy()
    assert policy.should_send(None, 0.0, WALKER, 0.0)
    on_track = replace(WALKER, position=(2.05, 0.0, 0.0))  # 5 cm off the extrapolation
    assert not policy.should_send(WALKER, 0.0, on_track, 2.0)


def test_send_when_position_error_passes_ten_centimetres() -> None:
    policy = SendPolicy()
    stopped = replace(WALKER, position=(0.09, 0.0, 0.0), velocity=(0.0, 0.0, 0.0))
    assert not policy.should_send(WALKER, 0.0, stopped, 0.09)  # predicted 0.09, at 0.09
    assert policy.should_send(WALKER, 0.0, stopped, 0.2)  # predicted 0.2, still at 0.09


def test_send_when_turned_past_three_degrees() -> None:
    policy = SendPolicy()

    def turned(degrees: float) -> Pose:
        angle = math.radians(degrees)
        return replace(WALKER, position=(1.0, 0, 0), facing=(math.cos(angle), math.sin(angle), 0))

    assert not policy.should_send(WALKER, 0.0, turned(2.9), 1.0)
    assert policy.should_send(WALKER, 0.0, turned(3.1), 1.0)


def test_heartbeat_and_state_changes_force_a_send() -> None:
    policy = SendPolicy()
    still = replace(WALKER, velocity=(0.0, 0.0, 0.0))
    assert not policy.should_send(still, 10.0, still, 14.9)
    assert policy.should_send(still, 10.0, still, 15.0)
    assert policy.should_send(still, 10.0, replace(still, room_id=4), 10.1)
    assert policy.should_send(still, 10.0, replace(still, flags=pose.FLAG_LURKER), 10.1)


def test_receiver_extrapolates_and_times_out() -> None:
    remote = RemotePose(WALKER, heard_at=100.0)
    assert remote.position_at(101.5) == pytest.approx((1.5, 0.0, 0.0))
    assert not remote.timed_out(100.0 + 2.4 * pose.HEARTBEAT_S)
    assert remote.timed_out(100.0 + 2.4 * pose.HEARTBEAT_S + 0.01)
    later = remote.heard(replace(WALKER, position=(5.0, 0.0, 0.0)), 105.0)
    assert later.position_at(106.0) == pytest.approx((6.0, 0.0, 0.0))
    assert not later.timed_out(110.0)


def test_sender_and_receiver_agree_within_threshold_on_a_curved_walk() -> None:
    """Simulate 20 s of walking a circle at 50 Hz: the receiver never strays past 0.1 m."""
    policy = SendPolicy()
    last_sent, sent_at, remote, sends = None, 0.0, None, 0
    for step in range(1000):
        now = step * 0.02
        angle = now * 0.5
        current = Pose((3 * math.cos(angle), 3 * math.sin(angle), 0.0),
                       (-math.sin(angle), math.cos(angle), 0.0),
                       (-1.5 * math.sin(angle), 1.5 * math.cos(angle), 0.0))  # fmt: skip
        if policy.should_send(last_sent, sent_at, current, now):
            last_sent, sent_at, sends = current, now, sends + 1
            remote = RemotePose(pose.decode_pose(current.encode()), now)
        assert math.dist(remote.position_at(now), current.position) <= 0.1 + 1e-5
    assert 10 < sends < 500  # far fewer than the 1000 samples, more than heartbeats alone
