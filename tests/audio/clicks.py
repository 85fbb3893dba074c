"""The click criterion the audio tests share.

A played sine steps at most by its amplitude times 2*pi*f/rate from one sample to the next.
Concealment joins frames continuously, so concealed loss stays within twice that; a hard cut
to silence (an underrun) steps by up to the amplitude, far beyond it.
"""

from __future__ import annotations

import numpy as np

RATE = 8000


def steepest_sine_step(amplitude: float, frequency: float) -> float:
    return amplitude * 2 * np.pi * frequency / RATE


def assert_no_clicks(signal: np.ndarray, amplitude: float, frequency: float) -> None:
    steps = np.abs(np.diff(signal))
    limit = 2 * steepest_sine_step(amplitude, frequency)
    worst = int(np.argmax(steps))
    assert steps[worst] < limit, (
        f"a click: the signal steps by {steps[worst]:.4f} at sample {worst} "
        f"({worst / RATE:.3f} s), past {limit:.4f}, twice the sine's steepest natural step"
    )
