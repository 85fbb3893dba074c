"""Whether two worlds hold the same data, column by column: what a lossless round trip keeps."""

from __future__ import annotations

import numpy as np

from worlds.model import World

TABLES = ("vertices", "walls", "rooms", "things")
FIELDS = ("room_names", "textures", "channels", "links", "sources", "name", "version", "extras")


def world_differences(a: World, b: World) -> list[str]:
    """One line per difference; empty when the worlds are equal in every column."""
    differences = []
    for table in TABLES:
        left, right = getattr(a, table), getattr(b, table)
        if len(left) != len(right):
            differences.append(f"{table}: {len(left)} rows vs {len(right)}")
            continue
        for column in left.dtype.names:
            differ = left[column] != right[column]
            if left[column].dtype.kind == "f":  # a NaN kept is a NaN round-tripped
                differ &= ~(np.isnan(left[column]) & np.isnan(right[column]))
            rows = np.flatnonzero(differ)
            if len(rows):
                differences.append(f"{table}.{column}: {len(rows)} rows differ, first {rows[0]}")
    for name in FIELDS:
        if getattr(a, name) != getattr(b, name):
            differences.append(f"{name} differ")
    return differences
