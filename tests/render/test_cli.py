"""`cuvr-world render` and `cuvr-world flythrough` as real processes on a sample world."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

REPO = Path(__file__).resolve().parents[2]
MUSEUM = REPO / "worlds" / "samples" / "museum" / "museum.usda"


def cuvr_world(*args: str) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "tools.world_cli", *args]
    return subprocess.run(command, capture_output=True, text=True, timeout=120, cwd=REPO)


@pytest.fixture(scope="module", autouse=True)
def museum():
    if not MUSEUM.is_file():
        pytest.skip(f"sample world {MUSEUM} missing")


def test_render_writes_the_view(tmp_path):
    out = tmp_path / "view.png"
    done = cuvr_world("render", str(MUSEUM), "--at", "5,2,90", "--size", "160x120", "-o", str(out))
    assert done.returncode == 0, done.stderr
    image = cv2.imread(str(out))
    assert image.shape == (120, 160, 3)
    assert image.std() > 5  # a textured view, not a blank frame


def test_render_refuses_a_point_outside_the_world(tmp_path):
    done = cuvr_world("render", str(MUSEUM), "--at=-50,-50,0", "-o", str(tmp_path / "v.png"))
    assert done.returncode == 2
    assert "outside every room" in done.stderr and "Traceback" not in done.stderr


def test_render_refuses_a_malformed_pose(tmp_path):
    done = cuvr_world("render", str(MUSEUM), "--at", "5;2", "-o", str(tmp_path / "v.png"))
    assert done.returncode == 2 and "X,Y,YAW" in done.stderr


@pytest.mark.parametrize("fov", ["0", "-30", "180", "nan"])
def test_render_refuses_a_field_of_view_out_of_range(tmp_path, fov):
    done = cuvr_world("render", str(MUSEUM), "--at", "5,2,90", "--fov", fov, "-o",
                      str(tmp_path / "v.png"))  # fmt: skip
    assert done.returncode == 2 and "--fov" in done.stderr and "Traceback" not in done.stderr


def test_flythrough_writes_one_frame_per_tick(tmp_path):
    path = tmp_path / "path.json"
    path.write_text(json.dumps({"fps": 10, "keyframes": [[5, 2, 90, 0], [5, 6, 90, 1.5]]}))
    out = tmp_path / "walk.mp4"
    done = cuvr_world("flythrough", str(MUSEUM), "--path", str(path), "--size", "160x120",
                      "--interlace", "-o", str(out))  # fmt: skip
    assert done.returncode == 0, done.stderr
    video = cv2.VideoCapture(str(out))
    count = 0
    while video.read()[0]:
        count += 1
    assert count == 16  # 0.0, 0.1, ..., 1.5 s


@pytest.mark.parametrize(
    ("keyframes", "complaint"),
    [([[5, 2, 90, 1], [5, 6, 90, 0]], "increasing"), ([[5, 2, 90, 0], [5, 6, 90, 1e12]], "frames")],
)
def test_flythrough_refuses_a_bad_path(tmp_path, keyframes, complaint):
    path = tmp_path / "path.json"
    path.write_text(json.dumps({"keyframes": keyframes}))
    done = cuvr_world("flythrough", str(MUSEUM), "--path", str(path), "-o", str(tmp_path / "w.mp4"))
    assert done.returncode == 2 and complaint in done.stderr and "Traceback" not in done.stderr


@pytest.mark.parametrize(
    ("text", "size", "complaint"),
    [
        ("[" * 100_000, "64x48", "path.json: is not a flight path"),
        ('{"fps": 1e-300, "keyframes": [[5, 2, 90, 0], [5, 6, 90, 1]]}', "64x48",
         "path.json: fps 1e-300 is out of range (use 1..240)"),
        ('{"keyframes": [[5, 2, 90, 0], [5, 6, 90, 1]]}', "1x1",
         "--size 1x1: is out of range for MPEG-4 video (use 2..8191"),
    ],
)  # fmt: skip
def test_flythrough_refuses_what_it_cannot_make_a_video_of_in_one_line(
    tmp_path, text, size, complaint
):
    path = tmp_path / "path.json"
    path.write_text(text)
    done = cuvr_world("flythrough", str(MUSEUM), "--path", str(path), "--size", size, "-o",
                      str(tmp_path / "w.mp4"))  # fmt: skip
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1 and complaint in lines[0], done.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["path.json"]
