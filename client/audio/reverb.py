"""Optional room reverb: a Schroeder reverberator tuned from the room's size and absorption.

Sabine's formula gives the reverberation time RT60 = 0.161 V / (S a) for a room of volume V,
surface S and mean absorption a; each comb filter's feedback is set so that it decays by
60 dB in RT60.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from client.audio.jitter import SAMPLE_RATE
from worlds.compiled import CompiledWorld

# Mutually prime delays (samples at 8 kHz), after Schroeder's classic 30-45 ms combs.
COMB_DELAYS = (241, 283, 317, 359)
ALLPASS_DELAYS = (43, 17)
ALLPASS_GAIN = 0.7


@dataclass(frozen=True)
class RoomAcoustics:
    width: float
    depth: float
    height: float
    absorption: float

    @classmethod
    def of(cls, compiled: CompiledWorld, room: int) -> RoomAcoustics:
        """A room's box: its plan's bounding box, floor to ceiling, and its absorption."""
        xmin, ymin, xmax, ymax = compiled.room_bounds[room]
        row = compiled.world.rooms[room]
        height = float(row["ceiling"] - row["floor"])
        return cls(float(xmax - xmin), float(ymax - ymin), height, float(row["absorption"]))

    def rt60(self) -> float:
        volume = self.width * self.depth * self.height
        surface = 2 * (
            self.width * self.depth + self.width * self.height + self.depth * self.height
        )
        return 0.161 * volume / (surface * max(self.absorption, 0.01))


class Reverb:
    def __init__(self, acoustics: RoomAcoustics, wet: float = 0.2) -> None:
        rt60 = max(acoustics.rt60(), 0.05)
        self.wet = wet
        self._feedback = np.array(
            [10 ** (-3 * d / SAMPLE_RATE / rt60) for d in COMB_DELAYS], np.float64
        )
        self._combs = [np.zeros(d) for d in COMB_DELAYS]
        self._allpasses = [np.zeros(d) for d in ALLPASS_DELAYS]
        self._positions = np.zeros(len(COMB_DELAYS) + len(ALLPASS_DELAYS), np.int64)

    def process(self, stereo: np.ndarray) -> np.ndarray:
        """Add the room's tail to a (n, 2) block; the tail is mono, as a room's is."""
        dry = stereo.mean(axis=1).astype(np.float64)
        wet = np.zeros_like(dry)
        for i, (buffer, feedback) in enumerate(zip(self._combs, self._feedback, strict=True)):
            self._positions[i] = _comb(dry, wet, buffer, feedback, self._positions[i])
        for j, buffer in enumerate(self._allpasses):
            k = len(self._combs) + j
            self._positions[k] = _allpass(wet, buffer, ALLPASS_GAIN, self._positions[k])
        return stereo + (self.wet * wet / len(self._combs)).astype(stereo.dtype)[:, None]


@njit(cache=True, nogil=True)
def _comb(signal, out, buffer, feedback, position):
    n = buffer.shape[0]
    for i in range(signal.shape[0]):
        delayed = buffer[position]
        out[i] += delayed
        buffer[position] = signal[i] + feedback * delayed
        position = (position + 1) % n
    return position


@njit(cache=True, nogil=True)
def _allpass(signal, buffer, gain, position):
    n = buffer.shape[0]
    for i in range(signal.shape[0]):
        delayed = buffer[position]
        value = signal[i] + gain * delayed
        buffer[position] = value
        signal[i] = delayed - gain * value
        position = (position + 1) % n
    return position
