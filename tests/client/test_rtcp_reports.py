"""What our RTCP says (RFC 3550 6.4): per session an SR once we send, an RR before, each with a
reception block per source heard there, whose loss, highest sequence and LSR/DLSR are what
the packets we fed in imply. Packets come from the client's own encoders."""

from __future__ import annotations

import numpy as np
import pytest

from client.net.media import AUDIO, POSE, VIDEO, Datagram
from client.outgoing import Outgoing
from client.participants import ParticipantTable
from protocol import pose, rtp

GROUP = "239.255.9.1"
ADA = ("10.0.0.2", 5000)
TALK = np.full(160, 0.2, np.float32)


def _heard(table: ParticipantTable, data: bytes, offset: int, now: float) -> None:
    table.handle(Datagram(data, GROUP, offset, ADA), now)


def _by_port(packets: list[tuple[int, bytes]]) -> dict[int, tuple[rtp.RtcpPacket, ...]]:
    return {offset: rtp.decode_rtcp(data) for offset, data in packets}


@pytest.mark.parametrize("dropped", [(), (10,), (10, 11, 15)])
def test_receiver_reports_count_what_was_lost_and_echo_the_last_sender_report(dropped):
    ada, bob = Outgoing("ada"), Outgoing("bob")
    table = ParticipantTable(own_ssrc=bob.ssrc)
    sequences = []
    for i in range(20):
        packet = ada.audio_packet(TALK)
        sequences.append(rtp.decode_rtp(packet).sequence)
        if i not in dropped:
            _heard(table, packet, AUDIO, 0.02 * i)
    ada_reports = _by_port(ada.rtcp_packets(0.5, lambda session: ()))
    ada_sr = ada_reports[AUDIO + 1][0]
    assert isinstance(ada_sr, rtp.SenderReport) and ada_sr.packet_count == 20
    sent = dict(ada.rtcp_packets(3.0, lambda session: ()))  # the next interval's
    _heard(table, sent[AUDIO + 1], AUDIO + 1, 3.0)

    reports = _by_port(bob.rtcp_packets(3.25, lambda s: table.report_blocks(s, 3.25)))
    audio_report, sdes = reports[AUDIO + 1]
    assert isinstance(audio_report, rtp.ReceiverReport)  # bob has sent nothing yet
    assert isinstance(sdes, rtp.SourceDescription) and sdes.chunks[0].ssrc == bob.ssrc
    (block,) = audio_report.reports
    assert block.ssrc == ada.ssrc
    assert block.cumulative_lost == len(dropped)
    assert block.highest_sequence & 0xFFFF == sequences[-1]
    assert block.fraction_lost == (len(dropped) << 8) // (sequences[-1] - sequences[1] + 1)
    second_sr = rtp.decode_rtcp(sent[AUDIO + 1])[0]
    assert block.last_sr == rtp.ntp_middle(second_sr.ntp_timestamp)
    assert block.delay_since_last_sr == int(0.25 * 65536)
    assert reports[VIDEO + 1][0].reports == () and reports[POSE + 1][0].reports == ()


def test_a_session_we_send_on_reports_as_a_sender():
    ada = Outgoing("ada")
    ada.audio_packet(TALK)
    ada.pose_packet(pose.Pose((1.0, 2.0, 1.6), (1.0, 0.0, 0.0)), 0.0)
    reports = _by_port(ada.rtcp_packets(1.0, lambda session: ()))
    kinds = {offset: type(packets[0]) for offset, packets in reports.items()}
    assert kinds == {
        AUDIO + 1: rtp.SenderReport,
        VIDEO + 1: rtp.ReceiverReport,
        POSE + 1: rtp.SenderReport,
    }
    assert ada.rtcp_packets(1.5, lambda s: ()) == []  # within the interval: nothing
