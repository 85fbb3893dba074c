"""Headless runs: follow a script of waypoints, chat lines and pauses; record the 3D view, the
spatial mix and the events.

A script is JSON: `{"loop": false, "steps": [{"goto": [x, y]}, {"say": "hello"},
{"wait": 2.0}, {"face": 90}, {"look": "nearest"}]}` (`face` in degrees, counter-clockwise
from +x; `look` turns to the nearest participant). Without a
script the client stands at its spawn. Bots are headless clients with a script and a synthetic
or file video source and a WAV or espeak-ng voice.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import cv2
import numpy as np

from client.audio.devices import WavWriter
from client.session import Session
from worlds.staged import encoded_image

FRAME_FPS = 15.0
ARRIVED_M = 0.3
STUCK_S = 3.0  # a waypoint not reached after this long behind a wall is skipped


class ScriptError(ValueError):
    """The walk script is not what the format above describes."""


@dataclass(frozen=True)
class Goto:
    x: float
    y: float


@dataclass(frozen=True)
class Say:
    text: str


@dataclass(frozen=True)
class Wait:
    seconds: float


@dataclass(frozen=True)
class Face:
    yaw: float  # radians


@dataclass(frozen=True)
class LookAtNearest:
    """Turn to the nearest participant heard (who sends a pose)."""


Action = Goto | Say | Wait | Face | LookAtNearest


@dataclass(frozen=True)
class Script:
    steps: tuple[Action, ...]
    loop: bool = False


def _action(index: int, raw: object) -> Action:
    if not isinstance(raw, dict) or len(raw) != 1:
        raise ScriptError(f"step {index}: expected one of goto/say/wait/face/look, got {raw!r}")
    ((key, value),) = raw.items()
    try:
        if key == "goto":
            x, y = value
            return Goto(_number(x), _number(y))
        if key == "say":
            if not isinstance(value, str):
                raise TypeError(f"{value!r} is not a string")
            return Say(value)
        if key == "wait":
            if _number(value) < 0:
                raise ValueError(f"{value!r} seconds is less than none")
            return Wait(float(value))
        if key == "face":
            return Face(math.radians(_number(value)))
        if key == "look" and value == "nearest":
            return LookAtNearest()
    except (TypeError, ValueError, OverflowError) as error:
        raise ScriptError(f"step {index} ({key}): {error}") from None
    raise ScriptError(f"step {index}: unknown action {key!r}; use goto, say, wait, face or look")


def _number(value: object) -> float:
    """A finite JSON number: Python's json reads NaN and Infinity, and True is an int to it,
    but none of them is a place or a time (a NaN goto failed only once sent as a pose)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{value!r} is not a finite number")
    return float(value)


def parse_script(data: object) -> Script:
    if not isinstance(data, dict) or not isinstance(data.get("steps"), list):
        raise ScriptError('a script is {"steps": [...]} with an optional "loop": true')
    return Script(tuple(_action(i, s) for i, s in enumerate(data["steps"])), bool(data.get("loop")))


def load_script(path: Path) -> Script:
    try:
        return parse_script(json.loads(path.read_text()))
    except OSError as error:
        raise ScriptError(f"{path}: {error.strerror} (check the --script path)") from None
    except (ValueError, RecursionError) as error:  # JSONDecodeError, bad UTF-8, deep nesting
        raise ScriptError(f"{path}: is not a JSON walk script ({error})") from None


class ScriptRunner:
    """Turns the script into motion, one step at a time."""

    def __init__(self, script: Script) -> None:
        self.script = script
        self.index = 0
        self._started: float | None = None
        self._budget = 0.0  # seconds the current goto may take, fixed when it starts

    @property
    def done(self) -> bool:
        return self.index >= len(self.script.steps)

    def advance(self, session: Session, now: float) -> None:
        session.motion.forward = 0.0
        while not self.done:
            action = self.script.steps[self.index]
            if self._started is None:
                self._started = now
                self._budget = _goto_budget(action, session)
            if not self._perform(action, session, now):
                return
            self.index += 1
            self._started = None
            if self.done and self.script.loop:
                self.index = 0
                return  # one round a step at most: a loop of instant steps never ends a round

    def _perform(self, action: Action, session: Session, now: float) -> bool:
        """True when the action is complete."""
        match action:
            case Say(text):
                session.say(text, now)
                return True
            case Face(yaw):
                session.yaw = yaw
                return True
            case LookAtNearest():
                nearest = _nearest(session, now)
                if nearest is not None:
                    session.yaw = math.atan2(nearest[1] - session.y, nearest[0] - session.x)
                return True
            case Wait(seconds):
                return now - self._started >= seconds
            case Goto(x, y):
                distance = math.hypot(x - session.x, y - session.y)
                if distance < ARRIVED_M:
                    return True
                session.yaw = math.atan2(y - session.y, x - session.x)
                session.motion.forward = min(1.0, distance / 0.5)
                return now - self._started > self._budget
        return True


def _goto_budget(action: Action, session: Session) -> float:
    """Time to walk the whole way from where the goto starts, and then some: measured from
    the start, not from where the walker is now, or a long walk gives up half way."""
    if not isinstance(action, Goto):
        return 0.0
    distance = math.hypot(action.x - session.x, action.y - session.y)
    return max(distance / session.config.walk_speed + STUCK_S, STUCK_S * 4)


def _nearest(session: Session, now: float) -> tuple[float, float] | None:
    places = [p.position(now)[:2] for p in session.table.participants.values() if p.has_pose]
    if not places:
        return None
    return min(places, key=lambda q: math.hypot(q[0] - session.x, q[1] - session.y))


class Recorder:
    """The 3D view to an MP4 (cv2.VideoWriter), the mix to a WAV, events to JSONL."""

    def __init__(self, session: Session, video: Path | None, audio: Path | None,
                 events: Path | None) -> None:  # fmt: skip
        config = session.config
        self._video = None
        if video is not None:
            fourcc = cv2.VideoWriter_fourcc(*"mp4v")
            self._video = cv2.VideoWriter(str(video), fourcc, FRAME_FPS,
                                          (config.width, config.height))  # fmt: skip
            if not self._video.isOpened():
                raise OSError(f"cannot write video {video}: OpenCV has no mp4v encoder here")
        self._audio_path, self._events_path = audio, events
        self._audio = WavWriter(audio) if audio is not None else None
        self._events = events.open("w") if events is not None else None
        self._written = 0

    @property
    def records_video(self) -> bool:
        return self._video is not None

    def audio_block(self, block: np.ndarray) -> None:
        if self._audio is not None:
            with _named(self._audio_path):
                self._audio.write(block)

    def frame(self, rgb: np.ndarray) -> None:
        if self._video is not None:
            self._video.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))

    def flush_events(self, session: Session) -> None:
        if self._events is None or self._written == len(session.events):
            return
        with _named(self._events_path):
            for event in session.events[self._written :]:
                self._events.write(json.dumps(event.to_json()) + "\n")
            self._written = len(session.events)
            self._events.flush()

    def close(self, session: Session) -> None:
        """Every output closed, even when another fails (a full disk): each that can be is whole."""
        with contextlib.ExitStack() as closing:
            if self._video is not None:
                closing.callback(self._video.release)
            files = ((self._audio, self._audio_path), (self._events, self._events_path))
            for output, path in files:
                if output is not None:
                    closing.callback(_close_named, output, path)
            self.flush_events(session)


def _close_named(output: WavWriter | TextIO, path: Path) -> None:
    with _named(path):
        output.close()


@contextlib.contextmanager
def _named(path: Path | None) -> Iterator[None]:
    """An output's OSError with the output's name: a full disk's says only what, not where."""
    try:
        yield
    except OSError as error:
        raise OSError(f"{path}: {error.strerror or error}; it is not written whole") from None


class ContactSheet:
    """Keeps the frames that show the most people, for a PNG summary with the map."""

    def __init__(self, keep: int = 6) -> None:
        self.keep = keep
        self.frames: list[tuple[int, float, np.ndarray]] = []

    def offer(self, rgb: np.ndarray, people_seen: int, now: float) -> None:
        spaced = all(abs(now - t) > 3.0 for _, t, _ in self.frames)
        if people_seen and (spaced or len(self.frames) < self.keep):
            self.frames.append((people_seen, now, rgb.copy()))
            self.frames.sort(key=lambda f: (-f[0], f[1]))
            del self.frames[self.keep :]

    def write(self, path: Path, map_image: np.ndarray) -> None:
        tiles = [f for _, _, f in sorted(self.frames, key=lambda f: f[1])]
        height, width = map_image.shape[:2]
        tiles = [cv2.resize(t, (width, height), interpolation=cv2.INTER_AREA) for t in tiles]
        tiles.append(map_image)
        while len(tiles) % 3:
            tiles.append(np.zeros_like(map_image))
        rows = [np.hstack(tiles[i : i + 3]) for i in range(0, len(tiles), 3)]
        # Encoded here and written by us: imwrite answers a full disk with a bare False.
        data = encoded_image(cv2.cvtColor(np.vstack(rows), cv2.COLOR_RGB2BGR), path)
        with _named(path):
            path.write_bytes(data)


def people_in_view(session: Session, depth: np.ndarray, now: float) -> int:
    """Participants whose plane centre projects inside the view and in front of the walls."""
    count = 0
    width = session.config.width
    focal = (width / 2) / math.tan(math.radians(45))
    fx, fy = math.cos(session.yaw), math.sin(session.yaw)
    decoded = session.table.decode_video
    for who in session.table.participants.values():
        if who.remote_pose is None or (decoded is not None and who.ssrc not in decoded):
            continue
        x, y, _ = who.position(now)
        ahead = (x - session.x) * fx + (y - session.y) * fy
        right = (x - session.x) * fy - (y - session.y) * fx
        if ahead <= 0.1:
            continue
        column = int(width / 2 + focal * right / ahead)
        if 0 <= column < width and ahead < depth[column]:
            count += 1
    return count


def whereabouts(session: Session, now: float) -> list[str]:
    """One line per participant heard: name, room and position (the demo prints these)."""
    lines = []
    names = session.compiled.world.room_names if session.compiled else ()
    for who in sorted(session.table.participants.values(), key=lambda p: p.label):
        if who.remote_pose is None:
            lines.append(f"{who.label}: on the cylinder (sends no pose), group {who.group}")
            continue
        x, y, _ = who.position(now)
        room = session.compiled.room_at(x, y) if session.compiled else -1
        place = names[room] if 0 <= room < len(names) else "outside the rooms"
        lines.append(f"{who.label}: {place} at ({x:.1f}, {y:.1f})")
    return lines


def scene_server_line(session: Session) -> str | None:
    """What the summary says of the scene server when it was not there throughout."""
    losses = sum(event.kind == "scene-lost" for event in session.events)
    if session.link is not None and not session.link.shared.connected:
        version = session.assembled.version if session.assembled else 0
        return (
            f"scene server: lost and not back at the end; what you saw is world version"
            f" {version} as last received (lost {max(losses, 1)} time(s) in all)"
        )
    if losses:
        return f"scene server: lost {losses} time(s), back each time"
    return None


def run_headless(
    session: Session,
    script: Script | None,
    duration: float,
    recorder: Recorder,
    sheet: ContactSheet | None = None,
) -> None:
    """Step the session in real time until the duration ends (if none, until the script does;
    with neither, until interrupted). The 3D view is drawn only when something keeps it."""
    runner = ScriptRunner(script) if script else None
    frame = np.zeros((session.config.height, session.config.width, 3), np.uint8)
    start = time.monotonic()
    next_frame = start
    drawing = recorder.records_video or sheet is not None
    while True:
        now = time.monotonic()
        elapsed = now - start
        if duration > 0 and elapsed >= duration:
            break
        if duration <= 0 and runner is not None and runner.done:
            break
        if runner is not None:
            runner.advance(session, now)
        session.step(now, time.monotonic)
        if drawing and now >= next_frame:
            next_frame = max(next_frame + 1 / FRAME_FPS, now)
            depth = session.render(frame, now)
            recorder.frame(frame)
            if sheet is not None:
                sheet.offer(frame, people_in_view(session, depth, now), now)
        recorder.flush_events(session)
        wake = next_frame if drawing else now + 0.01
        time.sleep(max(0.0, min(0.01, wake - time.monotonic())))
