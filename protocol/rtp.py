"""RTP and RTCP (RFC 3550): packets as frozen dataclasses, and per-source reception statistics.

`decode_rtp` and `decode_rtcp` raise only `ProtocolError`. `SourceStatistics` implements the
sequence-number validation of RFC 3550 A.1, the loss figures of A.3 and the jitter of A.8.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from protocol.errors import ProtocolError

RTP_VERSION = 2
RTP_HEADER_BYTES = 12
MAX_CSRCS = 15

RTCP_SR = 200
RTCP_RR = 201
RTCP_SDES = 202
RTCP_BYE = 203
SDES_END = 0
SDES_CNAME = 1
SDES_NAME = 2
MAX_REPORT_BLOCKS = 31

_RTP_FIXED = struct.Struct(">BBHII")
_RTCP_HEADER = struct.Struct(">BBH")
_SR_INFO = struct.Struct(">IQIII")
_REPORT_BLOCK = struct.Struct(">IIIIII")


@dataclass(frozen=True)
class RtpExtension:
    """The header extension: a 16-bit profile-defined value and whole 32-bit words of data."""

    profile: int
    data: bytes = b""


@dataclass(frozen=True)
class RtpPacket:
    payload_type: int
    sequence: int
    timestamp: int
    ssrc: int
    payload: bytes = b""
    marker: bool = False
    csrcs: tuple[int, ...] = ()
    extension: RtpExtension | None = None
    padding: int = 0
    """Padding octets after the payload (0 = no padding bit); the last one holds the count."""

    def encode(self) -> bytes:
        _check_range("rtp.payload_type", self.payload_type, 0x7F)
        _check_range("rtp.sequence", self.sequence, 0xFFFF)
        _check_range("rtp.timestamp", self.timestamp, 0xFFFFFFFF)
        _check_range("rtp.ssrc", self.ssrc, 0xFFFFFFFF)
        _check_range("rtp.padding", self.padding, 0xFF)
        if len(self.csrcs) > MAX_CSRCS:
            raise ValueError(f"rtp.csrcs: {len(self.csrcs)} CSRCs, at most {MAX_CSRCS} fit")
        first = (
            RTP_VERSION << 6
            | (self.padding > 0) << 5
            | (self.extension is not None) << 4
            | len(self.csrcs)
        )
        second = self.marker << 7 | self.payload_type
        parts = [_RTP_FIXED.pack(first, second, self.sequence, self.timestamp, self.ssrc)]
        parts += [struct.pack(">I", csrc) for csrc in self.csrcs]
        if self.extension is not None:
            parts.append(_encode_extension(self.extension))
        parts.append(self.payload)
        if self.padding:
            parts.append(bytes(self.padding - 1) + bytes([self.padding]))
        return b"".join(parts)


def _check_range(where: str, value: int, maximum: int) -> None:
    if not 0 <= value <= maximum:
        raise ValueError(f"{where}: {value} is outside 0..{maximum}")


def _encode_extension(extension: RtpExtension) -> bytes:
    _check_range("rtp.extension.profile", extension.profile, 0xFFFF)
    if len(extension.data) % 4:
        raise ValueError(f"rtp.extension: {len(extension.data)} data bytes, not whole words")
    return struct.pack(">HH", extension.profile, len(extension.data) // 4) + extension.data


def decode_rtp(datagram: bytes) -> RtpPacket:
    """Parse one RTP packet; ProtocolError names the field that is wrong."""
    if len(datagram) < RTP_HEADER_BYTES:
        raise ProtocolError("rtp.header", f"{len(datagram)} bytes, fewer than 12")
    first, second, sequence, timestamp, ssrc = _RTP_FIXED.unpack_from(datagram)
    if first >> 6 != RTP_VERSION:
        raise ProtocolError("rtp.version", f"version {first >> 6}, expected 2")
    end = len(datagram)
    padding = 0
    if first & 0x20:
        padding = datagram[-1]
        if padding == 0 or padding > len(datagram) - RTP_HEADER_BYTES:
            raise ProtocolError("rtp.padding", f"padding count {padding} is impossible")
        end -= padding
    pos = RTP_HEADER_BYTES + 4 * (first & 0x0F)
    if pos > end:
        raise ProtocolError("rtp.csrc", f"{first & 0x0F} CSRCs do not fit in {end} bytes")
    csrcs = struct.unpack_from(f">{first & 0x0F}I", datagram, RTP_HEADER_BYTES)
    extension = None
    if first & 0x10:
        if pos + 4 > end:
            raise ProtocolError("rtp.extension", "extension header runs past the packet")
        profile, words = struct.unpack_from(">HH", datagram, pos)
        if pos + 4 + 4 * words > end:
            raise ProtocolError("rtp.extension", f"{words} extension words run past the packet")
        extension = RtpExtension(profile, bytes(datagram[pos + 4 : pos + 4 + 4 * words]))
        pos += 4 + 4 * words
    return RtpPacket(
        payload_type=second & 0x7F,
        sequence=sequence,
        timestamp=timestamp,
        ssrc=ssrc,
        payload=bytes(datagram[pos:end]),
        marker=bool(second & 0x80),
        csrcs=csrcs,
        extension=extension,
        padding=padding,
    )


def packetize_frame(
    payloads: Sequence[bytes], payload_type: int, ssrc: int, first_sequence: int, timestamp: int
) -> list[RtpPacket]:
    """One frame's RTP packets: shared timestamp, consecutive sequence numbers, last marked."""
    return [
        RtpPacket(
            payload_type=payload_type,
            sequence=(first_sequence + i) & 0xFFFF,
            timestamp=timestamp & 0xFFFFFFFF,
            ssrc=ssrc,
            payload=payload,
            marker=i == len(payloads) - 1,
        )
        for i, payload in enumerate(payloads)
    ]


# ---------------------------------------------------------------- RTCP


@dataclass(frozen=True)
class ReportBlock:
    """One reception report block (RFC 3550 6.4.1)."""

    ssrc: int
    fraction_lost: int
    """Fraction lost since the last report, in 1/256 units."""
    cumulative_lost: int
    """Signed 24 bits: duplicates can make it negative."""
    highest_sequence: int
    """Extended highest sequence number received (cycles << 16 | max_seq)."""
    jitter: int
    last_sr: int
    """Middle 32 bits of the NTP timestamp of the last SR received, 0 if none."""
    delay_since_last_sr: int
    """In 1/65536 s."""

    def encode(self) -> bytes:
        if not -(1 << 23) <= self.cumulative_lost < 1 << 23:
            raise ValueError(f"rtcp.report.cumulative_lost {self.cumulative_lost} not 24-bit")
        _check_range("rtcp.report.fraction_lost", self.fraction_lost, 0xFF)
        lost = self.fraction_lost << 24 | (self.cumulative_lost & 0xFFFFFF)
        return _REPORT_BLOCK.pack(
            self.ssrc,
            lost,
            self.highest_sequence,
            self.jitter,
            self.last_sr,
            self.delay_since_last_sr,
        )


@dataclass(frozen=True)
class SenderReport:
    ssrc: int
    ntp_timestamp: int
    """64-bit NTP time: seconds since 1900 << 32 | fraction."""
    rtp_timestamp: int
    packet_count: int
    octet_count: int
    reports: tuple[ReportBlock, ...] = ()

    def encode(self) -> bytes:
        info = _SR_INFO.pack(
            self.ssrc, self.ntp_timestamp, self.rtp_timestamp, self.packet_count, self.octet_count
        )
        return _rtcp_packet(RTCP_SR, len(self.reports), info + _blocks(self.reports))


@dataclass(frozen=True)
class ReceiverReport:
    ssrc: int
    reports: tuple[ReportBlock, ...] = ()

    def encode(self) -> bytes:
        body = struct.pack(">I", self.ssrc) + _blocks(self.reports)
        return _rtcp_packet(RTCP_RR, len(self.reports), body)


@dataclass(frozen=True)
class SdesItem:
    kind: int
    """SDES_CNAME, SDES_NAME, ... (1..255)."""
    value: bytes


@dataclass(frozen=True)
class SdesChunk:
    ssrc: int
    items: tuple[SdesItem, ...] = ()

    def encode(self) -> bytes:
        out = bytearray(struct.pack(">I", self.ssrc))
        for item in self.items:
            _check_range("rtcp.sdes.kind", item.kind - 1, 254)
            _check_range("rtcp.sdes.length", len(item.value), 255)
            out += bytes([item.kind, len(item.value)]) + item.value
        out += bytes(4 - len(out) % 4)  # one to four zero octets: the end item plus padding
        return bytes(out)


@dataclass(frozen=True)
class SourceDescription:
    chunks: tuple[SdesChunk, ...] = ()

    def encode(self) -> bytes:
        body = b"".join(chunk.encode() for chunk in self.chunks)
        return _rtcp_packet(RTCP_SDES, len(self.chunks), body)


@dataclass(frozen=True)
class Goodbye:
    ssrcs: tuple[int, ...]
    reason: bytes = b""

    def encode(self) -> bytes:
        body = b"".join(struct.pack(">I", ssrc) for ssrc in self.ssrcs)
        if self.reason:
            _check_range("rtcp.bye.reason", len(self.reason), 255)
            reason = bytes([len(self.reason)]) + self.reason
            body += reason + bytes(-len(reason) % 4)
        return _rtcp_packet(RTCP_BYE, len(self.ssrcs), body)


RtcpPacket = SenderReport | ReceiverReport | SourceDescription | Goodbye


def sdes_cname(ssrc: int, cname: str, name: str | None = None) -> SourceDescription:
    """An SDES packet with the CNAME (and NAME, if given) of one source."""
    items = [SdesItem(SDES_CNAME, cname.encode())]
    if name is not None:
        items.append(SdesItem(SDES_NAME, name.encode()))
    return SourceDescription((SdesChunk(ssrc, tuple(items)),))


def _rtcp_packet(packet_type: int, count: int, body: bytes) -> bytes:
    _check_range("rtcp.count", count, MAX_REPORT_BLOCKS)
    return _RTCP_HEADER.pack(RTP_VERSION << 6 | count, packet_type, len(body) // 4) + body


def _blocks(reports: Iterable[ReportBlock]) -> bytes:
    return b"".join(block.encode() for block in reports)


def encode_rtcp(packets: Sequence[RtcpPacket]) -> bytes:
    """A compound RTCP packet; RFC 3550 wants it to start with an SR or RR."""
    return b"".join(packet.encode() for packet in packets)


def decode_rtcp(datagram: bytes) -> tuple[RtcpPacket, ...]:
    """Parse a compound RTCP packet (RFC 3550 A.2 checks); unknown packet types are skipped."""
    packets: list[RtcpPacket] = []
    pos = 0
    if len(datagram) < 4:
        raise ProtocolError("rtcp.header", f"{len(datagram)} bytes, fewer than 4")
    while pos < len(datagram):
        if pos + 4 > len(datagram):
            raise ProtocolError("rtcp.header", f"{len(datagram) - pos} stray bytes at {pos}")
        first, packet_type, words = _RTCP_HEADER.unpack_from(datagram, pos)
        end = pos + 4 + 4 * words
        if first >> 6 != RTP_VERSION:
            raise ProtocolError("rtcp.version", f"version {first >> 6} at byte {pos}")
        if end > len(datagram):
            raise ProtocolError("rtcp.length", f"packet at byte {pos} runs past the datagram")
        if not packets and packet_type not in (RTCP_SR, RTCP_RR):
            raise ProtocolError("rtcp.compound", f"starts with type {packet_type}, not SR/RR")
        body_end = end
        if first & 0x20:
            if end != len(datagram):
                raise ProtocolError("rtcp.padding", "padding on a packet that is not the last")
            padding = datagram[end - 1]
            if padding == 0 or padding > 4 * words:
                raise ProtocolError("rtcp.padding", f"padding count {padding} is impossible")
            body_end -= padding
        parsed = _decode_one(packet_type, first & 0x1F, datagram[pos + 4 : body_end])
        if parsed is not None:
            packets.append(parsed)
        pos = end
    return tuple(packets)


def _decode_one(packet_type: int, count: int, body: bytes) -> RtcpPacket | None:
    if packet_type == RTCP_SR:
        return _decode_sender_report(count, body)
    if packet_type == RTCP_RR:
        return _decode_receiver_report(count, body)
    if packet_type == RTCP_SDES:
        return _decode_sdes(count, body)
    if packet_type == RTCP_BYE:
        return _decode_bye(count, body)
    return None


def _decode_sender_report(count: int, body: bytes) -> SenderReport:
    if len(body) < 24 + 24 * count:
        raise ProtocolError("rtcp.sr", f"{len(body)} bytes cannot hold {count} report blocks")
    ssrc, ntp, rtp_timestamp, packets, octets = _SR_INFO.unpack_from(body)
    reports = _decode_blocks(body, 24, count)
    return SenderReport(ssrc, ntp, rtp_timestamp, packets, octets, reports)


def _decode_receiver_report(count: int, body: bytes) -> ReceiverReport:
    if len(body) < 4 + 24 * count:
        raise ProtocolError("rtcp.rr", f"{len(body)} bytes cannot hold {count} report blocks")
    return ReceiverReport(struct.unpack_from(">I", body)[0], _decode_blocks(body, 4, count))


def _decode_blocks(body: bytes, start: int, count: int) -> tuple[ReportBlock, ...]:
    blocks = []
    for i in range(count):
        ssrc, lost, highest, jitter, last_sr, delay = _REPORT_BLOCK.unpack_from(
            body, start + 24 * i
        )
        cumulative = lost & 0xFFFFFF
        cumulative -= (cumulative & 0x800000) << 1
        blocks.append(ReportBlock(ssrc, lost >> 24, cumulative, highest, jitter, last_sr, delay))
    return tuple(blocks)


def _decode_sdes(count: int, body: bytes) -> SourceDescription:
    chunks = []
    pos = 0
    for _ in range(count):
        if pos + 4 > len(body):
            raise ProtocolError("rtcp.sdes", f"chunk {len(chunks)} runs past the packet")
        ssrc = struct.unpack_from(">I", body, pos)[0]
        pos += 4
        items = []
        while True:
            if pos >= len(body):
                raise ProtocolError("rtcp.sdes", f"chunk for SSRC {ssrc:#x} has no end item")
            kind = body[pos]
            if kind == SDES_END:
                pos += 4 - pos % 4  # the end item and the padding to the next word
                break
            if pos + 2 > len(body) or pos + 2 + body[pos + 1] > len(body):
                raise ProtocolError("rtcp.sdes", f"item at byte {pos} runs past the packet")
            items.append(SdesItem(kind, bytes(body[pos + 2 : pos + 2 + body[pos + 1]])))
            pos += 2 + body[pos + 1]
        chunks.append(SdesChunk(ssrc, tuple(items)))
    return SourceDescription(tuple(chunks))


def _decode_bye(count: int, body: bytes) -> Goodbye:
    if len(body) < 4 * count:
        raise ProtocolError("rtcp.bye", f"{len(body)} bytes cannot hold {count} SSRCs")
    ssrcs = struct.unpack_from(f">{count}I", body)
    reason = b""
    if len(body) > 4 * count:
        length = body[4 * count]
        if 4 * count + 1 + length > len(body):
            raise ProtocolError("rtcp.bye", f"reason of {length} bytes runs past the packet")
        reason = bytes(body[4 * count + 1 : 4 * count + 1 + length])
    return Goodbye(ssrcs, reason)


# ---------------------------------------------------------------- reception statistics

MAX_DROPOUT = 3000
MAX_MISORDER = 100
MIN_SEQUENTIAL = 2
_SEQ_MOD = 1 << 16


@dataclass
class SourceStatistics:
    """Reception statistics of one source (RFC 3550 A.1, A.3, A.8); feed it every packet.

    Arrival times are in the stream's RTP timestamp units, read by the caller. As in A.1, a
    new source is valid only after MIN_SEQUENTIAL packets in sequence.
    """

    max_seq: int = 0
    cycles: int = 0
    base_seq: int = 0
    bad_seq: int = _SEQ_MOD + 1
    probation: int = MIN_SEQUENTIAL
    received: int = 0
    expected_prior: int = 0
    received_prior: int = 0
    jitter: float = 0.0
    _started: bool = field(default=False, repr=False)
    _transit: int | None = field(default=None, repr=False)

    def _restart(self, sequence: int) -> None:
        self.base_seq = sequence
        self.max_seq = sequence
        self.bad_seq = _SEQ_MOD + 1
        self.cycles = 0
        self.received = 0
        self.received_prior = 0
        self.expected_prior = 0

    def update(self, sequence: int, rtp_timestamp: int, arrival: int) -> bool:
        """Count one packet; False if A.1 says it is not (yet) valid and should be dropped."""
        if not self._started:
            self._restart(sequence)
            self.max_seq = (sequence - 1) % _SEQ_MOD
            self._started = True
        if not self._update_sequence(sequence):
            return False
        self._update_jitter(rtp_timestamp, arrival)
        return True

    def _update_sequence(self, sequence: int) -> bool:
        delta = (sequence - self.max_seq) % _SEQ_MOD
        if self.probation:
            if sequence == (self.max_seq + 1) % _SEQ_MOD:
                self.probation -= 1
                self.max_seq = sequence
                if self.probation == 0:
                    self._restart(sequence)
                    self.received += 1
                    return True
            else:
                self.probation = MIN_SEQUENTIAL - 1
                self.max_seq = sequence
            return False
        if delta < MAX_DROPOUT:
            if sequence < self.max_seq:
                self.cycles += _SEQ_MOD
            self.max_seq = sequence
        elif delta <= _SEQ_MOD - MAX_MISORDER:
            if sequence == self.bad_seq:
                self._restart(sequence)  # the source restarted: resync on two in a row
            else:
                self.bad_seq = (sequence + 1) % _SEQ_MOD
                return False
        self.received += 1
        return True

    def _update_jitter(self, rtp_timestamp: int, arrival: int) -> None:
        transit = arrival - rtp_timestamp
        if self._transit is not None:
            change = (transit - self._transit + (1 << 31)) % (1 << 32) - (1 << 31)
            self.jitter += (abs(change) - self.jitter) / 16
        self._transit = transit

    @property
    def extended_max(self) -> int:
        return self.cycles + self.max_seq

    @property
    def expected(self) -> int:
        return self.extended_max - self.base_seq + 1

    @property
    def cumulative_lost(self) -> int:
        """Expected minus received, clamped to the 24-bit signed field."""
        return max(-(1 << 23), min((1 << 23) - 1, self.expected - self.received))

    def report_block(
        self, ssrc: int, last_sr: int = 0, delay_since_last_sr: int = 0
    ) -> ReportBlock:
        """A report block for this source; updates the per-interval counters (A.3)."""
        expected_interval = self.expected - self.expected_prior
        received_interval = self.received - self.received_prior
        self.expected_prior = self.expected
        self.received_prior = self.received
        lost_interval = expected_interval - received_interval
        fraction = 0
        if expected_interval > 0 and lost_interval > 0:
            fraction = (lost_interval << 8) // expected_interval
        return ReportBlock(
            ssrc=ssrc,
            fraction_lost=min(fraction, 255),
            cumulative_lost=self.cumulative_lost,
            highest_sequence=self.extended_max & 0xFFFFFFFF,
            jitter=int(self.jitter),
            last_sr=last_sr,
            delay_since_last_sr=delay_since_last_sr,
        )


def ntp_middle(ntp_timestamp: int) -> int:
    """The middle 32 bits of a 64-bit NTP timestamp, as an RR's LSR field carries it."""
    return (ntp_timestamp >> 16) & 0xFFFFFFFF
