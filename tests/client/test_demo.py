"""`python -m tools.demo` headless: a short tour exits 0 and leaves its recording, mix, events
and contact sheet; Ctrl-C ends it cleanly; neither leaves a process behind."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import pytest

from client.audio.devices import read_wav

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[2]


def _demo(folder: Path, duration: float) -> subprocess.Popen:
    environment = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    command = [sys.executable, "-m", "tools.demo", "--out", str(folder), "--duration",
               str(duration)]  # fmt: skip
    return subprocess.Popen(command, cwd=REPO, env=environment, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)  # fmt: skip


def _left_behind(folder: Path) -> list[str]:
    """Command lines of live processes that mention the demo's folder (its server and bots)."""
    found = []
    for entry in Path("/proc").iterdir():
        try:
            command = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if entry.name.isdigit() and str(folder) in command:
            found.append(command)
    return found


def test_a_short_headless_tour_leaves_its_outputs(tmp_path: Path) -> None:
    folder = tmp_path / "out"
    demo = _demo(folder, 10)
    output, _ = demo.communicate(timeout=150)
    assert demo.returncode == 0, output[-2000:]
    for name in ("tour.mp4", "tour.wav", "tour.jsonl", "tour.png"):
        assert str(folder / name) in output, f"{name} is not reported"
        assert (folder / name).stat().st_size > 0, name
    sheet = cv2.imread(str(folder / "tour.png"))
    assert sheet is not None and sheet.shape[0] >= 480 and sheet.shape[1] >= 3 * 640
    assert 9 * 8000 <= len(read_wav(folder / "tour.wav")) <= 12 * 8000
    frames = cv2.VideoCapture(str(folder / "tour.mp4")).get(cv2.CAP_PROP_FRAME_COUNT)
    assert frames > 30
    for bot in ("ada", "bob", "cleo"):
        assert f"{bot}:" in output, f"where {bot} is, is not printed"
    events = [json.loads(line) for line in (folder / "tour.jsonl").read_text().splitlines()]
    named = {e["name"] for e in events if e["kind"] == "participant-named"}
    assert named == {"ada", "bob", "cleo"}, "the events name everyone seen"
    assert {e["kind"] for e in events} >= {"joined-group", "participant-seen", "chat-sent"}
    assert not _left_behind(folder)


def test_ctrl_c_ends_the_demo_cleanly(tmp_path: Path) -> None:
    folder = tmp_path / "out"
    demo = _demo(folder, 120)
    lines = []
    for line in demo.stdout:
        lines.append(line)
        if "headless tour" in line:
            break
    assert lines and "headless tour" in lines[-1], "".join(lines)
    time.sleep(3)
    assert _left_behind(folder), "the server and bots run"
    demo.send_signal(signal.SIGINT)
    rest, _ = demo.communicate(timeout=30)
    assert demo.returncode == 0, rest
    assert "interrupted" in rest
    deadline = time.monotonic() + 5
    while _left_behind(folder) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not _left_behind(folder)
