"""SAP packets: round trips, fuzzing, and tshark dissecting what we put on the wire."""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocol import multicast, sap, sdp
from protocol.errors import ProtocolError

ROOM_SDP = sdp.room_sdp(sdp.RoomSession("SAP lobby", "239.255.3.4", 5004))

packets = st.builds(
    sap.SapPacket,
    origin=st.ip_addresses(v=4).map(str),
    message_id=st.integers(0, 0xFFFF),
    payload=st.binary(min_size=1, max_size=900),
    delete=st.booleans(),
)


@given(packets)
def test_packets_round_trip(packet: sap.SapPacket) -> None:
    assert sap.decode(sap.encode(packet)) == packet


def test_header_bits_follow_rfc_2974() -> None:
    raw = sap.encode(sap.announcement(ROOM_SDP, "127.0.0.1"))
    assert raw[0] == 0b0010_0000  # V=1, IPv4, announcement, clear, uncompressed
    assert raw[1] == 0  # no authentication data
    assert raw[4:8] == bytes([127, 0, 0, 1])
    assert raw[8:24] == b"application/sdp\0"
    assert raw[24:] == ROOM_SDP
    deleted = sap.encode(sap.deletion(ROOM_SDP, "127.0.0.1"))
    assert deleted[0] == 0b0010_0100 and deleted[2:4] == raw[2:4]
    assert deleted[24:] == b"o=- 1 1 IN IP4 127.0.0.1\r\n"


def test_payload_type_may_be_omitted_for_sdp() -> None:
    raw = sap.encode(sap.announcement(ROOM_SDP, "10.0.0.1"))
    assert sap.decode(raw[:8] + raw[24:]).payload == ROOM_SDP


@pytest.mark.parametrize(
    ("first_byte", "problem"),
    [(0x40, "version"), (0x30, "IPv6"), (0x22, "encrypted"), (0x21, "compressed")],
)
def test_unsupported_headers_are_refused(first_byte: int, problem: str) -> None:
    raw = sap.encode(sap.announcement(ROOM_SDP, "127.0.0.1"))
    with pytest.raises(ProtocolError, match=problem):
        sap.decode(bytes([first_byte]) + raw[1:])


def test_other_payload_types_and_authentication_are_refused() -> None:
    raw = sap.encode(sap.announcement(ROOM_SDP, "127.0.0.1"))
    with pytest.raises(ProtocolError, match="payload_type"):
        sap.decode(raw[:8] + b"text/plain\0hello")
    with pytest.raises(ProtocolError, match="authenticated"):
        sap.decode(raw[:1] + b"\x01" + raw[2:])


def test_announcement_groups_by_scope() -> None:
    assert sap.announcement_group("239.255.3.4") == "239.255.255.255"
    assert sap.announcement_group("239.193.0.1") == "239.195.255.255"
    assert sap.announcement_group("224.2.1.1") == "224.2.127.254"
    with pytest.raises(ValueError):
        sap.announcement_group("10.0.0.1")


@given(data=st.binary(max_size=1100))
def test_random_bytes_raise_only_protocol_error(data: bytes, only_protocol_error) -> None:
    only_protocol_error(sap.decode, data)


@given(packet=packets, data=st.data())
def test_mutated_packets_raise_only_protocol_error(
    packet, data, only_protocol_error, mutations
) -> None:
    for candidate in mutations(sap.encode(packet), data):
        only_protocol_error(sap.decode, candidate)


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("tshark") is None, reason="needs tshark")
def test_tshark_dissects_our_announcements_cleanly(tmp_path: Path) -> None:
    port = 40000 + int(time.time() * 1000) % 20000  # off 9875, so nobody else's SAP is caught
    capture = tmp_path / "sap.pcap"
    tshark = subprocess.Popen(
        ["tshark", "-i", "lo", "-f", f"udp dst port {port}", "-c", "2", "-w", str(capture)],
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert tshark.stderr is not None
        while "Capturing on" not in tshark.stderr.readline():
            assert tshark.poll() is None, "tshark stopped before capturing"
        time.sleep(0.3)
        with multicast.open_sender() as sender:
            for packet in (
                sap.announcement(ROOM_SDP, "127.0.0.1"),
                sap.deletion(ROOM_SDP, "127.0.0.1"),
            ):
                sender.sendto(sap.encode(packet), (sap.announcement_group("239.255.3.4"), port))
        tshark.wait(timeout=20)
    finally:
        tshark.kill()
    dissected = subprocess.run(
        ["tshark", "-r", str(capture), "-V", "-d", f"udp.port=={port},sap"],
        capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    assert dissected.count("Session Announcement Protocol") == 2
    assert "Session Description Protocol" in dissected
    assert "Session Name (s): SAP lobby" in dissected
    assert "application/sdp" in dissected
    assert "Malformed" not in dissected and "[Expert Info (Error" not in dissected


VECTORS = json.loads((Path(sap.__file__).parent / "vectors" / "sap.json").read_text())


@pytest.mark.parametrize("vector", VECTORS["valid"], ids=lambda v: f"delete={v['delete']}")
def test_valid_vectors_both_ways(vector: dict) -> None:
    packet = sap.SapPacket(
        vector["origin"], vector["message_id"], vector["payload"].encode(), vector["delete"]
    )
    raw = bytes.fromhex(vector["hex"])
    assert sap.decode(raw) == packet
    assert sap.encode(packet) == raw


@pytest.mark.parametrize("vector", VECTORS["invalid"], ids=lambda v: v["why"])
def test_invalid_vectors_are_refused(vector: dict) -> None:
    with pytest.raises(ProtocolError):
        sap.decode(bytes.fromhex(vector["hex"]))
