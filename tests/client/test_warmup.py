"""A fresh install has no compiled kernels: the client compiles them before it joins, so a
scripted walk's clock (a bot's, the demo's tour) is not spent waiting for the compiler.

Regression: in a fresh clone the demo's 10 s tour recorded an empty mix, its one step having
taken the whole tour to compile the renderer."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from client.audio.devices import read_wav
from tests.client.conftest import REPO

pytestmark = pytest.mark.slow
SCRIPT_S = 2.0


def _warm_up(cache: Path) -> str:
    done = subprocess.run(
        ["env", f"NUMBA_CACHE_DIR={cache}", sys.executable, "-m", "client.warmup"],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def test_warmup_module_compiles_then_loads_and_says_which(tmp_path):
    """The count comes from numba's compile events, not the time taken: a loaded machine
    once made a cached start slow enough to be reported as a compile."""
    first = re.search(r"kernels ready in [\d.]+ s \((\d+) compiled", _warm_up(tmp_path / "c"))
    assert first and int(first[1]) > 0
    assert any((tmp_path / "c").rglob("*.nbi")), "numba wrote no cache index"
    assert "(0 compiled, the rest cached)" in _warm_up(tmp_path / "c")


def test_a_cold_kernel_cache_costs_the_walk_none_of_its_time(server, client, tmp_path):
    mix = tmp_path / "mix.wav"
    cold = ("env", f"NUMBA_CACHE_DIR={tmp_path / 'cold'}")
    walker = client(server.url, "warmup", "cold", [{"wait": SCRIPT_S}], "--no-video", "--no-audio",
                    "--audio-out", str(mix), prefix=cold)  # fmt: skip
    output = walker.finish(timeout=300)
    assert re.search(r"cuvr-client: compiled [1-9]\d* renderer and mixer kernels", output)
    seconds = len(read_wav(mix)) / 8000
    assert SCRIPT_S * 0.8 <= seconds <= SCRIPT_S + 2.0, f"the mix holds {seconds:.2f} s"
