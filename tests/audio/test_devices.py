"""Real audio devices through PortAudio: an ALSA `file` plugin stands in for a sound card.

PortAudio reads the ALSA configuration once per process, so each case runs in a fresh Python
whose HOME holds the `.asoundrc` under test (or none: this machine has no sound card).
"""

from __future__ import annotations

import ctypes.util
import json
import os
import subprocess
import sys
import wave
from pathlib import Path
from typing import Any

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
RATE = 8000

pytestmark = pytest.mark.skipif(
    ctypes.util.find_library("portaudio") is None, reason="needs libportaudio2"
)

# Playback goes to out.wav; capture reads raw S16_LE mono from in.raw.
ASOUNDRC = """pcm.!default {{
    type plug
    slave {{
        pcm {{ type file slave.pcm "null" file "{home}/out.wav" format "wav"
              infile "{home}/in.raw" }}
        format S16_LE
        rate {rate}
        channels {channels}
    }}
}}
"""


def run_python(home: Path, code: str) -> Any:
    """Run `code` with HOME=home; it prints one JSON object, which is returned."""
    env = {**os.environ, "HOME": str(home)}
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True,
        timeout=60,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    return json.loads(result.stdout.splitlines()[-1])


def sound_card(home: Path, channels: int) -> Path:
    home.mkdir(exist_ok=True)
    (home / ".asoundrc").write_text(ASOUNDRC.format(home=home, rate=RATE, channels=channels))
    return home


PLAY = """
import json
import numpy as np
from client.audio.devices import list_devices, open_output
t = np.arange(4000) / 8000
block = np.stack([0.5 * np.sin(2 * np.pi * 440 * t), -0.25 * np.sin(2 * np.pi * 300 * t)], 1)
stream = open_output({device!r})
stream.write(block.astype(np.float32))
stream.stop()
stream.close()
print(json.dumps({{"devices": list_devices()}}))
"""


@pytest.mark.parametrize("device", [None, 0, "default"])
def test_output_device_plays_what_we_wrote(tmp_path: Path, device) -> None:
    home = sound_card(tmp_path / "home", channels=2)
    listed = run_python(home, PLAY.format(device=device))["devices"]
    assert listed and listed[0].startswith("0: default")
    with wave.open(str(home / "out.wav"), "rb") as played:
        assert (played.getnchannels(), played.getframerate(), played.getsampwidth()) == (2, RATE, 2)
        pcm = np.frombuffer(played.readframes(played.getnframes()), "<i2").reshape(-1, 2)
    t = np.arange(4000) / RATE
    sent = np.stack([0.5 * np.sin(2 * np.pi * 440 * t), -0.25 * np.sin(2 * np.pi * 300 * t)], 1)
    start = np.flatnonzero(pcm[:, 0])[0] - 1  # both tones start at 0, their next samples do not
    heard = pcm[start : start + len(sent)] / 32767
    np.testing.assert_allclose(heard, sent, atol=2 / 32767)


RECORD = """
import json
from client.audio.devices import open_input
stream = open_input()
samples, overflowed = stream.read(2000)
stream.stop()
stream.close()
print(json.dumps({"samples": samples[:, 0].tolist()}))
"""


def test_input_device_reads_the_microphone(tmp_path: Path) -> None:
    home = sound_card(tmp_path / "home", channels=1)
    said = 0.25 * np.sin(2 * np.pi * 300 * np.arange(RATE) / RATE)
    np.round(said * 32767).astype("<i2").tofile(home / "in.raw")
    heard = np.array(run_python(home, RECORD)["samples"])
    np.testing.assert_allclose(heard, said[: len(heard)], atol=2 / 32767)
    assert len(heard) == 2000


OPEN = """
import json
from client.audio.devices import AudioDeviceError, open_input, open_output
messages = []
for opener, device in ((open_output, {device!r}), (open_input, {device!r})):
    try:
        opener(device).close()
        messages.append(None)
    except AudioDeviceError as error:
        messages.append(str(error))
print(json.dumps({{"messages": messages}}))
"""


def test_an_unknown_device_names_the_ones_there_are(tmp_path: Path) -> None:
    home = sound_card(tmp_path / "home", channels=2)
    output, microphone = run_python(home, OPEN.format(device="no such speaker"))["messages"]
    for message, kind in ((output, "output"), (microphone, "input")):
        assert message.startswith(f"cannot open 'no such speaker' audio {kind} device")
        assert "devices: 0: default" in message and "\n" not in message


def test_no_sound_card_says_how_to_run_headless(tmp_path: Path) -> None:
    home = tmp_path / "no-card"  # no .asoundrc: ALSA's own default, and this machine has no card
    home.mkdir()
    if run_python(
        home, "import json, sounddevice; print(json.dumps(len(sounddevice.query_devices())))"
    ):
        pytest.skip("this machine has a sound card")
    for message in run_python(home, OPEN.format(device=None))["messages"]:
        assert message is not None and "\n" not in message
        assert "PortAudio finds none" in message and "--audio-out FILE.wav" in message
