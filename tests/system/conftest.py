"""Fixtures for whole-system trials in network namespaces (root only; skipped otherwise)."""

import importlib.util
import sys
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location("netlab", Path(__file__).with_name("netlab.py"))
netlab = importlib.util.module_from_spec(_spec)
sys.modules["netlab"] = netlab
_spec.loader.exec_module(netlab)


@pytest.fixture
def lab():
    try:
        with netlab.NetLab(host_count=4) as made:
            yield made
    except netlab.NetLabUnavailable as why:
        pytest.skip(f"no network namespaces here: {why}")
