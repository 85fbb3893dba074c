"""An adaptive playout buffer per participant, with loss concealment.

Packets arrive out of order, late or not at all; the speaker wants one 20 ms frame every
20 ms. The buffer delays playout by a target that follows the measured interarrival jitter
(RFC 3550's estimator), conceals a missing frame by playing the previous one time-reversed
(which joins it without a step) and fading, and cross-fades back into real audio, so loss
sounds like a smear rather than a click. Time is passed in; nothing here reads a clock.
"""

from __future__ import annotations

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
    max_concealed: int = 5  # then silence: the speaker has most likely paused
    crossfade_samples: int = 32
    capacity_frames: int = 50  # bounds memory against a flood of future sequence numbers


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
class _Counts:
    received: int = 0
    late: int = 0
    duplicates: int = 0
    concealed: int = 0
    dropped: int = 0


class JitterBuffer:
    def __init__(self, config: JitterConfig = JitterConfig()) -> None:
        self.config = config
        self._frames: dict[int, np.ndarray] = {}
        self._highest: int | None = None  # extended sequence number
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
        c = self.config
        frame = c.frame_samples / SAMPLE_RATE
        return float(np.clip(frame + c.jitter_multiple * self._jitter, c.min_delay, c.max_delay))

    def stats(self) -> JitterStats:
        c = self._counts
        return JitterStats(
            c.received, c.late, c.duplicates, c.concealed, c.dropped,
            len(self._frames), self.target_delay, self._jitter,
        )  # fmt: skip

    def push(self, sequence: int, timestamp: int, samples: np.ndarray, arrival: float) -> None:
        """Accept one packet: a 16-bit RTP sequence number, its RTP timestamp (8 kHz units),
        its decoded samples (floats in [-1, 1]) and when it arrived (seconds)."""
        extended = self._extend(sequence)
        self._update_jitter(timestamp, arrival)
        if self._next is not None and extended < self._next:
            self._counts.late += 1
            return
        if extended in self._frames:
            self._counts.duplicates += 1
            return
        if self._next is not None and extended - self._next >= self.config.capacity_frames:
            return  # absurdly far ahead: hostile or a restarted sender; ignore
        frame = np.zeros(self.config.frame_samples, np.float32)
        n = min(len(samples), len(frame))
        frame[:n] = samples[:n]
        self._frames[extended] = frame
        self._counts.received += 1
        if not self._playing and len(self._frames) == 1:
            self._first_arrival = arrival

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

    def _extend(self, sequence: int) -> int:
        """RFC 3550-style 16-bit sequence extension around the highest seen so far."""
        if self._highest is None:
            self._highest = sequence
            return sequence
        delta = (sequence - self._highest) & 0xFFFF
        extended = self._highest + delta if delta < 0x8000 else self._highest + delta - 0x10000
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
        """Skip a frame when the queue has grown two frames past the target delay."""
        frame_seconds = self.config.frame_samples / SAMPLE_RATE
        if not self._frames:
            return
        depth = (max(self._frames) - self._next + 1) * frame_seconds
        if depth > self.target_delay + 2 * frame_seconds and self._next in self._frames:
            del self._frames[self._next]
            self._next += 1
            self._counts.dropped += 1
            self._discontinuous = True

    def _conceal(self) -> np.ndarray:
        self._counts.concealed += 1
        self._concealed_run += 1
        self._discontinuous = True
        if self._concealed_run > self.config.max_concealed:
            self._resynchronise()
            return np.zeros(self.config.frame_samples, np.float32)
        return self._continuation()

    def _continuation(self) -> np.ndarray:
        """The last output played backwards, fading: it starts exactly where the last ended."""
        fade = np.linspace(1, self.config.conceal_fade, self.config.frame_samples)
        return (self._last_out[::-1] * fade).astype(np.float32)

    def _resume(self, frame: np.ndarray) -> np.ndarray:
        if self._discontinuous:
            n = self.config.crossfade_samples
            ramp = np.linspace(0, 1, n, dtype=np.float32)
            frame = frame.copy()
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
