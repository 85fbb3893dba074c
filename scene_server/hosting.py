"""A hosted world: its current version (world, compiled world, chunks) and who listens to it.

A `WorldState` is immutable; an accepted edit builds the next one and swaps it in, so a stream
that is halfway through sending the old version keeps a consistent view of it.
"""

from __future__ import annotations

import asyncio
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from worlds.chunks import PackedWorld, pack_world
from worlds.compiled import CompiledWorld, compile_world
from worlds.model import World


@dataclass(frozen=True, eq=False)
class WorldState:
    """One version of a world. The caches hold what clients derive from it (chunk orders by
    pose and the encoded manifest by content coding, both as futures, and encoded chunk
    frames), so they go when the version does."""

    world: World
    compiled: CompiledWorld
    packed: PackedWorld
    version: int
    orders: dict[object, asyncio.Future] = field(default_factory=dict, repr=False)
    frames: dict[str, bytes] = field(default_factory=dict, repr=False)
    manifests: dict[str, asyncio.Future[bytes]] = field(default_factory=dict, repr=False)


def build_state(world: World, images: Mapping[str, np.ndarray], version: int) -> WorldState:
    compiled = compile_world(world, images)
    return WorldState(world, compiled, pack_world(compiled), version)


@dataclass(eq=False)
class HostedWorld:
    """One world the server serves. `lock` orders its edits; `listeners` get its updates."""

    id: str
    source: Path
    images: Mapping[str, np.ndarray]
    state: WorldState
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    listeners: set[asyncio.Queue] = field(default_factory=set)
    edits_since_snapshot: int = 0

    def broadcast(self, update: bytes) -> None:
        """Queue an update for every stream listening; a listener that cannot keep up is
        told to resynchronise (its queue holds None) rather than slowing everyone down."""
        for queue in list(self.listeners):
            try:
                queue.put_nowait(update)
            except asyncio.QueueFull:
                self.listeners.discard(queue)
                _drop_oldest_and_mark(queue)


def _drop_oldest_and_mark(queue: asyncio.Queue) -> None:
    while not queue.empty():
        queue.get_nowait()
    queue.put_nowait(None)
