"""SDP (RFC 4566) for a room: the description ffplay, VLC and our clients join a room from.

A room's channel is one multicast group and a base port (even). Its RTP sessions sit on
even/odd pairs: audio (PCMU) on base, video (CU-SeeMe, JPEG) on base+2, pose on base+4, each
with RTCP one above. `room_sdp` writes it; `parse` reads any SDP in the subset below strictly
and `room_from_sdp` checks it has our layout. Byte-level layout in SPEC.md, "SDP and SAP".
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass

from protocol import cuseeme, jpeg, mulaw, pose
from protocol.errors import ProtocolError

MAX_SDP_BYTES = 65536

AUDIO_OFFSET, VIDEO_OFFSET, POSE_OFFSET = 0, 2, 4
PCMU_PAYLOAD_TYPE = mulaw.PAYLOAD_TYPE
CUSEEME_PAYLOAD_TYPE = cuseeme.PAYLOAD_TYPE
JPEG_PAYLOAD_TYPE = jpeg.PAYLOAD_TYPE
POSE_PAYLOAD_TYPE = pose.PAYLOAD_TYPE
CUSEEME_ENCODING = "CUSM"
POSE_ENCODING = "CUVR-POSE"

_SESSION_ORDER = "vosiuepcbtrzka"
_MEDIA_ORDER = "micbka"
_REPEATABLE = set("epbtra")
_MEDIA_KINDS = {"audio", "video", "application", "text", "message"}


@dataclass(frozen=True)
class Connection:
    address: str
    ttl: int | None = None  # present exactly when the address is multicast

    def encode(self) -> str:
        suffix = "" if self.ttl is None else f"/{self.ttl}"
        return f"IN IP4 {self.address}{suffix}"


@dataclass(frozen=True)
class RtpMap:
    payload_type: int
    encoding: str
    clock_rate: int
    channels: int | None = None

    def encode(self) -> str:
        channels = "" if self.channels is None else f"/{self.channels}"
        return f"rtpmap:{self.payload_type} {self.encoding}/{self.clock_rate}{channels}"


@dataclass(frozen=True)
class Media:
    kind: str
    port: int
    protocol: str
    formats: tuple[int, ...]
    rtpmaps: tuple[RtpMap, ...] = ()
    attributes: tuple[tuple[str, str | None], ...] = ()  # other a= lines, in order
    connection: Connection | None = None


@dataclass(frozen=True)
class SessionDescription:
    session_id: int
    session_version: int
    origin: str  # unicast IPv4 address of the announcer
    name: str
    connection: Connection | None
    media: tuple[Media, ...]
    attributes: tuple[tuple[str, str | None], ...] = ()
    username: str = "-"

    def encode(self) -> bytes:
        lines = [
            "v=0",
            f"o={self.username} {self.session_id} {self.session_version} IN IP4 {self.origin}",
            f"s={self.name}",
        ]
        if self.connection is not None:
            lines.append(f"c={self.connection.encode()}")
        lines.append("t=0 0")
        lines += [_attribute_line(name, value) for name, value in self.attributes]
        for media in self.media:
            formats = " ".join(str(f) for f in media.formats)
            lines.append(f"m={media.kind} {media.port} {media.protocol} {formats}")
            if media.connection is not None:
                lines.append(f"c={media.connection.encode()}")
            lines += [f"a={rtpmap.encode()}" for rtpmap in media.rtpmaps]
            lines += [_attribute_line(name, value) for name, value in media.attributes]
        return ("\r\n".join(lines) + "\r\n").encode("utf-8")


def _attribute_line(name: str, value: str | None) -> str:
    return f"a={name}" if value is None else f"a={name}:{value}"


# --- a room ------------------------------------------------------------------------------


@dataclass(frozen=True)
class RoomSession:
    """What a room's SDP says: where its media are and who announced it."""

    name: str
    group: str
    port: int  # base port: audio; video = port+2, pose = port+4
    ttl: int = 1
    origin: str = "127.0.0.1"
    session_id: int = 1
    session_version: int = 1

    def __post_init__(self) -> None:
        if not 1024 <= self.port <= 65530 or self.port % 2:
            raise ValueError(f"room base port {self.port} must be even and in 1024..65530")
        if not self.name or not self.name.isprintable():
            raise ValueError(f"room name {self.name!r} must be non-empty printable text")


def room_description(room: RoomSession) -> SessionDescription:
    connection = _room_connection(room.group, room.ttl)
    media = (
        Media("audio", room.port + AUDIO_OFFSET, "RTP/AVP", (PCMU_PAYLOAD_TYPE,),
              (RtpMap(PCMU_PAYLOAD_TYPE, "PCMU", 8000),), (("ptime", "20"),)),
        Media("video", room.port + VIDEO_OFFSET, "RTP/AVP",
              (CUSEEME_PAYLOAD_TYPE, JPEG_PAYLOAD_TYPE),
              (RtpMap(CUSEEME_PAYLOAD_TYPE, CUSEEME_ENCODING, 90000),
               RtpMap(JPEG_PAYLOAD_TYPE, "JPEG", 90000))),
        Media("application", room.port + POSE_OFFSET, "RTP/AVP", (POSE_PAYLOAD_TYPE,),
              (RtpMap(POSE_PAYLOAD_TYPE, POSE_ENCODING, 1000),)),
    )  # fmt: skip
    return SessionDescription(
        room.session_id, room.session_version, room.origin, room.name, connection, media,
        (("tool", "cuvr"),),
    )  # fmt: skip


def _room_connection(group: str, ttl: int) -> Connection:
    multicast = ipaddress.IPv4Address(group).is_multicast
    return Connection(group, ttl if multicast else None)


def room_sdp(room: RoomSession) -> bytes:
    return room_description(room).encode()


def room_from_sdp(data: bytes) -> RoomSession:
    """Parse an SDP and check it describes a room in our layout."""
    description = parse(data)
    where = "sdp.room"
    if len(description.media) != 3 or description.connection is None:
        raise ProtocolError(where, "a room has one session-level c= line and three m= lines")
    connection = description.connection
    base = description.media[0].port
    ttl = 1 if connection.ttl is None else connection.ttl
    try:
        expected = room_description(RoomSession(description.name, connection.address, base, ttl))
    except ValueError as error:
        raise ProtocolError(where, str(error)) from None
    for got, want in zip(description.media, expected.media, strict=True):
        if (got.kind, got.port, got.protocol, got.formats) != (
            want.kind, want.port, want.protocol, want.formats,
        ) or got.connection is not None:  # fmt: skip
            raise ProtocolError(where, f"m={got.kind} {got.port} is not the room layout")
        _check_rtpmaps(got, want)
    return RoomSession(
        description.name, connection.address, base, ttl, description.origin,
        description.session_id, description.session_version,
    )  # fmt: skip


def _check_rtpmaps(got: Media, want: Media) -> None:
    """Static payload types may go without an rtpmap (RFC 3551); dynamic ones need ours."""
    wanted = {rtpmap.payload_type: rtpmap for rtpmap in want.rtpmaps}
    present = {rtpmap.payload_type for rtpmap in got.rtpmaps}
    for rtpmap in got.rtpmaps:
        if rtpmap != wanted[rtpmap.payload_type]:
            raise ProtocolError("sdp.room", f"a=rtpmap:{rtpmap.payload_type} is not ours")
    if any(pt >= 96 and pt not in present for pt in wanted):
        raise ProtocolError("sdp.room", f"m={got.kind} lacks the rtpmap of its dynamic type")


# --- parsing -----------------------------------------------------------------------------


def parse(data: bytes) -> SessionDescription:
    """Parse SDP strictly: RFC 4566 line order, IN IP4 only, RTP/AVP formats 0..127."""
    lines = _lines(data)
    session_lines, media_blocks = _split_media(lines)
    fields = _session_fields(session_lines)
    media = tuple(_parse_media(block) for block in media_blocks)
    connection = _parse_connection(fields["c"][0]) if "c" in fields else None
    if connection is None and any(m.connection is None for m in media):
        raise ProtocolError("sdp.c", "no c= line for the session or for every m= line")
    if fields["v"] != ["0"]:
        raise ProtocolError("sdp.v", f"version {fields['v'][0]!r}, only 0 exists")
    username, session_id, session_version, origin = _parse_origin(fields["o"][0])
    for timing in fields["t"]:
        _parse_integers("sdp.t", timing, 2)
    return SessionDescription(
        session_id, session_version, origin, fields["s"][0], connection, media,
        tuple(_parse_attribute(a) for a in fields.get("a", [])), username,
    )  # fmt: skip


decode = parse


def _lines(data: bytes) -> list[tuple[str, str]]:
    if len(data) > MAX_SDP_BYTES:
        raise ProtocolError("sdp", f"{len(data)} bytes, at most {MAX_SDP_BYTES}")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as error:
        raise ProtocolError("sdp", f"not UTF-8: {error.reason}") from None
    raw = text.split("\n")
    if raw and raw[-1] == "":
        raw.pop()
    lines = []
    for number, line in enumerate(raw, 1):
        line = line.removesuffix("\r")
        if len(line) < 2 or line[1] != "=" or not ("a" <= line[0] <= "z"):
            raise ProtocolError("sdp", f"line {number} is not <type>=<value>: {line[:40]!r}")
        if any(ord(c) < 32 for c in line):
            raise ProtocolError("sdp", f"line {number} holds a control character")
        lines.append((line[0], line[2:]))
    return lines


def _split_media(lines: list[tuple[str, str]]) -> tuple[list[tuple[str, str]], list[list]]:
    blocks: list[list[tuple[str, str]]] = [[]]
    for kind, value in lines:
        if kind == "m":
            blocks.append([])
        blocks[-1].append((kind, value))
    return blocks[0], blocks[1:]


def _check_order(where: str, lines: list[tuple[str, str]], order: str) -> dict[str, list[str]]:
    fields: dict[str, list[str]] = {}
    position = 0
    for kind, value in lines:
        index = order.find(kind)
        if index < 0:
            raise ProtocolError(where, f"{kind}= line is not allowed here")
        if index < position or (kind in fields and kind not in _REPEATABLE):
            raise ProtocolError(where, f"{kind}= line out of order or repeated")
        position = index
        fields.setdefault(kind, []).append(value)
    return fields


def _session_fields(lines: list[tuple[str, str]]) -> dict[str, list[str]]:
    fields = _check_order("sdp.session", lines, _SESSION_ORDER)
    for required in "vost":
        if required not in fields:
            raise ProtocolError("sdp.session", f"missing the {required}= line")
    if lines[0][0] != "v":
        raise ProtocolError("sdp.session", "the first line must be v=")
    return fields


def _parse_integers(where: str, value: str, count: int) -> list[int]:
    parts = value.split(" ")
    if len(parts) != count or not all(p.isascii() and p.isdigit() and len(p) <= 20 for p in parts):
        raise ProtocolError(where, f"expected {count} decimal numbers, got {value[:60]!r}")
    return [int(p) for p in parts]


def _parse_ipv4(where: str, text: str) -> ipaddress.IPv4Address:
    try:
        return ipaddress.IPv4Address(text)
    except ValueError:
        raise ProtocolError(where, f"{text[:40]!r} is not an IPv4 address") from None


def _parse_origin(value: str) -> tuple[str, int, int, str]:
    parts = value.split(" ")
    if len(parts) != 6 or parts[3:5] != ["IN", "IP4"]:
        raise ProtocolError("sdp.o", "expected '<user> <id> <version> IN IP4 <address>'")
    session_id, version = _parse_integers("sdp.o", f"{parts[1]} {parts[2]}", 2)
    _parse_ipv4("sdp.o", parts[5])
    return parts[0], session_id, version, parts[5]


def _parse_connection(value: str) -> Connection:
    parts = value.split(" ")
    if len(parts) != 3 or parts[:2] != ["IN", "IP4"]:
        raise ProtocolError("sdp.c", "expected 'IN IP4 <address>[/<ttl>]'")
    address, _, ttl_text = parts[2].partition("/")
    multicast = _parse_ipv4("sdp.c", address).is_multicast
    if not multicast:
        if ttl_text:
            raise ProtocolError("sdp.c", "a unicast address takes no TTL")
        return Connection(address)
    if not (ttl_text.isascii() and ttl_text.isdigit() and int(ttl_text) <= 255):
        raise ProtocolError("sdp.c", "a multicast address needs a TTL 0..255 (and no count)")
    return Connection(address, int(ttl_text))


def _is_token(text: str) -> bool:
    return bool(text) and text.isascii() and all(c.isalnum() or c in "-_." for c in text)


def _parse_attribute(value: str) -> tuple[str, str | None]:
    name, colon, rest = value.partition(":")
    if not _is_token(name):
        raise ProtocolError("sdp.a", f"bad attribute name {name[:40]!r}")
    return name, rest if colon else None


def _parse_media(block: list[tuple[str, str]]) -> Media:
    fields = _check_order("sdp.media", block, _MEDIA_ORDER)
    parts = fields["m"][0].split(" ")
    if len(parts) < 4 or parts[0] not in _MEDIA_KINDS:
        raise ProtocolError("sdp.m", f"expected '<media> <port> RTP/AVP <formats>': {parts[:4]}")
    if parts[2] != "RTP/AVP":
        raise ProtocolError("sdp.m", f"transport {parts[2][:20]!r}, only RTP/AVP is understood")
    (port,) = _parse_integers("sdp.m", parts[1], 1)
    formats = tuple(_parse_integers("sdp.m", " ".join(parts[3:]), len(parts) - 3))
    if port > 65535 or any(f > 127 for f in formats) or len(set(formats)) != len(formats):
        raise ProtocolError("sdp.m", "port above 65535, or a payload type repeated or above 127")
    connections = [_parse_connection(c) for c in fields.get("c", [])]
    if len(connections) > 1:
        raise ProtocolError("sdp.m", "more than one c= line for one m= line")
    rtpmaps, attributes = [], []
    for name, value in (_parse_attribute(a) for a in fields.get("a", [])):
        if name == "rtpmap":
            rtpmaps.append(_parse_rtpmap(value, formats))
        else:
            attributes.append((name, value))
    if len({r.payload_type for r in rtpmaps}) != len(rtpmaps):
        raise ProtocolError("sdp.a", "two rtpmap lines for one payload type")
    connection = connections[0] if connections else None
    return Media(parts[0], port, parts[2], formats, tuple(rtpmaps), tuple(attributes), connection)


def _parse_rtpmap(value: str | None, formats: tuple[int, ...]) -> RtpMap:
    payload_text, _, encoding_text = (value or "").partition(" ")
    pieces = encoding_text.split("/")
    if not 2 <= len(pieces) <= 3 or not _is_token(pieces[0]):
        raise ProtocolError("sdp.rtpmap", f"expected '<pt> <name>/<rate>[/<channels>]': {value!r}")
    numbers = _parse_integers("sdp.rtpmap", " ".join([payload_text, *pieces[1:]]), len(pieces))
    if numbers[0] not in formats:
        raise ProtocolError("sdp.rtpmap", f"payload type {numbers[0]} is not on the m= line")
    channels = numbers[2] if len(numbers) == 3 else None
    return RtpMap(numbers[0], pieces[0], numbers[1], channels)
