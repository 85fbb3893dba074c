"""Everyone we hear, keyed by SSRC: pose (dead reckoned), latest video frame, jitter buffer,
name (RTCP SDES), flags and when we last heard them.

cuvr clients use one SSRC for their audio, video and pose sessions, so one entry gathers a
participant's streams. A stock tool (ffmpeg, VLC) sends no pose and uses a separate SSRC per
stream; such entries have no pose and ride the room's cylinder.

Anyone can send to a group, so a source is believed as RFC 3550 (A.1, 8.2) says: a new SSRC
becomes a participant only after two packets in sequence on one stream, with a payload type
that stream carries, from one address (its latest packet per stream is held and used once
it is believed, so a first pose or video packet is not lost); afterwards, packets
claiming that SSRC from another address are dropped and counted as spoofed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from client.audio.jitter import JitterBuffer
from client.net.media import AUDIO, POSE, VIDEO, Datagram
from client.video.capture import FrameSize, fit_to_size, luma_from_bgr
from protocol import cuseeme, jpeg, mulaw, pose, rtp
from protocol.chat import is_chat
from protocol.errors import ProtocolError

POSELESS_TIMEOUT_S = 5.0  # a stream with no pose is gone after this much silence
PROBATION_S = 2.0  # a would-be source must send its second packet within this
MAX_CANDIDATES = 256  # bounds memory against a flood of made-up SSRCs
MAX_HELD_BYTES = 2048  # media packets fit a link MTU; a would-be source's bigger ones are not held
PAYLOAD_TYPES = {AUDIO: {mulaw.PAYLOAD_TYPE}, VIDEO: {cuseeme.PAYLOAD_TYPE, jpeg.PAYLOAD_TYPE},
                 POSE: {pose.PAYLOAD_TYPE}}  # fmt: skip


@dataclass
class Participant:
    ssrc: int
    slot: int  # stable index for the audio mixer while the participant stays
    first_heard: float
    last_heard: float
    group: str = ""  # the group their latest datagram was sent to
    name: str = ""
    remote_pose: pose.RemotePose | None = None
    frame: np.ndarray | None = None  # latest decoded 4-bit frame (0 transparent if segmented)
    frame_serial: int = 0  # bumped each time `frame` changes
    jitter: JitterBuffer = field(default_factory=JitterBuffer)
    heard_audio: float = -1.0
    address: str = ""  # where its first packets came from; others claiming it are dropped
    _missing: np.ndarray | None = field(default=None, repr=False)  # squares not had since loss
    _video_sequence: int | None = field(default=None, repr=False)
    _canvas: cuseeme.CuSeeMeCanvas | None = field(default=None, repr=False)
    _jpeg: jpeg.JpegDepacketizer | None = field(default=None, repr=False)
    _statistics: dict[int, rtp.SourceStatistics] = field(default_factory=dict, repr=False)
    # per session: the NTP middle of their last SR and when it came (for our LSR and DLSR)
    _last_sr: dict[int, tuple[int, float]] = field(default_factory=dict, repr=False)

    @property
    def flags(self) -> int:
        return self.remote_pose.pose.flags if self.remote_pose else 0

    @property
    def segmented(self) -> bool:
        return bool(self.flags & pose.FLAG_SEGMENTED)

    @property
    def has_pose(self) -> bool:
        return self.remote_pose is not None

    @property
    def label(self) -> str:
        return self.name or f"{self.ssrc:08x}"

    def position(self, now: float) -> tuple[float, float, float]:
        return self.remote_pose.position_at(now) if self.remote_pose else (0.0, 0.0, 0.0)

    def gone(self, now: float) -> bool:
        if self.remote_pose is not None:
            return self.remote_pose.timed_out(now)
        return now - self.last_heard > POSELESS_TIMEOUT_S


@dataclass(frozen=True)
class Joined:
    ssrc: int


@dataclass(frozen=True)
class Left:
    ssrc: int
    slot: int
    name: str
    reason: str


@dataclass(frozen=True)
class Renamed:
    ssrc: int
    name: str


@dataclass(frozen=True)
class FirstFrame:
    """The first video frame of this participant was decoded (join lag ends here)."""

    ssrc: int


@dataclass(frozen=True)
class VideoWhole:
    """Every square of this participant's picture has arrived since the last lost packet (or
    since the start): the picture is whole again, which conditional replenishment's refresh
    guarantees within one refresh period."""

    ssrc: int


@dataclass(frozen=True)
class VideoBroken:
    """A packet of this participant's whole picture was lost: squares may be stale now."""

    ssrc: int


TableEvent = Joined | Left | Renamed | FirstFrame | VideoWhole | VideoBroken


@dataclass
class _Candidate:
    """An SSRC heard once, not yet believed."""

    address: str
    since: float
    sequences: dict[int, int] = field(default_factory=dict)  # port offset -> last sequence
    held: dict[int, tuple[rtp.RtpPacket, Datagram]] = field(default_factory=dict)  # by offset


class _Spoofed(Exception):
    """A packet claiming a participant's SSRC from an address not theirs."""


def _grey4(bgr: np.ndarray) -> np.ndarray:
    return cuseeme.from_luma(luma_from_bgr(fit_to_size(bgr, FrameSize.SMALL)))


class ParticipantTable:
    """Feeds datagrams into participant state; `decode_video` limits whose video is decoded."""

    def __init__(self, own_ssrc: int) -> None:
        self.own_ssrc = own_ssrc
        self.participants: dict[int, Participant] = {}
        self.decode_video: set[int] | None = None  # None: decode everyone
        self.malformed = 0
        self.frames_decoded = 0
        self.spoofed = 0
        self.unvalidated = 0  # packets of sources never believed
        self._candidates: dict[int, _Candidate] = {}
        self._free_slots: list[int] = []
        self._next_slot = 0
        self._events: list[TableEvent] = []

    def take_events(self) -> list[TableEvent]:
        events, self._events = self._events, []
        return events

    def handle(self, datagram: Datagram, now: float) -> bytes | None:
        """Absorb one datagram; returns it back when it is chat (for the chat session)."""
        data = datagram.data
        if datagram.offset == POSE and is_chat(data):
            return data
        try:
            if datagram.offset % 2:
                self._on_rtcp(data, datagram, now)
            else:
                self._on_rtp(rtp.decode_rtp(data), datagram, now)
        except ProtocolError:
            self.malformed += 1
        except _Spoofed:
            self.spoofed += 1
        return None

    def forget_groups(self, groups: set[str]) -> None:
        """We left these groups: whoever was last heard on them is out of earshot now."""
        for ssrc in [s for s, p in self.participants.items() if p.group in groups]:
            self._remove(ssrc, "out of range")

    def expire(self, now: float) -> None:
        for ssrc in [s for s, p in self.participants.items() if p.gone(now)]:
            self._remove(ssrc, "timed out")
        for ssrc in [s for s, c in self._candidates.items() if now - c.since > PROBATION_S]:
            del self._candidates[ssrc]

    def _participant(self, ssrc: int, datagram: Datagram, now: float) -> Participant:
        found = self.participants.get(ssrc)
        if found is None:
            slot = self._free_slots.pop() if self._free_slots else self._allocate_slot()
            found = self.participants[ssrc] = Participant(ssrc, slot, now, now,
                                                          address=datagram.sender[0])  # fmt: skip
            self._events.append(Joined(ssrc))
            if self.decode_video is not None:
                self.decode_video.add(ssrc)  # until the budget has ranked them: join lag
        elif found.address != datagram.sender[0]:
            raise _Spoofed
        found.last_heard = now
        found.group = datagram.group
        return found

    def _allocate_slot(self) -> int:
        self._next_slot += 1
        return self._next_slot - 1

    def _remove(self, ssrc: int, reason: str) -> None:
        gone = self.participants.pop(ssrc, None)
        if gone is not None:
            self._free_slots.append(gone.slot)
            self._events.append(Left(ssrc, gone.slot, gone.label, reason))

    def _on_rtp(self, packet: rtp.RtpPacket, datagram: Datagram, now: float) -> None:
        if packet.ssrc == self.own_ssrc:
            return
        if packet.ssrc not in self.participants:
            held = self._validate(packet, datagram, now)
            if held is None:
                return
            for earlier in held:
                self._absorb(*earlier, now)
        self._absorb(packet, datagram, now)

    def _validate(
        self, packet: rtp.RtpPacket, datagram: Datagram, now: float
    ) -> list[tuple[rtp.RtpPacket, Datagram]] | None:
        """Probation for an unknown SSRC: None while not believed, else the packets held."""
        if packet.payload_type not in PAYLOAD_TYPES.get(datagram.offset, ()):
            raise ProtocolError("rtp.payload_type", f"{packet.payload_type} is not carried on "
                                f"port offset {datagram.offset}")  # fmt: skip
        address = datagram.sender[0]
        candidate = self._candidates.get(packet.ssrc)
        if candidate is None:
            if len(self._candidates) >= MAX_CANDIDATES:
                del self._candidates[next(iter(self._candidates))]  # the oldest
            candidate = self._candidates[packet.ssrc] = _Candidate(address, now)
        if candidate.address != address:
            self.unvalidated += 1
            return None
        if candidate.sequences.get(datagram.offset) == (packet.sequence - 1) & 0xFFFF:
            del self._candidates[packet.ssrc]
            return list(candidate.held.values())
        self.unvalidated += 1
        candidate.sequences[datagram.offset] = packet.sequence
        if len(datagram.data) <= MAX_HELD_BYTES:
            candidate.held[datagram.offset] = (packet, datagram)
        return None

    def _absorb(self, packet: rtp.RtpPacket, datagram: Datagram, now: float) -> None:
        who = self._participant(packet.ssrc, datagram, now)
        statistics = who._statistics.setdefault(datagram.offset, rtp.SourceStatistics())
        statistics.update(packet.sequence, packet.timestamp, int(now * 1000))
        if datagram.offset == AUDIO and packet.payload_type == mulaw.PAYLOAD_TYPE:
            samples = mulaw.decode(packet.payload).astype(np.float32) / 32768
            who.jitter.push(packet.timestamp, samples, now)
            who.heard_audio = now
        elif datagram.offset == VIDEO:
            self._on_video(who, packet)
        elif datagram.offset == POSE and packet.payload_type == pose.PAYLOAD_TYPE:
            heard = pose.decode_pose(packet.payload)
            known = who.remote_pose
            who.remote_pose = known.heard(heard, now) if known else pose.RemotePose(heard, now)

    def _on_video(self, who: Participant, packet: rtp.RtpPacket) -> None:
        wanted = self.decode_video is None or who.ssrc in self.decode_video
        if packet.payload_type == cuseeme.PAYLOAD_TYPE:
            if not wanted:
                return  # replenishment refreshes every square, so a later start catches up
            if who._canvas is None:
                who._canvas = cuseeme.CuSeeMeCanvas()
            self._track_squares(who, packet.sequence, who._canvas.apply(packet.payload))
            if packet.marker:
                self._show(who, who._canvas.image)
        elif packet.payload_type == jpeg.PAYLOAD_TYPE:
            if who._jpeg is None:
                who._jpeg = jpeg.JpegDepacketizer()
            whole = who._jpeg.push(packet)
            if whole is not None and wanted:
                self._show(who, _grey4(jpeg.decode_pixels(whole)))

    def _track_squares(self, who: Participant, sequence: int, squares) -> None:
        """After a lost packet any square may be stale; each one received is fresh again."""
        count = cuseeme.square_count(squares.frame_type)
        previous, who._video_sequence = who._video_sequence, sequence
        lost = previous is not None and sequence != (previous + 1) & 0xFFFF
        if lost and who._missing is not None and not who._missing.any():
            self._events.append(VideoBroken(who.ssrc))
        if lost or who._missing is None or len(who._missing) != count:
            who._missing = np.ones(count, bool)
        was_missing = bool(who._missing.any())
        who._missing[squares.square_ids] = False
        if was_missing and not who._missing.any():
            self._events.append(VideoWhole(who.ssrc))

    def _show(self, who: Participant, frame: np.ndarray) -> None:
        if frame.shape != (120, 160):
            frame = cv2.resize(frame, (160, 120), interpolation=cv2.INTER_AREA)
        who.frame = frame.copy()
        if who.frame_serial == 0:
            self._events.append(FirstFrame(who.ssrc))
        who.frame_serial += 1
        self.frames_decoded += 1

    def _on_rtcp(self, data: bytes, datagram: Datagram, now: float) -> None:
        for packet in rtp.decode_rtcp(data):
            if isinstance(packet, rtp.SourceDescription):
                for chunk in packet.chunks:
                    self._on_sdes(chunk, datagram, now)
            elif isinstance(packet, rtp.SenderReport) and packet.ssrc in self.participants:
                who = self.participants[packet.ssrc]
                if who.address == datagram.sender[0]:
                    session = datagram.offset - 1
                    who._last_sr[session] = (rtp.ntp_middle(packet.ntp_timestamp), now)
            elif isinstance(packet, rtp.Goodbye):
                for ssrc in packet.ssrcs:
                    who = self.participants.get(ssrc)
                    if who is not None and who.address != datagram.sender[0]:
                        raise _Spoofed  # only they may say they are leaving
                    self._remove(ssrc, "said goodbye")

    def report_blocks(self, session: int, now: float) -> tuple[rtp.ReportBlock, ...]:
        """Our reception reports on one session (a port offset), one per source heard on it."""
        blocks = []
        for who in self.participants.values():
            statistics = who._statistics.get(session)
            if statistics is None:
                continue
            last_sr, heard = who._last_sr.get(session, (0, now))
            delay = int((now - heard) * 65536) & 0xFFFFFFFF if last_sr else 0
            blocks.append(statistics.report_block(who.ssrc, last_sr, delay))
        return tuple(blocks)

    def _on_sdes(self, chunk: rtp.SdesChunk, datagram: Datagram, now: float) -> None:
        if chunk.ssrc == self.own_ssrc:
            return
        for item in chunk.items:
            if item.kind == rtp.SDES_NAME:
                who = self._participant(chunk.ssrc, datagram, now)
                name = item.value.decode("utf-8", "replace")
                if name != who.name:
                    who.name = name
                    self._events.append(Renamed(chunk.ssrc, name))
