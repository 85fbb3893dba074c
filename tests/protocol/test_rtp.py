"""RTP/RTCP against hand-written RFC 3550 vectors, round trips, fuzz, statistics, and tshark."""

from __future__ import annotations

import json
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocol import cuseeme, mulaw, rtp
from protocol.errors import ProtocolError
from protocol.pose import Pose
from protocol.rtp import (
    Goodbye,
    ReceiverReport,
    ReportBlock,
    RtpExtension,
    RtpPacket,
    SdesChunk,
    SdesItem,
    SenderReport,
    SourceDescription,
    SourceStatistics,
)

VECTORS = Path(__file__).parents[2] / "protocol" / "vectors"
RTP_VECTORS = json.loads((VECTORS / "rtp.json").read_text())
RTCP_VECTORS = json.loads((VECTORS / "rtcp.json").read_text())


def packet_from_vector(v: dict) -> RtpPacket:
    extension = v["extension"] and RtpExtension(
        v["extension"]["profile"], bytes.fromhex(v["extension"]["data"])
    )
    return RtpPacket(
        payload_type=v["payload_type"],
        sequence=v["sequence"],
        timestamp=v["timestamp"],
        ssrc=v["ssrc"],
        payload=bytes.fromhex(v["payload"]),
        marker=v["marker"],
        csrcs=tuple(v["csrcs"]),
        extension=extension,
        padding=v["padding"],
    )


def rtcp_from_vector(v: dict) -> rtp.RtcpPacket:
    if v["kind"] == "SR":
        blocks = tuple(ReportBlock(**block) for block in v["reports"])
        fields = ("ssrc", "ntp_timestamp", "rtp_timestamp", "packet_count", "octet_count")
        return SenderReport(*(v[f] for f in fields), blocks)
    if v["kind"] == "RR":
        return ReceiverReport(v["ssrc"], ())
    if v["kind"] == "SDES":
        chunks = tuple(
            SdesChunk(c["ssrc"], tuple(SdesItem(k, text.encode()) for k, text in c["items"]))
            for c in v["chunks"]
        )
        return SourceDescription(chunks)
    return Goodbye(tuple(v["ssrcs"]), v["reason"].encode())


@pytest.mark.parametrize("vector", RTP_VECTORS["packets"], ids=lambda v: v["hex"][:8])
def test_rtp_vectors_both_ways(vector: dict) -> None:
    packet = packet_from_vector(vector)
    assert packet.encode().hex() == vector["hex"]
    assert rtp.decode_rtp(bytes.fromhex(vector["hex"])) == packet


@pytest.mark.parametrize("vector", RTP_VECTORS["invalid"], ids=lambda v: v["what"])
def test_rtp_invalid_vectors_rejected(vector: dict) -> None:
    with pytest.raises(ProtocolError):
        rtp.decode_rtp(bytes.fromhex(vector["hex"]))


@pytest.mark.parametrize("vector", RTCP_VECTORS["packets"], ids=lambda v: v["kind"])
def test_rtcp_vectors_encode(vector: dict) -> None:
    assert rtcp_from_vector(vector).encode().hex() == vector["hex"]


def test_rtcp_compound_vector_both_ways() -> None:
    sr, _, sdes, bye = (rtcp_from_vector(v) for v in RTCP_VECTORS["packets"])
    compound = bytes.fromhex(RTCP_VECTORS["compound"]["hex"])
    assert rtp.encode_rtcp([sr, sdes, bye]) == compound
    assert rtp.decode_rtcp(compound) == (sr, sdes, bye)
    rr = rtcp_from_vector(RTCP_VECTORS["packets"][1])
    assert rtp.decode_rtcp(rr.encode() + sdes.encode()) == (rr, sdes)


@pytest.mark.parametrize("vector", RTCP_VECTORS["invalid"], ids=lambda v: v["what"])
def test_rtcp_invalid_vectors_rejected(vector: dict) -> None:
    with pytest.raises(ProtocolError):
        rtp.decode_rtcp(bytes.fromhex(vector["hex"]))


def test_rtcp_unknown_packet_types_are_skipped() -> None:
    rr = ReceiverReport(5)
    app = bytes.fromhex("80cc0002") + b"\x00\x00\x00\x05name"
    assert rtp.decode_rtcp(rr.encode() + app) == (rr,)


u8, u16, u32 = st.integers(0, 255), st.integers(0, 0xFFFF), st.integers(0, 0xFFFFFFFF)
rtp_packets = st.builds(
    RtpPacket,
    payload_type=st.integers(0, 127),
    sequence=u16,
    timestamp=u32,
    ssrc=u32,
    payload=st.binary(max_size=200),
    marker=st.booleans(),
    csrcs=st.lists(u32, max_size=15).map(tuple),
    extension=st.none()
    | st.builds(RtpExtension, u16, st.binary(max_size=40).map(lambda b: b[: len(b) // 4 * 4])),
    padding=u8,
)
report_blocks = st.builds(
    ReportBlock, u32, u8, st.integers(-(1 << 23), (1 << 23) - 1), u32, u32, u32, u32
)
blocks = st.lists(report_blocks, max_size=31).map(tuple)
items = st.builds(SdesItem, st.integers(1, 255), st.binary(max_size=255))
sdes = st.builds(
    SourceDescription,
    st.lists(st.builds(SdesChunk, u32, st.lists(items, max_size=4).map(tuple)), max_size=31).map(
        tuple
    ),
)
byes = st.builds(Goodbye, st.lists(u32, max_size=31).map(tuple), st.binary(max_size=255))
reports = st.builds(SenderReport, u32, st.integers(0, 2**64 - 1), u32, u32, u32, blocks) | (
    st.builds(ReceiverReport, u32, blocks)
)
compounds = st.tuples(reports, st.lists(sdes | byes | reports, max_size=4)).map(
    lambda t: (t[0], *t[1])
)


@given(rtp_packets)
def test_rtp_round_trip(packet: RtpPacket) -> None:
    assert rtp.decode_rtp(packet.encode()) == packet


@given(compounds)
def test_rtcp_round_trip(packets: tuple) -> None:
    assert rtp.decode_rtcp(rtp.encode_rtcp(packets)) == packets


@given(data=st.binary(max_size=120))
def test_decoders_reject_random_bytes_only_with_protocol_error(only_protocol_error, data: bytes):
    only_protocol_error(rtp.decode_rtp, data)
    only_protocol_error(rtp.decode_rtcp, data)


@given(packet=rtp_packets, compound=compounds, data=st.data())
def test_decoders_survive_mutated_packets(only_protocol_error, mutations, packet, compound, data):
    for mutated in mutations(packet.encode(), data):
        only_protocol_error(rtp.decode_rtp, mutated)
    for mutated in mutations(rtp.encode_rtcp(compound), data):
        only_protocol_error(rtp.decode_rtcp, mutated)


def test_packetize_frame_marks_last_and_shares_timestamp() -> None:
    packets = rtp.packetize_frame([b"a", b"b", b"c"], 96, 7, 0xFFFE, 1234)
    assert [p.sequence for p in packets] == [0xFFFE, 0xFFFF, 0]
    assert [p.marker for p in packets] == [False, False, True]
    assert {p.timestamp for p in packets} == {1234}


def feed(stats: SourceStatistics, sequences: list[int]) -> list[bool]:
    return [stats.update(seq, 160 * i, 160 * i) for i, seq in enumerate(sequences)]


def test_statistics_new_source_needs_two_in_sequence() -> None:
    stats = SourceStatistics()
    assert feed(stats, [100, 200, 201, 202]) == [False, False, True, True]
    assert stats.expected == 2 and stats.received == 2


def test_statistics_loss_across_sequence_wrap() -> None:
    stats = SourceStatistics()
    sequences = [(65530 + i) % 65536 for i in range(20) if i not in (8, 9, 15)]
    feed(stats, sequences)
    # valid from the second packet (65531) to 65549 (wrapped to 13): 19 expected, 3 missing.
    assert stats.extended_max == 65536 + 13
    assert stats.expected == 19 and stats.cumulative_lost == 3
    block = stats.report_block(0xABCD)
    assert block.fraction_lost == 3 * 256 // 19
    assert block.highest_sequence == 65536 + 13 and block.cumulative_lost == 3
    assert stats.report_block(0xABCD).fraction_lost == 0  # nothing new lost in the next interval


def test_statistics_resync_after_source_restart() -> None:
    stats = SourceStatistics()
    feed(stats, [10, 11, 12])
    assert stats.update(40000, 0, 0) is False  # a big jump is suspect ...
    assert stats.update(40001, 0, 0) is True  # ... until the next one follows it
    assert stats.base_seq == 40001 and stats.received == 1


def test_jitter_follows_rfc3550_estimator() -> None:
    stats = SourceStatistics()
    transit_delays = [0, 0, 30, 10, 50, 0, 20]
    expected = 0.0
    for i, delay in enumerate(transit_delays):
        stats.update(i, 160 * i, 160 * i + delay)
        if i >= 2:  # transit differences between valid packets only
            expected += (abs(delay - transit_delays[i - 1]) - expected) / 16
    assert stats.jitter == pytest.approx(expected)


# ---------------------------------------------------------------- tshark as the judge


def write_pcap(path: Path, datagrams: list[tuple[int, bytes]]) -> None:
    """A pcap (LINKTYPE_RAW IPv4) of UDP datagrams 127.0.0.1:40000 -> 127.0.0.1:port."""
    records = [struct.pack("<IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, 65535, 101)]
    for i, (port, payload) in enumerate(datagrams):
        udp = struct.pack(">HHHH", 40000, port, 8 + len(payload), 0) + payload
        header = struct.pack(">BBHHHBBH4s4s", 0x45, 0, 20 + len(udp), i, 0, 64, 17, 0,
                             bytes([127, 0, 0, 1]), bytes([127, 0, 0, 1]))  # fmt: skip
        words = struct.unpack(">10H", header)
        checksum = sum(words)
        checksum = ~((checksum & 0xFFFF) + (checksum >> 16)) & 0xFFFF
        ip = header[:10] + struct.pack(">H", checksum) + header[12:] + udp
        records.append(struct.pack("<IIII", 1_700_000_000, i * 20_000, len(ip), len(ip)) + ip)
    path.write_bytes(b"".join(records))


def tshark(pcap: Path, *fields: str) -> list[list[str]]:
    command = ["tshark", "-r", str(pcap), "-o", "rtp.heuristic_rtp:TRUE",
               "-o", "rtcp.heuristic_rtcp:TRUE", "-T", "fields", "-E", "separator=;"]  # fmt: skip
    for field in fields:
        command += ["-e", field]
    result = subprocess.run(command, capture_output=True, text=True, check=True, timeout=60)
    return [line.split(";") for line in result.stdout.splitlines()]


@pytest.mark.skipif(shutil.which("tshark") is None, reason="needs tshark")
def test_tshark_dissects_our_rtp_and_rtcp(tmp_path: Path) -> None:
    video = cuseeme.CuSeeMeEncoder(max_payload=1024).encode(
        np.random.default_rng(0).integers(0, 16, (120, 160), dtype=np.uint8)
    )
    assert len(video.payloads) > 3
    media = rtp.packetize_frame(video.payloads[:3], 96, 0x1234ABCD, 65534, 90_000)
    media.append(RtpPacket(0, 7, 160, 0x55, mulaw.encode(np.zeros(160)), csrcs=(1, 2), padding=4))
    media.append(RtpPacket(97, 8, 1000, 0x56, Pose((1, 2, 3), (0, 0, 1)).encode(), marker=True))
    block = ReportBlock(0x1234ABCD, 64, 3, 70000, 12, 0x7E800000, 0x8000)
    compound = rtp.encode_rtcp([
        SenderReport(0x55, 0x83AA7E80_80000000, 160, 1, 160, (block,)),
        rtp.sdes_cname(0x55, "alice@127.0.0.1", "Alice"),
        Goodbye((0x55,), b"leaving"),
    ])  # fmt: skip
    receiver = rtp.encode_rtcp([ReceiverReport(0x57, (block,)), rtp.sdes_cname(0x57, "bob@h")])
    pcap = tmp_path / "ours.pcap"
    write_pcap(pcap, [(50002, p.encode()) for p in media] + [(50003, compound), (50003, receiver)])

    rows = tshark(pcap, "rtp.seq", "rtp.p_type", "rtp.marker", "rtp.ssrc", "_ws.malformed")
    assert [r[:3] for r in rows[:5]] == [
        ["65534", "96", "0"], ["65535", "96", "0"], ["0", "96", "1"], ["7", "0", "0"],
        ["8", "97", "1"],
    ]  # fmt: skip
    assert all(r[4] == "" for r in rows)

    rtcp_fields = ("rtcp.pt", "rtcp.sdes.text", "rtcp.ssrc.fraction", "rtcp.ssrc.cum_nr",
                   "rtcp.ssrc.jitter", "_ws.malformed", "_ws.expert")  # fmt: skip
    sender_row, receiver_row = tshark(pcap, *rtcp_fields)[-2:]
    assert sender_row[0] == "200,202,203"
    assert sender_row[1] == "alice@127.0.0.1,Alice,leaving"  # BYE reason shares the field
    assert receiver_row[:2] == ["201,202", "bob@h"]
    for row in (sender_row, receiver_row):
        assert row[2:5] == ["64", "3", "12"]
        assert row[5] == "" and row[6] == ""
