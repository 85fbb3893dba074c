"""Sample worlds for the paper's applications: a museum, a mall, an office and a dungeon.

Each sample is `<name>/<name>.usda` (with its rooms layer beside it); the textures they share
are in `textures/`. `make_samples.py` generates all of it with the builder.
"""

from __future__ import annotations

from pathlib import Path

from worlds.errors import WorldError

SAMPLES_DIR = Path(__file__).resolve().parent


def list_samples() -> tuple[str, ...]:
    return tuple(
        sorted(p.parent.name for p in SAMPLES_DIR.glob("*/*.usda") if p.stem == p.parent.name)
    )


def path(name: str) -> Path:
    """The root layer of sample `name`."""
    world = SAMPLES_DIR / name / f"{name}.usda"
    if not world.is_file():
        raise WorldError(
            f"sample {name!r}", "no such sample", f"choose one of {', '.join(list_samples())}"
        )
    return world
