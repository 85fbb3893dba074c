"""Fixtures for whole-system trials in network namespaces (root only; skipped otherwise)."""

import importlib.util
import sys
from pathlib import Path

import pytest


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name(f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


netlab = _load("netlab")
trial_module = _load("trial")


@pytest.fixture
def lab():
    try:
        with netlab.NetLab(host_count=4) as made:
            yield made
    except netlab.NetLabUnavailable as why:
        pytest.skip(f"no network namespaces here: {why}")


@pytest.fixture
def trial(lab, tmp_path):
    """A lab with the trial world's scene server running on host 0."""
    made = trial_module.Trial(lab, tmp_path)
    try:
        made.start_server()
        yield made
    finally:
        made.close()
