"""What we send: pose (dead reckoning), segmented CU-SeeMe video, PCMU audio, and RTCP reports
(SR or RR with reception blocks, and SDES) on each session.

Each stream keeps its own RTP sequence and timestamp; one SSRC names all of them, which is how
receivers tie our streams together. Time is passed in (seconds), nothing here reads a clock.
"""

from __future__ import annotations

import math
import random
import socket
import subprocess
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from client.audio.devices import read_wav
from client.net.media import AUDIO, POSE, VIDEO
from client.video.capture import CapturedFrame, FrameSource
from client.video.segmentation import Segmenter
from protocol import cuseeme, mulaw, pose, rtp

NTP_EPOCH_OFFSET = 2_208_988_800  # seconds from 1900 to 1970
VIDEO_FPS = 10.0
RTCP_INTERVAL_S = 2.0
MAX_REPORT_BLOCKS = 31  # an SR or RR's five-bit count


@dataclass
class RtpStream:
    """One outgoing RTP session's counters."""

    ssrc: int
    payload_type: int
    clock_rate: int
    sequence: int = field(default_factory=lambda: random.getrandbits(16))
    timestamp_base: int = field(default_factory=lambda: random.getrandbits(32))
    packets: int = 0
    octets: int = 0

    def timestamp(self, now: float) -> int:
        return (self.timestamp_base + int(now * self.clock_rate)) & 0xFFFFFFFF

    def packet(
        self, payload: bytes, now: float, marker: bool = False, timestamp: int | None = None
    ) -> bytes:
        stamp = self.timestamp(now) if timestamp is None else timestamp
        data = rtp.RtpPacket(self.payload_type, self.sequence, stamp, self.ssrc, payload,
                             marker).encode()  # fmt: skip
        self.sequence = (self.sequence + 1) & 0xFFFF
        self.packets += 1
        self.octets += len(payload)
        return data

    def sender_report(
        self, now: float, blocks: tuple[rtp.ReportBlock, ...] = ()
    ) -> rtp.SenderReport:
        ntp = int((now + NTP_EPOCH_OFFSET) * (1 << 32)) & 0xFFFFFFFFFFFFFFFF
        return rtp.SenderReport(self.ssrc, ntp, self.timestamp(now), self.packets,
                                self.octets & 0xFFFFFFFF, blocks)  # fmt: skip

    def report(
        self, now: float, blocks: tuple[rtp.ReportBlock, ...]
    ) -> rtp.SenderReport | rtp.ReceiverReport:
        """An SR once this session has sent anything, an RR before (RFC 3550 6.4)."""
        blocks = blocks[:MAX_REPORT_BLOCKS]
        return (
            self.sender_report(now, blocks)
            if self.packets
            else rtp.ReceiverReport(self.ssrc, blocks)
        )


class WavVoice:
    """A voice from samples (8 kHz mono float), looped, with `gap` seconds of silence between."""

    def __init__(self, samples: np.ndarray, gap: float = 1.0, frame_samples: int = 160) -> None:
        pause = np.zeros(int(gap * mulaw.CLOCK_RATE), np.float32)
        self._samples = np.concatenate([np.asarray(samples, np.float32), pause])
        self._position = 0
        self._frame = frame_samples

    def block(self) -> np.ndarray:
        indices = (self._position + np.arange(self._frame)) % len(self._samples)
        self._position = int(indices[-1] + 1) % len(self._samples)
        return self._samples[indices]


def spoken(text: str) -> np.ndarray:
    """`text` read by espeak-ng, as 8 kHz mono float samples."""
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "speech.wav"
        try:
            subprocess.run(["espeak-ng", "-w", str(path), text], check=True, capture_output=True,
                           timeout=30)  # fmt: skip
        except (OSError, subprocess.SubprocessError) as error:
            raise RuntimeError(
                f"espeak-ng could not speak {text[:40]!r} ({error}); install espeak-ng or use --wav"
            ) from None
        return read_wav(path)


class MicVoice:
    """A PortAudio input stream (see client.audio.devices.open_input)."""

    def __init__(self, stream, frame_samples: int = 160) -> None:
        self._stream, self._frame = stream, frame_samples

    def block(self) -> np.ndarray:
        if self._stream.read_available < self._frame:
            return np.zeros(self._frame, np.float32)
        data, _ = self._stream.read(self._frame)
        return np.asarray(data[:, 0], np.float32)


@dataclass
class LocalVideo:
    """Capture, optional segmentation (once a background is captured), CU-SeeMe encoding."""

    source: FrameSource
    segmenter: Segmenter = field(default_factory=Segmenter)
    encoder: cuseeme.CuSeeMeEncoder = field(default_factory=cuseeme.CuSeeMeEncoder)
    background_wanted: bool = False
    frame: CapturedFrame | None = None
    mask: np.ndarray | None = None
    ended: bool = False
    _capture_views: list[np.ndarray] = field(default_factory=list, init=False, repr=False)

    @property
    def segmented(self) -> bool:
        return self.segmenter.background is not None

    def capture_background(self, empty_scene: np.ndarray | None = None) -> None:
        """The UI's button: the next frames (as many as the segmenter's capture_views) or
        `empty_scene` (BGR) are the empty scene."""
        if empty_scene is None:
            self.background_wanted = True
            self._capture_views.clear()
        else:
            self.segmenter.capture_background(empty_scene)

    def next_payloads(self) -> tuple[bytes, ...]:
        frame = self.source.read()
        if frame is None:
            self.ended = True
            return ()
        self.frame = frame
        if self.background_wanted:
            self._capture_views.append(frame.bgr)
            if len(self._capture_views) >= self.segmenter.config.capture_views:
                self.segmenter.capture_background_views(self._capture_views)
                self.background_wanted = False
                self._capture_views.clear()
        self.mask = self.segmenter.segment(frame.bgr) if self.segmented else None
        return self.encoder.encode(frame.grey4, self.mask).payloads


class Outgoing:
    """Our streams: call `pose_packet`, `video_packets`, `audio_packet`, `rtcp_packets`."""

    def __init__(self, name: str, ssrc: int | None = None) -> None:
        self.ssrc = random.getrandbits(32) if ssrc is None else ssrc
        self.name = name
        self.cname = f"{name}@{socket.gethostname()}"
        self.pose_stream = RtpStream(self.ssrc, pose.PAYLOAD_TYPE, pose.RTP_CLOCK_RATE)
        self.video_stream = RtpStream(self.ssrc, cuseeme.PAYLOAD_TYPE, cuseeme.RTP_CLOCK_RATE)
        self.audio_stream = RtpStream(self.ssrc, mulaw.PAYLOAD_TYPE, mulaw.CLOCK_RATE)
        self.policy = pose.SendPolicy()
        self._last_pose: pose.Pose | None = None
        self._pose_sent_at = 0.0
        self._audio_blocks = 0
        self._talking = False
        self._last_rtcp = -math.inf

    def pose_packet(self, current: pose.Pose, now: float) -> bytes | None:
        if not self.policy.should_send(self._last_pose, self._pose_sent_at, current, now):
            return None
        self._last_pose, self._pose_sent_at = current, now
        return self.pose_stream.packet(current.encode(), now)

    def video_packets(self, payloads: tuple[bytes, ...], now: float) -> list[bytes]:
        stamp = self.video_stream.timestamp(now)
        last = len(payloads) - 1
        return [self.video_stream.packet(p, now, i == last, stamp) for i, p in enumerate(payloads)]

    def audio_packet(self, samples: np.ndarray, muted: bool = False) -> bytes | None:
        """One 20 ms block; silence (or mute) sends nothing, as a talkspurt ends."""
        stamp = (self.audio_stream.timestamp_base + self._audio_blocks * len(samples)) & 0xFFFFFFFF
        self._audio_blocks += 1
        if muted or float(np.max(np.abs(samples), initial=0.0)) < 1e-3:
            self._talking = False
            return None
        marker = not self._talking
        self._talking = True
        pcm = np.clip(np.round(samples * 32767), -32768, 32767).astype(np.int16)
        return self.audio_stream.packet(mulaw.encode(pcm), 0.0, marker, stamp)

    def rtcp_packets(
        self, now: float, blocks: Callable[[int], tuple[rtp.ReportBlock, ...]]
    ) -> list[tuple[int, bytes]]:
        """Every RTCP_INTERVAL_S, one compound packet per session: (RTCP port offset, bytes),
        each our SR or RR, with `blocks(offset)` as its reception reports, then SDES."""
        if now - self._last_rtcp < RTCP_INTERVAL_S:
            return []
        self._last_rtcp = now
        sdes = rtp.sdes_cname(self.ssrc, self.cname, self.name)
        sessions = ((AUDIO, self.audio_stream), (VIDEO, self.video_stream),
                    (POSE, self.pose_stream))  # fmt: skip
        return [
            (offset + 1, rtp.encode_rtcp([stream.report(now, blocks(offset)), sdes]))
            for offset, stream in sessions
        ]

    def goodbye(self) -> bytes:
        report = self.audio_stream.sender_report(0.0)
        return rtp.encode_rtcp([report, rtp.Goodbye((self.ssrc,), b"left")])
