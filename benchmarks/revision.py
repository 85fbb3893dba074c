"""Load one module of this repository as it was at a git revision, beside the current one,
so a benchmark can time old and new code in the same run."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import tempfile
from pathlib import Path
from types import ModuleType

REPO = Path(__file__).resolve().parent.parent


def module_at(rev: str, path: str) -> ModuleType:
    """`path` (e.g. "worlds/compiled.py") at `rev`, importable as old_<its stem>."""
    source = subprocess.run(
        ["git", "show", f"{rev}:{path}"], cwd=REPO, check=True, capture_output=True
    ).stdout
    name = f"old_{Path(path).stem}"
    # Kept for the module's life and removed at exit: numba writes its cache beside the
    # source when a kernel is first called, long after the import.
    folder = tempfile.TemporaryDirectory(prefix=f"{name}_")
    copy = Path(folder.name) / f"{name}.py"
    copy.write_bytes(source)
    spec = importlib.util.spec_from_file_location(name, copy)
    module = importlib.util.module_from_spec(spec)
    module.source_folder = folder
    sys.modules[name] = module  # dataclasses look their module up while defining
    spec.loader.exec_module(module)
    return module
