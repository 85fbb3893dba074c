"""`python -m tools.demo` (`make demo`): import a Freedoom map, validate it, draw its map.

Each step runs the real `cuvr-world` subcommand. Steps whose modules this build does not have
yet are skipped with a note; without the Doom importer the demo maps a sample world instead.
Everything goes to `out/demo/` (or the folder given as the first argument).
"""

from __future__ import annotations

import importlib.util
import sys
import time
from pathlib import Path

from tools.world_cli import EXIT_INVALID, EXIT_OK
from tools.world_cli import main as world_cli
from worlds import samples

FREEDOOM = Path("/usr/share/games/doom/freedoom2.wad")
DEMO_MAP = "MAP01"


def _have(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ImportError:
        return False


def _step(title: str, argv: list[str], allowed=(EXIT_OK,)) -> bool:
    print(f"\n== {title}: cuvr-world {' '.join(argv)}", flush=True)
    started = time.perf_counter()
    code = world_cli(argv)
    print(f"   ({time.perf_counter() - started:.1f} s, exit {code})", flush=True)
    return code in allowed


def _world(out: Path) -> Path | None:
    """Import the Freedoom map when we can, else fall back to a sample world."""
    if not _have("worlds.doom"):
        print("worlds.doom is not in this build yet: using the museum sample instead")
    elif not FREEDOOM.is_file():
        print(f"{FREEDOOM} is missing (Debian package freedoom): using the museum sample")
    else:
        world = out / DEMO_MAP.lower() / f"{DEMO_MAP.lower()}.usda"
        argv = ["import-doom", str(FREEDOOM), DEMO_MAP, "-o", str(world)]
        return world if _step(f"import Freedoom {DEMO_MAP}", argv) else None
    return samples.path("museum")


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    out = Path(args[0] if args else "out/demo").resolve()
    out.mkdir(parents=True, exist_ok=True)
    world = _world(out)
    if world is None:
        return 1
    if _have("worlds.validate"):
        _step("validate", ["validate", str(world)], allowed=(EXIT_OK, EXIT_INVALID))
    else:
        print("worlds.validate is not in this build yet: skipping validation")
    png, svg = out / f"{world.stem}-map.png", out / f"{world.stem}-map.svg"
    if not _step("map", ["map", str(world), str(png), str(svg)]):
        return 1
    print(f"\nDemo output is in {out}:\n  world  {world}\n  map    {png}\n         {svg}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
