"""SAP (RFC 2974) packets that announce a room's SDP, and withdraw it.

We write version 1, IPv4 origin, no authentication, no encryption, no compression, and always
the optional payload type `application/sdp`. Announcements for a group in a scope go to the
scope's highest address, port 9875: 239.255.255.255 for the admin-local 239.255.0.0/16.
Byte layout in SPEC.md, "SDP and SAP".
"""

from __future__ import annotations

import hashlib
import ipaddress
import struct
from dataclasses import dataclass

from protocol.errors import ProtocolError, check_size

SAP_PORT = 9875
SAP_VERSION = 1
PAYLOAD_TYPE = "application/sdp"
MAX_PACKET_BYTES = 1024  # RFC 2974: announcements should not exceed 1 kB
_HEADER = struct.Struct("!BBH4s")  # flags, auth length, message id hash, origin
_FLAG_IPV6, _FLAG_DELETE, _FLAG_ENCRYPTED, _FLAG_COMPRESSED = 0x10, 0x04, 0x02, 0x01
# 0x08 is reserved: RFC 2974 says senders clear it and receivers ignore it

# (scope, the announcement group for it), most specific first; RFC 2974 section 3 and RFC 2365
_SCOPES = (
    (ipaddress.IPv4Network("239.255.0.0/16"), "239.255.255.255"),
    (ipaddress.IPv4Network("239.192.0.0/14"), "239.195.255.255"),
    (ipaddress.IPv4Network("224.0.0.0/4"), "224.2.127.254"),  # global scope
)


@dataclass(frozen=True)
class SapPacket:
    origin: str  # IPv4 address of the announcer
    message_id: int  # 16-bit hash identifying this version of the payload
    payload: bytes  # the SDP, or for a deletion its o= line
    delete: bool = False


def message_id_hash(payload: bytes) -> int:
    """A 16-bit id that changes whenever the SDP does (RFC 2974 leaves the hash to us).

    Never 0: RFC 2974 reserves a zero hash for packets that carry none.
    """
    return int.from_bytes(hashlib.sha256(payload).digest()[:2], "big") or 1


def announcement(sdp: bytes, origin: str) -> SapPacket:
    return SapPacket(origin, message_id_hash(sdp), sdp)


def deletion(sdp: bytes, origin: str) -> SapPacket:
    """Withdraw an announcement: same message id, payload is its o= line (RFC 2974 s. 6)."""
    origin_line = next((line for line in sdp.split(b"\r\n") if line.startswith(b"o=")), None)
    if origin_line is None:
        raise ValueError("the SDP to withdraw has no o= line")
    return SapPacket(origin, message_id_hash(sdp), origin_line + b"\r\n", delete=True)


def announcement_group(group: str) -> str:
    """The SAP group (port 9875) that announces sessions on `group`."""
    address = ipaddress.IPv4Address(group)
    for scope, sap_group in _SCOPES:
        if address in scope:
            return sap_group
    raise ValueError(f"{group} is not a multicast group")


def encode(packet: SapPacket) -> bytes:
    flags = SAP_VERSION << 5 | (_FLAG_DELETE if packet.delete else 0)
    header = _HEADER.pack(flags, 0, packet.message_id, ipaddress.IPv4Address(packet.origin).packed)
    data = header + PAYLOAD_TYPE.encode() + b"\0" + packet.payload
    if len(data) > MAX_PACKET_BYTES:
        raise ValueError(f"SAP packet of {len(data)} bytes, at most {MAX_PACKET_BYTES}")
    return data


def decode(data: bytes) -> SapPacket:
    """Parse a SAP packet carrying SDP; raises ProtocolError for anything else."""
    check_size("sap.header", data, _HEADER.size, MAX_PACKET_BYTES)
    flags, auth_length, message_id, origin = _HEADER.unpack_from(data)
    _check_flags(flags)
    if auth_length:
        raise ProtocolError("sap.header", "authenticated packets are not supported")
    body = data[_HEADER.size :]
    if not body.startswith(b"v=0"):  # RFC 2974: the payload type may be omitted for SDP
        payload_type, nul, body = body.partition(b"\0")
        if not nul or payload_type != PAYLOAD_TYPE.encode():
            raise ProtocolError("sap.payload_type", f"{payload_type[:40]!r}, need {PAYLOAD_TYPE}")
    if not body:
        raise ProtocolError("sap.payload", "empty payload")
    address = str(ipaddress.IPv4Address(origin))
    return SapPacket(address, message_id, body, delete=bool(flags & _FLAG_DELETE))


def _check_flags(flags: int) -> None:
    if flags >> 5 != SAP_VERSION:
        raise ProtocolError("sap.header", f"version {flags >> 5}, only {SAP_VERSION} is understood")
    if flags & _FLAG_IPV6:
        raise ProtocolError("sap.header", "IPv6 origins are not supported")
    if flags & (_FLAG_ENCRYPTED | _FLAG_COMPRESSED):
        raise ProtocolError("sap.header", "encrypted or compressed payloads are not supported")
