"""Whose streams to decode: prune by the visibility radius, then keep the best-ranked.

The paper keeps everyone inside the visibility radius, even behind the user, because turning
is faster than re-establishing a stream. When more people are in range than the decoder
budget allows, rank as Overte's avatar mixer does: apparent size (half-width over distance)
first, then how squarely they face us, then how long we have known them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Apparent sizes this close count as equal, so facing and age can break the tie.
SIZE_QUANTUM = 0.01


@dataclass(frozen=True, eq=False)
class Candidates:
    ids: np.ndarray  # SSRCs
    x: np.ndarray
    y: np.ndarray
    facing_x: np.ndarray
    facing_y: np.ndarray
    first_seen: np.ndarray  # seconds
    half_width: np.ndarray


def choose_decoded(
    candidates: Candidates, x: float, y: float, radius: float, budget: int | None
) -> np.ndarray:
    """The ids to decode, best-ranked first."""
    dx, dy = candidates.x - x, candidates.y - y
    distance = np.maximum(np.hypot(dx, dy), 1e-3)
    inside = distance <= radius
    apparent = np.floor(candidates.half_width / distance / SIZE_QUANTUM)
    facing_norm = np.maximum(np.hypot(candidates.facing_x, candidates.facing_y), 1e-9)
    facing = -(dx * candidates.facing_x + dy * candidates.facing_y) / (distance * facing_norm)
    # lexsort sorts by its last key first: apparent size, then facing, then age (oldest first).
    order = np.lexsort((candidates.first_seen, -facing, -apparent))
    ranked = order[inside[order]]
    if budget is not None:
        ranked = ranked[:budget]
    return candidates.ids[ranked]
