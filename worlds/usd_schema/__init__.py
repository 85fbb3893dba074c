"""The cuvr USD schemas: codeless applied API schemas, registered as a plugin from this folder.

`generatedSchema.usda` is derived from the world model's dtypes by `schema_text()` (a test keeps
the committed file equal to it), so a column added to `worlds.model` shows up here once the file
is regenerated with `python -m worlds.usd_schema`. Every column becomes an attribute named
`cuvr:<column>` (rooms), `cuvr:walls:<column>` or `cuvr:things:<column>` (arrays, one element
per wall or thing).

`register()` must run before the first stage is opened: USD builds its schema registry once.
Importing `worlds.usd_store` does it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from worlds.model import ROOM_DTYPE, THING_DTYPE, WALL_DTYPE, empty

SCHEMA_DIR = Path(__file__).resolve().parent
SCHEMA_FILE = SCHEMA_DIR / "generatedSchema.usda"

WORLD_API = "CuvrWorldAPI"
ROOM_API = "CuvrRoomAPI"
WALLS_API = "CuvrWallsAPI"
THINGS_API = "CuvrThingsAPI"

# numpy kind+size -> USD scalar type name. USD has no 16-bit integers, so flags widen to int.
_USD_TYPES = {"i4": "int", "u2": "int", "u1": "uchar", "f4": "float", "f8": "double"}


@dataclass(frozen=True)
class Column:
    """One attribute of a schema: its USD name and type, and the model column it holds."""

    attribute: str
    usd_type: str
    column: str = ""
    fallback: object = None
    doc: str = ""


def usd_type(dtype: np.dtype) -> str:
    return _USD_TYPES[f"{dtype.kind}{dtype.itemsize}"]


def _table_columns(dtype: np.dtype, prefix: str, arrays: bool) -> tuple[Column, ...]:
    defaults = empty(dtype, 1)[0]
    columns = []
    for name in dtype.names:
        scalar = usd_type(dtype[name])
        if arrays:
            columns.append(Column(f"{prefix}{name}", f"{scalar}[]", name))
        else:
            columns.append(Column(f"{prefix}{name}", scalar, name, defaults[name].item()))
    return tuple(columns)


WORLD_COLUMNS = (
    Column("cuvr:name", "string", fallback="world", doc="The world's name."),
    Column("cuvr:version", "int", fallback=0, doc="Bumped by every edit."),
    Column("cuvr:vertices:x", "double[]", doc="Every wall end point, shared by all rooms."),
    Column("cuvr:vertices:y", "double[]"),
    Column("cuvr:textures:name", "string[]"),
    Column("cuvr:textures:path", "asset[]", doc="PNG files, relative to the world file."),
    Column("cuvr:channels:group", "string[]", doc="IPv4 multicast group of each channel."),
    Column("cuvr:channels:port", "int[]", doc="First (even) port of each channel."),
    Column("cuvr:links", "string[]", doc="Federation URLs that LINK walls lead to."),
    Column("cuvr:sources", "string[]", doc="Live video sources and exhibit media."),
)
ROOM_COLUMNS = (
    Column(
        "cuvr:name", "string", fallback="", doc="The room's name (the prim name is a safe form)."
    ),
    *_table_columns(ROOM_DTYPE, "cuvr:", arrays=False),
)
WALL_ID = Column("cuvr:walls:id", "int[]", "id", doc="Each wall's row in the world's wall table.")
WALL_COLUMNS = (WALL_ID, *_table_columns(WALL_DTYPE, "cuvr:walls:", arrays=True))
THING_COLUMNS = _table_columns(THING_DTYPE, "cuvr:things:", arrays=True)

SCHEMAS: dict[str, tuple[str, tuple[Column, ...]]] = {
    WORLD_API: ("World-wide tables: vertices, textures, channels, links, sources.", WORLD_COLUMNS),
    ROOM_API: ("A room's heights, textures, light, acoustics and channel.", ROOM_COLUMNS),
    WALLS_API: ("The walls whose front side faces this room, one array per column.", WALL_COLUMNS),
    THINGS_API: ("Spawn points, exhibits and cylinders, one array per column.", THING_COLUMNS),
}


def _attribute_text(column: Column) -> str:
    default = "" if column.fallback is None else f" = {json.dumps(column.fallback)}"
    doc = f' (\n        doc = "{column.doc}"\n    )' if column.doc else ""
    return f"    uniform {column.usd_type} {column.attribute}{default}{doc}\n"


def schema_text() -> str:
    """The contents of generatedSchema.usda, derived from the model's dtypes."""
    parts = ['#usda 1.0\n(\n    "Generated from worlds.model by python -m worlds.usd_schema."\n)\n']
    for name, (doc, columns) in SCHEMAS.items():
        body = "".join(_attribute_text(c) for c in columns)
        parts.append(f'\nclass "{name}" (\n    doc = "{doc}"\n)\n{{\n{body}}}\n')
    return "".join(parts)


_registered = False


def register() -> None:
    """Make USD know the cuvr schemas (idempotent)."""
    global _registered
    if _registered:
        return
    from pxr import Plug, Usd

    Plug.Registry().RegisterPlugins(str(SCHEMA_DIR))
    if Usd.SchemaRegistry().FindAppliedAPIPrimDefinition(ROOM_API) is None:
        raise RuntimeError(
            f"{SCHEMA_DIR}: the cuvr schemas did not register; a stage was opened before "
            "worlds.usd_schema.register() ran (import worlds.usd_store first)"
        )
    _registered = True
