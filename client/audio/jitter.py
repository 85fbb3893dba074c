"""An adaptive playout buffer per participant, with loss concealment.

Packets arrive out of order, late or not at all; the speaker wants one 20 ms frame every
20 ms. Samples are placed by RTP timestamp on a grid of 20 ms frames, so packets of any length
play whole: cuvr sends 160 samples a packet, stock ffmpeg 1,024. The buffer delays playout by
a target that follows the measured interarrival jitter (RFC 3550's estimator) and the packet
length, conceals a missing frame by playing the previous one time-reversed (which joins it
without a step) and fading, and cross-fades back into real audio, so loss sounds like a smear
rather than a click. Time is passed in; nothing here reads a clock.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

SAMPLE_RATE = 8000


@dataclass(frozen=True)
class JitterConfig:
    frame_samples: int = 160
    min_delay: float = 0.04
    max_delay: float = 0.40
    jitter_multiple: float = 3.0  # target delay = one frame + this many jitters
    conceal_fade: float = 0.6  # amplitude kept per successive concealed frame
    max_concealed: int = 5  # frames, or one packet if longer; then silence (a pause)
    crossfade_samples: int = 32
    capacity_frames: int = 50  # bounds memory against a flood of future sequence numbers
    # Packets whose longest length sets the delay and concealment: one odd long packet (or
    # a sender that changed its packet size) stops costing latency once this many have come.
    packet_window: int = 50


@dataclass(frozen=True)
class JitterStats:
    received: int
    late: int
    duplicates: int
    concealed: int
    dropped_for_latency: int
    depth_frames: int
    target_delay: float
    jitter: float


@dataclass
class _Frame:
    samples: np.ndarray
    filled: np.ndarray  # which samples some packet supplied


@dataclass
class _Counts:
    received: int = 0
    late: int = 0
    duplicates: int = 0
    concealed: int = 0
    dropped: int = 0


class JitterBuffer:
    def __init__(self, config: JitterConfig = JitterConfig()) -> None:
        self.config = config
        self._frames: dict[int, _Frame] = {}  # by frame index on the timestamp grid
        self._highest: int | None = None  # extended RTP timestamp
        self._origin = 0  # extended timestamp where frame 0 starts
        self._recent_lengths: deque[int] = deque(maxlen=config.packet_window)
        self._next: int | None = None
        self._playing = False
        self._first_arrival = 0.0
        self._transit: float | None = None
        self._jitter = 0.0
        self._last_out = np.zeros(config.frame_samples, np.float32)
        self._concealed_run = 0
        self._discontinuous = False  # the next real frame must be cross-faded in
        self._counts = _Counts()

    @property
    def target_delay(self) -> float:
        """One packet (it must have arrived whole) plus a few jitters, within the limits."""
        c = self.config
        packet = self._packet_samples / SAMPLE_RATE
        return float(np.clip(packet + c.jitter_multiple * self._jitter, c.min_delay, c.max_delay))

    def stats(self) -> JitterStats:
        c = self._counts
        return JitterStats(
            c.received, c.late, c.duplicates, c.concealed, c.dropped,
            len(self._frames), self.target_delay, self._jitter,
        )  # fmt: skip

    def push(self, timestamp: int, samples: np.ndarray, arrival: float) -> None:
        """Accept one packet: its RTP timestamp (8 kHz units), its decoded samples (floats in
        [-1, 1]) and when it arrived (seconds). The timestamp alone orders and places it."""
        size = self.config.frame_samples
        samples = samples[: self.config.capacity_frames * size]
        if len(samples) == 0:
            return
        start = self._extend(timestamp) - self._origin
        self._update_jitter(timestamp, arrival)
        first, last = start // size, (start + len(samples) - 1) // size
        if self._next is not None and last < self._next:
            self._counts.late += 1
            return
        if self._next is not None and first - self._next >= self.config.capacity_frames:
            return  # absurdly far ahead: hostile or a restarted sender; ignore
        was_empty = not self._frames
        lowest = first if self._next is None else max(first, self._next)
        if not self._place(start, samples, lowest, last):
            self._counts.duplicates += 1
            return
        self._recent_lengths.append(len(samples))
        self._counts.received += 1
        if not self._playing and was_empty:
            self._first_arrival = arrival

    def _place(self, start: int, samples: np.ndarray, first: int, last: int) -> bool:
        """Copy samples into frames first..last; False if every one was there already."""
        size = self.config.frame_samples
        new = False
        for index in range(first, last + 1):
            frame = self._frames.get(index)
            if frame is None:
                frame = self._frames[index] = _Frame(
                    np.zeros(size, np.float32), np.zeros(size, bool)
                )
            low, high = max(start, index * size), min(start + len(samples), (index + 1) * size)
            part = slice(low - index * size, high - index * size)
            new |= not frame.filled[part].all()
            frame.samples[part] = samples[low - start : high - start]
            frame.filled[part] = True
        return new

    def pop(self, now: float) -> np.ndarray:
        """The next 20 ms of output (call once per frame period)."""
        if not self._playing:
            if not self._frames or now - self._first_arrival < self.target_delay:
                return np.zeros(self.config.frame_samples, np.float32)
            self._playing = True
            self._next = min(self._frames)
        self._trim_excess_latency()
        frame = self._frames.pop(self._next, None)
        self._next += 1
        out = self._conceal() if frame is None else self._resume(frame)
        self._last_out = out
        return out

    def _extend(self, timestamp: int) -> int:
        """RFC 3550-style extension of the 32-bit timestamp around the highest seen so far;
        the first packet's timestamp becomes the frame grid's origin."""
        if self._highest is None:
            self._highest = self._origin = timestamp
            return timestamp
        delta = (timestamp - self._highest) & 0xFFFFFFFF
        extended = self._highest + delta if delta < 1 << 31 else self._highest + delta - (1 << 32)
        self._highest = max(self._highest, extended)
        return extended

    def _update_jitter(self, timestamp: int, arrival: float) -> None:
        transit = arrival - timestamp / SAMPLE_RATE
        if self._transit is not None:
            d = abs(transit - self._transit)
            if d < 1.0:  # a jump of a second is a timestamp reset, not jitter
                self._jitter += (d - self._jitter) / 16
        self._transit = transit

    def _trim_excess_latency(self) -> None:
        """Skip a frame when the queue has grown past the target delay by more than a packet
        and two frames: a packet just arrived legitimately adds its whole length at once, and
        the jitter estimate lags the first packets' jitter."""
        frame_seconds = self.config.frame_samples / SAMPLE_RATE
        if not self._frames:
            return
        depth = (max(self._frames) - self._next + 1) * frame_seconds
        packet_seconds = self._packet_samples / SAMPLE_RATE
        limit = self.target_delay + packet_seconds + 2 * frame_seconds
        if depth > limit and self._next in self._frames:
            del self._frames[self._next]
            self._next += 1
            self._counts.dropped += 1
            self._discontinuous = True

    def _conceal(self) -> np.ndarray:
        self._counts.concealed += 1
        self._concealed_run += 1
        self._discontinuous = True
        if self._concealed_run > self._concealment_limit():
            self._resynchronise()
            return np.zeros(self.config.frame_samples, np.float32)
        return self._continuation()

    @property
    def _packet_samples(self) -> int:
        """The longest of the recent packets, at least one frame."""
        return max(self.config.frame_samples, max(self._recent_lengths, default=0))

    def _concealment_limit(self) -> int:
        """Frames to conceal before falling silent: a lost packet of a long-packet sender
        (ffmpeg's 1,024 samples are 6.4 frames) is a loss, not a pause."""
        packet_frames = -(-self._packet_samples // self.config.frame_samples)
        return max(self.config.max_concealed, packet_frames)

    def _continuation(self) -> np.ndarray:
        """The last output played backwards, fading: it starts exactly where the last ended."""
        fade = np.linspace(1, self.config.conceal_fade, self.config.frame_samples)
        return (self._last_out[::-1] * fade).astype(np.float32)

    def _resume(self, received: _Frame) -> np.ndarray:
        frame = received.samples
        if not received.filled.all():  # part of a lost packet: smear over the hole
            frame[~received.filled] = self._continuation()[~received.filled]
        if self._discontinuous:
            n = self.config.crossfade_samples
            ramp = np.linspace(0, 1, n, dtype=np.float32)
            frame[:n] = self._continuation()[:n] * (1 - ramp) + frame[:n] * ramp
        self._concealed_run = 0
        self._discontinuous = False
        return frame

    def _resynchronise(self) -> None:
        """After a long gap, wait for the next talkspurt rather than conceal forever."""
        if not self._frames:
            self._playing = False
            self._next = None
            self._last_out = np.zeros(self.config.frame_samples, np.float32)
