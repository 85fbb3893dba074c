"""The spatial mixer: every participant's decoded audio into one stereo stream.

Per 20 ms block, each source gets a left/right gain from the spatial model and the wall
occlusion, and the gains ramp linearly from the previous block's, so nothing clicks when
someone steps behind a wall. Mixing is two matrix products (the constant part and the ramp),
which numpy hands to BLAS.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from client.audio.occlusion import path_transmission, wall_transmission
from client.audio.spatial import Listener, SpatialModel, source_gains
from worlds.compiled import CompiledWorld


@dataclass(frozen=True, eq=False)
class Sources:
    """Where the sources are this block: slot ids (stable per participant) and poses."""

    slots: np.ndarray  # int
    x: np.ndarray
    y: np.ndarray
    facing_x: np.ndarray
    facing_y: np.ndarray


class SpatialMixer:
    def __init__(
        self,
        model: SpatialModel | None = None,
        compiled: CompiledWorld | None = None,
        frame_samples: int = 160,
        capacity: int = 64,
    ) -> None:
        self.model = model or SpatialModel()
        self.frame_samples = frame_samples
        self._ramp = np.linspace(0, 1, frame_samples, endpoint=False, dtype=np.float32)
        self._previous = np.zeros((capacity, 2), np.float32)
        self._known = np.zeros(capacity, bool)
        self.set_world(compiled)

    def set_world(self, compiled: CompiledWorld | None) -> None:
        """Adopt a (possibly edited) world: doors opened or closed change transmission."""
        self._compiled = compiled
        self._transmission = None if compiled is None else wall_transmission(compiled)

    def gains(self, listener: Listener, sources: Sources) -> np.ndarray:
        """Target (n, 2) gains: pan, distance and directivity, times occlusion."""
        gains = source_gains(
            self.model, listener, sources.x, sources.y, sources.facing_x, sources.facing_y
        )
        if self._compiled is not None and len(sources.x):
            occlusion = path_transmission(
                self._compiled, self._transmission, listener.x, listener.y, sources.x, sources.y
            )
            gains *= occlusion[:, None]
        return gains.astype(np.float32)

    def mix(self, listener: Listener, sources: Sources, frames: np.ndarray) -> np.ndarray:
        """Mix (n, frame_samples) mono frames into a (frame_samples, 2) stereo block."""
        self._grow(int(sources.slots.max(initial=-1)) + 1)
        target = self.gains(listener, sources)
        slots = sources.slots
        # A source heard for the first time starts at its target: no fade-in from silence.
        fresh = ~self._known[slots]
        self._previous[slots[fresh]] = target[fresh]
        self._known[slots] = True
        start = self._previous[slots]
        frames = np.asarray(frames, np.float32)
        out = frames.T @ start + (frames * self._ramp).T @ (target - start)
        self._previous[slots] = target
        return out

    def forget(self, slot: int) -> None:
        """A participant left: its slot may be reused by someone else."""
        self._known[slot] = False

    def _grow(self, needed: int) -> None:
        if needed > len(self._known):
            size = max(needed, 2 * len(self._known))
            self._previous = np.resize(self._previous, (size, 2))
            self._known = np.concatenate([self._known, np.zeros(size - len(self._known), bool)])
