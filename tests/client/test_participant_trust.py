"""Whom the participant table believes (RFC 3550 A.1 probation and 8.2 address binding).

Regressions from the hostile-host trial (tests/system/test_hostile_host.py): random datagrams
on the room ports made a thousand phantom participants, and pose packets claiming someone's
SSRC from another host moved them. Packets here are made by the client's own encoders.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from client.net.media import AUDIO, POSE, VIDEO, Datagram
from client.outgoing import Outgoing
from client.participants import ParticipantTable
from protocol import cuseeme, pose

GROUP = "239.255.9.1"
ADA, MALLORY = ("10.0.0.2", 5000), ("10.0.0.66", 5000)


def _pose_at(x: float, y: float) -> pose.Pose:
    return pose.Pose((x, y, 1.6), (1.0, 0.0, 0.0))


def _datagram(data: bytes, offset: int, sender=ADA) -> Datagram:
    return Datagram(data, GROUP, offset, sender)


def _video(ada: Outgoing, now: float) -> list[bytes]:
    image = np.full((120, 160), 7, np.uint8)
    return ada.video_packets(cuseeme.CuSeeMeEncoder().encode(image).payloads, now)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.binary(min_size=12, max_size=300), st.sampled_from(range(6))),
                min_size=1, max_size=40))  # fmt: skip
def test_random_datagrams_make_no_participants(datagrams) -> None:
    table = ParticipantTable(own_ssrc=1)
    for data, offset in datagrams:
        table.handle(_datagram(data, offset, MALLORY), 0.0)
    table.expire(0.0)
    assert table.participants == {}


def test_two_packets_in_sequence_make_a_participant_and_what_came_before_is_kept() -> None:
    ada, table = Outgoing("ada"), ParticipantTable(own_ssrc=1)
    table.handle(_datagram(ada.pose_packet(_pose_at(4.0, 2.0), 0.0), POSE), 0.0)
    assert table.participants == {}  # one packet is not yet a source
    for packet in _video(ada, 0.1):
        table.handle(_datagram(packet, VIDEO), 0.1)
    table.handle(_datagram(ada.audio_packet(np.full(160, 0.2, np.float32)), AUDIO), 0.1)
    table.handle(_datagram(ada.audio_packet(np.full(160, 0.2, np.float32)), AUDIO), 0.12)
    who = table.participants[ada.ssrc]
    assert who.position(0.12)[:2] == (4.0, 2.0)  # the pose heard during probation
    assert who.frame is not None and np.all(who.frame == 7)  # and the video
    assert who.heard_audio == 0.12


def test_a_claimed_ssrc_from_another_address_is_dropped_and_counted() -> None:
    ada, table = Outgoing("ada"), ParticipantTable(own_ssrc=1)
    for i in range(2):
        table.handle(_datagram(ada.audio_packet(np.full(160, 0.2, np.float32)), AUDIO), i / 50)
    table.handle(_datagram(ada.pose_packet(_pose_at(4.0, 2.0), 0.1), POSE), 0.1)
    impostor = Outgoing("mallory", ssrc=ada.ssrc)
    table.handle(_datagram(impostor.pose_packet(_pose_at(0.5, 0.5), 0.2), POSE, MALLORY), 0.2)
    table.handle(_datagram(impostor.goodbye(), POSE + 1, MALLORY), 0.3)
    who = table.participants[ada.ssrc]
    assert who.position(0.3)[:2] == (4.0, 2.0)
    assert table.spoofed == 2
    table.handle(_datagram(ada.goodbye(), POSE + 1), 0.4)  # from ada herself: she leaves
    assert ada.ssrc not in table.participants


def test_a_newcomer_is_decoded_before_the_budget_has_ranked_them() -> None:
    ada, table = Outgoing("ada"), ParticipantTable(own_ssrc=1)
    table.decode_video = {12345}  # the budget's last choice, made before ada arrived
    for step, packet in enumerate(_video(ada, 0.0) + _video(ada, 0.1)):
        table.handle(_datagram(packet, VIDEO), step / 100)
    assert table.participants[ada.ssrc].frame_serial > 0
