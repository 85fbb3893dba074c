"""Audio in and out: real devices through PortAudio (sounddevice), or WAV files headless."""

from __future__ import annotations

import wave
from pathlib import Path

import numpy as np

from client.audio.jitter import SAMPLE_RATE


class AudioDeviceError(RuntimeError):
    """No usable audio device; the message says what to install or which flag to use."""


def _sounddevice():
    try:
        import sounddevice
    except OSError as error:  # sounddevice raises OSError when libportaudio is missing
        raise AudioDeviceError(
            f"PortAudio is not available ({error}); install libportaudio2, "
            "or run headless with --audio-out FILE.wav / --wav FILE"
        ) from error
    return sounddevice


def list_devices() -> list[str]:
    """Device names, prefixed by their index, for --mic / --speaker selection."""
    devices = _sounddevice().query_devices()
    return [f"{i}: {d['name']} (in {d['max_input_channels']}, out {d['max_output_channels']})"
            for i, d in enumerate(devices)]  # fmt: skip


def open_output(device: int | str | None = None, frame_samples: int = 160):
    """A started stereo float32 output stream at 8 kHz; write (n, 2) blocks to it."""
    return _open(_sounddevice().OutputStream, 2, device, frame_samples, "output")


def open_input(device: int | str | None = None, frame_samples: int = 160):
    """A started mono float32 input stream at 8 kHz; read(frame_samples) from it."""
    return _open(_sounddevice().InputStream, 1, device, frame_samples, "input")


def _open(stream_type, channels: int, device, frame_samples: int, kind: str):
    sd = _sounddevice()
    try:
        stream = stream_type(
            samplerate=SAMPLE_RATE, channels=channels, dtype="float32", device=device,
            blocksize=frame_samples,
        )  # fmt: skip
    except (sd.PortAudioError, ValueError) as error:
        raise AudioDeviceError(_device_problem(kind, device, error)) from error
    stream.start()
    return stream


def _device_problem(kind: str, device: int | str | None, error: Exception) -> str:
    """One line: what failed, and either the devices there are or the headless way out."""
    names = list_devices()
    if not names:
        return (
            f"no audio {kind} device: PortAudio finds none on this machine; run headless with"
            " a WAV file (--audio-out FILE.wav for what you hear, --wav FILE for what you say)"
        )
    which = "the default" if device is None else repr(device)
    return f"cannot open {which} audio {kind} device ({error}); devices: {'; '.join(names)}"


class WavWriter:
    """Stereo 16-bit WAV output for headless runs."""

    def __init__(self, path: str | Path, channels: int = 2) -> None:
        self._file = wave.open(str(path), "wb")  # noqa: SIM115 - closed by close()/__exit__
        self._file.setnchannels(channels)
        self._file.setsampwidth(2)
        self._file.setframerate(SAMPLE_RATE)

    def write(self, block: np.ndarray) -> None:
        pcm = np.clip(np.round(block * 32767), -32768, 32767).astype("<i2")
        self._file.writeframes(pcm.tobytes())

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> WavWriter:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()


def read_wav(path: str | Path) -> np.ndarray:
    """A WAV file as mono float32 at 8 kHz (mixed down and resampled as needed)."""
    try:
        with wave.open(str(path), "rb") as file:
            width, channels, rate = file.getsampwidth(), file.getnchannels(), file.getframerate()
            raw = file.readframes(file.getnframes())
    except (wave.Error, EOFError) as error:
        raise AudioDeviceError(f"{path}: not a readable WAV file ({error})") from error
    if width not in (1, 2, 4):
        raise AudioDeviceError(f"{path}: unsupported sample width {width * 8} bits")
    samples = _pcm_to_float(raw, width).reshape(-1, channels).mean(axis=1)
    if rate != SAMPLE_RATE and len(samples):
        duration = len(samples) / rate
        times = np.arange(int(duration * SAMPLE_RATE)) / SAMPLE_RATE
        samples = np.interp(times, np.arange(len(samples)) / rate, samples)
    return samples.astype(np.float32)


def _pcm_to_float(raw: bytes, width: int) -> np.ndarray:
    if width == 1:  # 8-bit WAV is unsigned
        return (np.frombuffer(raw, np.uint8).astype(np.float32) - 128) / 128
    dtype = {2: "<i2", 4: "<i4"}[width]
    return np.frombuffer(raw, dtype).astype(np.float32) / float(2 ** (8 * width - 1))
