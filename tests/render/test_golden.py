"""Sample worlds against their golden images (regenerate with tests/render/make_goldens.py)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import cv2
import numpy as np
import pytest

from worlds import samples

HERE = Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("make_goldens", HERE / "make_goldens.py")
make_goldens = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_goldens)


@pytest.mark.parametrize("name", samples.list_samples())
def test_sample_matches_its_golden_image(name):
    golden_path = make_goldens.GOLDEN_DIR / f"{name}.png"
    if not golden_path.is_file():
        pytest.skip(f"no golden image for sample {name!r}: run tests/render/make_goldens.py")
    golden = cv2.cvtColor(cv2.imread(str(golden_path)), cv2.COLOR_BGR2RGB)
    frame = make_goldens.render_sample(name)
    difference = np.abs(frame.astype(int) - golden.astype(int)).max(axis=2)
    # Tolerate rounding drift (a texel or a row at a span edge), not a changed picture.
    assert difference.mean() <= 2.0
    assert np.mean(difference > 24) <= 0.01
