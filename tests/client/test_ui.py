"""The window under SDL's dummy driver: every one of the paper's seven regions holds what it
should (checked in the screenshot against the world, the session and the local camera), and
synthesised key and mouse events drive the navigation.
"""

from __future__ import annotations

import math
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

import numpy as np
import pygame
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from client import mapview
from client.outgoing import LocalVideo, WavVoice
from client.render.renderer import Renderer
from client.render.sprites import GREY_LUT
from client.session import Session, SessionConfig
from client.ui import panels, widgets
from client.ui.layout import REGIONS
from client.ui.widgets import Arrow
from client.ui.window import Window
from client.video.capture import SyntheticScene, SyntheticSource
from protocol import rtp
from protocol.chat import is_chat
from protocol.multicast import join, open_receiver

pytestmark = pytest.mark.slow
ALSA_VOICE = "/usr/share/sounds/alsa/Front_Center.wav"
REPO = Path(__file__).resolve().parents[2]
VIEW = (480, 360)


def _session(url: str, video: bool = True, world: str = "ui") -> Session:
    source = LocalVideo(SyntheticSource(SyntheticScene(seed=5, noise_sigma=2.0))) if video else None
    tone = 0.5 * np.sin(2 * np.pi * 440 * np.arange(8000) / 8000)
    session = Session(SessionConfig(url, world, "bob", *VIEW), source, WavVoice(tone, gap=0.0))
    session.connect(time.monotonic)
    return session


def _frames(window: Window, seconds: float, until=lambda: False) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        window.frame(time.monotonic())
        if until():
            return True
        time.sleep(0.01)
    return False


def _post(kind: int, **fields) -> None:
    pygame.event.post(pygame.event.Event(kind, **fields))


def _key(kind: int, key: int) -> None:
    _post(kind, key=key, mod=0, unicode="", scancode=0)


def _click(pos: tuple[int, int], kind: int = pygame.MOUSEBUTTONDOWN) -> None:
    _post(kind, pos=pos, button=1)


def _crop(shot: np.ndarray, rect: pygame.Rect) -> np.ndarray:
    return shot[rect.top : rect.bottom, rect.left : rect.right]


def _colour_mask(image: np.ndarray, colour: tuple[int, int, int]) -> np.ndarray:
    return np.all(image == np.array(colour, np.uint8), axis=2)


@pytest.fixture
def window():
    made: list[Window] = []

    def make(session: Session) -> Window:
        made.append(Window(session))
        return made[-1]

    yield make
    for w in made:
        w.session.close(time.monotonic())
        w.close()


def _check_view(window: Window, shot: np.ndarray, now: float) -> None:
    session, rect = window.session, window.layout.view
    assert rect.size == VIEW, "the window opens with the configured view size"
    expected = np.zeros((rect.height, rect.width, 3), np.uint8)
    Renderer(*rect.size).render(session.compiled, session.camera(), session.sprites(now),
                                out=expected)  # fmt: skip
    assert np.array_equal(_crop(shot, rect), expected)
    empty = np.zeros_like(expected)
    Renderer(*rect.size).render(session.compiled, session.camera(), [], out=empty)
    assert np.any(expected != empty), "ada's plane is in the view"


def _check_map(window: Window, shot: np.ndarray) -> None:
    """The room outlines, measured in the picture, have the world's proportions (30 x 6 m,
    the portal a third of the way along); markers sit where bob and ada stand."""
    area = _crop(shot, window.map_area)
    walls = np.argwhere(_colour_mask(area, mapview.WALL))
    (top, left), (bottom, right) = walls.min(axis=0), walls.max(axis=0)
    assert (right - left) / (bottom - top) == pytest.approx(30 / 6, rel=0.05)
    portal = np.argwhere(_colour_mask(area, mapview.PORTAL))
    assert len(portal), "the portal between the rooms is drawn"
    assert np.median(portal[:, 1]) == pytest.approx(left + (right - left) / 3, abs=2)
    session = window.session
    metres = (right - left) / 30
    for colour, (x, y) in ((mapview.SELF, (session.x, session.y)),
                           (mapview.OTHER, _ada(session)[:2])):  # fmt: skip
        spots = np.argwhere(_colour_mask(area, colour))
        assert len(spots), f"marker {colour} missing"
        nearest = np.hypot(spots[:, 1] - (left + x * metres), spots[:, 0] - (bottom - y * metres))
        assert nearest.min() <= 2, f"marker {colour} is not where its owner stands"
    assert _colour_mask(area, mapview.JOINED_FILL).any(), "joined rooms are filled"


def _ada(session: Session) -> tuple[float, float, float]:
    return next(p for p in session.table.participants.values() if p.has_pose).position(
        time.monotonic()
    )


def _check_local_video(window: Window, shot: np.ndarray) -> None:
    video = window.session.video
    frame = _crop(shot, window.panels.local_frame)
    mask = video.mask.astype(bool)
    assert mask.any() and not mask.all()
    grey = GREY_LUT[video.frame.grey4]
    assert np.array_equal(frame[mask], np.repeat(grey[mask][:, None], 3, axis=1))
    clear = frame[~mask]  # the checker: magenta shades, no green
    assert np.all(clear[:, 1] == 0) and np.all(clear[:, 0] == clear[:, 2]) and clear[:, 0].min()


def _filled(shot: np.ndarray, rect: pygame.Rect) -> int:
    row = _crop(shot, rect)[rect.height // 2]
    fill = _colour_mask(row[None], widgets.METER_FILL) | _colour_mask(row[None], widgets.METER_LOUD)
    return int(fill.sum())


def test_the_window_shows_all_seven_regions(server, client, window) -> None:
    steps = [{"goto": [7, 3]}, {"face": 180}, {"say": "hello bob"}, {"wait": 40}]
    client(server.url, "ui", "ada", steps, "--spawn", "1", "--synthetic", "1", "--segment",
           "--wav", ALSA_VOICE)  # fmt: skip
    ui = window(_session(server.url))
    session = ui.session

    def ready() -> bool:
        people = [p for p in session.table.participants.values() if p.has_pose]
        return (bool(people) and people[0].frame is not None and ("ada", "hello bob") in
                session.chat_log and math.dist(people[0].position(time.monotonic())[:2], (7, 3))
                < 0.35 and session.audio.speaker_level > 0)  # fmt: skip

    assert _frames(ui, 60, ready), "ada did not arrive, talk and chat"
    # Visibility control: drag the threshold to a quarter, press "capture background".
    slider = ui.panels.threshold.rect
    _click((slider.x + (slider.width - 1) // 4, slider.centery))
    _click(slider.center, pygame.MOUSEBUTTONUP)
    _click(ui.panels.capture.rect.center)
    for character in "hi ada":
        _post(pygame.TEXTINPUT, text=character)
    _click(ui.layout.chat.center)  # focus the chat line, type, send
    _frames(ui, 0.3)
    for character in "hi ada":
        _post(pygame.TEXTINPUT, text=character)
    _key(pygame.KEYDOWN, pygame.K_RETURN)
    _frames(ui, 0.5)
    assert session.video.segmenter.config.threshold == round(255 * ((slider.width - 1) // 4)
                                                              / (slider.width - 1))  # fmt: skip
    assert session.video.segmented, "capture background took the next frame"
    assert session.chat_log[-1] == ("bob", "hi ada"), "typing before focus is not sent"

    now = time.monotonic()
    ui.draw(now)
    shot = ui.screenshot()
    regions = ui.layout.regions()
    assert set(regions) == set(REGIONS) and len(regions) == 7
    for name, rect in regions.items():
        assert ui.screen.get_rect().contains(rect), name
        assert all(not rect.colliderect(o) for n, o in regions.items() if n != name), name
    _check_view(ui, shot, now)
    _check_map(ui, shot)
    _check_local_video(ui, shot)
    chat = _crop(shot, ui.layout.chat)
    assert _colour_mask(chat, panels.NAME).any(), "ada's line is shown under her name"
    assert _colour_mask(chat, panels.OWN_NAME).any(), "our own line is shown"
    meters = ui.panels.meters
    for name, level in (("mic", session.audio.mic_level),
                        ("speaker", session.audio.speaker_level)):  # fmt: skip
        assert _filled(shot, meters[name]) == round(min(level, 1.0) * meters[name].width), name
    assert _filled(shot, meters["mic"]) > 0
    knob = np.argwhere(_colour_mask(_crop(shot, ui.layout.visibility), widgets.KNOB))
    share = session.video.segmenter.config.threshold / 255
    threshold_at = slider.x - ui.layout.visibility.x + share * (slider.width - 1)
    assert abs(np.median(knob[:, 1]) - threshold_at) <= 1
    navigation = _crop(shot, ui.layout.navigation)
    for rect in ui.panels.arrows.rects.values():
        local = rect.move(-ui.layout.navigation.x, -ui.layout.navigation.y)
        assert _colour_mask(_crop(navigation, local), widgets.TEXT).sum() > 20, "arrow drawn"
    # The overlay appears with F3 and only over the view's corner.
    _key(pygame.KEYDOWN, pygame.K_F3)
    _frames(ui, 0.2)
    now = time.monotonic()
    ui.draw(now)
    with_overlay = ui.screenshot()
    ui.show_overlay = False
    ui.draw(now)
    changed = np.argwhere(np.any(with_overlay != ui.screenshot(), axis=2))
    assert len(changed) and changed[:, 0].max() < ui.layout.view.height // 2
    assert changed[:, 1].max() < ui.layout.view.width


def test_keys_and_held_arrows_move_the_pose(server, window) -> None:
    ui = window(_session(server.url, video=False))
    session = ui.session
    _frames(ui, 0.3)

    def hold(press, release, seconds: float = 0.6) -> tuple[float, float, float]:
        x, y, yaw = session.x, session.y, session.yaw
        press()
        _frames(ui, seconds)
        release()
        _frames(ui, 0.1)
        after = (session.x, session.y, session.yaw)
        _frames(ui, 0.2)
        assert (session.x, session.y, session.yaw) == after, "motion stops on release"
        return after[0] - x, after[1] - y, (after[2] - yaw + math.pi) % (2 * math.pi) - math.pi

    def along(dx: float, dy: float, yaw: float) -> float:
        return dx * math.cos(yaw) + dy * math.sin(yaw)

    yaw = session.yaw
    dx, dy, _ = hold(
        lambda: _key(pygame.KEYDOWN, pygame.K_w), lambda: _key(pygame.KEYUP, pygame.K_w)
    )
    assert along(dx, dy, yaw) > 0.5 and abs(along(dx, dy, yaw + math.pi / 2)) < 0.05
    *_, turned = hold(lambda: _key(pygame.KEYDOWN, pygame.K_LEFT),
                      lambda: _key(pygame.KEYUP, pygame.K_LEFT))  # fmt: skip
    assert turned > 0.3, "left turns counter-clockwise"
    for arrow, sign in ((Arrow.BACK, -1), (Arrow.STRAFE_RIGHT, 1), (Arrow.TURN_RIGHT, -1)):
        centre = ui.panels.arrows.rects[arrow].center
        yaw = session.yaw
        dx, dy, turned = hold(lambda c=centre: _click(c),
                              lambda c=centre: _click(c, pygame.MOUSEBUTTONUP))  # fmt: skip
        if arrow is Arrow.BACK:
            assert sign * along(dx, dy, yaw) > 0.5
        elif arrow is Arrow.STRAFE_RIGHT:  # right of facing yaw is yaw - 90 degrees
            assert along(dx, dy, yaw - math.pi / 2) > 0.5
        else:
            assert sign * turned > 0.3


def test_moving_interlaces_and_the_window_resizes(server, window) -> None:
    # A world of its own: a "ui" test on another worker would stand in the frame compared.
    ui = window(_session(server.url, video=False, world="resize"))
    _frames(ui, 0.3)
    _key(pygame.KEYDOWN, pygame.K_LEFT)  # turning changes every column, every row
    ui.frame(time.monotonic())
    before = _crop(ui.screenshot(), ui.layout.view)
    time.sleep(0.05)
    ui.frame(time.monotonic())
    after = _crop(ui.screenshot(), ui.layout.view)
    rows = np.any(before != after, axis=(1, 2))
    assert rows.any()
    assert not (rows[0::2].any() and rows[1::2].any()), "one field per frame while moving"
    # Resized while still turning: the new, larger view starts with a whole frame.
    _post(pygame.VIDEORESIZE, size=(1100, 800), w=1100, h=800)
    ui.frame(time.monotonic())
    assert ui.session.moving and ui.screen.get_size() == (1100, 800)
    view = ui.layout.view
    assert view.width > VIEW[0] and view.height > VIEW[1]
    expected = np.zeros((view.height, view.width, 3), np.uint8)
    session = ui.session
    Renderer(*view.size).render(session.compiled, session.camera(), [], out=expected)
    assert np.array_equal(_crop(ui.screenshot(), view), expected), "a whole frame, filled"
    _key(pygame.KEYUP, pygame.K_LEFT)


@pytest.mark.parametrize("mode", [(), ("--headless",)], ids=["window", "headless-unscripted"])
def test_cuvr_client_runs_until_sigterm(server, tmp_path, mode: tuple[str, ...]) -> None:
    """The command with no script or duration, windowed or not: its loop sends our pose on the
    room's group until stopped (no camera or sound card here: it says so, joins as a lurker)."""
    west = server.manifest("ui")["rooms"][0]["channel"]
    watch = open_receiver(west["port"] + 4)
    join(watch, west["group"])
    environment = {**os.environ, "SDL_VIDEODRIVER": "dummy", "SDL_AUDIODRIVER": "dummy"}
    log = tmp_path / "window.log"
    command = [sys.executable, "-m", "tools.client_cli", "--server", server.url, "--world",
               "ui", "--name", "carol", "--size", "320x240", *mode]  # fmt: skip
    with log.open("wb") as out:
        process = subprocess.Popen(command, cwd=REPO, stdout=out, stderr=subprocess.STDOUT,
                                   env=environment, start_new_session=True)  # fmt: skip
    try:
        heard = 0
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and not heard and process.poll() is None:
            if select.select([watch], [], [], 0.2)[0]:
                data = watch.recv(65536)
                heard += not is_chat(data) and rtp.decode_rtp(data).payload_type == 97
        assert heard, f"no pose from the client: {log.read_text()[-1500:]}"
        time.sleep(1.0)
        assert process.poll() is None, "it runs until stopped"
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=20) == 0, log.read_text()[-1500:]
        assert "Traceback" not in log.read_text()
    finally:
        watch.close()
        if process.poll() is None:
            process.kill()
            process.wait()


@settings(max_examples=60, deadline=None)
@given(text=st.text(max_size=3000))
def test_any_chat_text_or_name_can_be_drawn(text: str) -> None:
    """Lines and names come from anyone: NUL and control characters and
    very long lines are drawn, never raised on, and stay a line high and bounded in width."""
    pygame.font.init()
    surface = panels.TextCache()(text)
    assert surface.get_height() <= 2 * panels.LINE
    assert surface.get_width() <= panels.TextCache.MAX_CHARS * panels.LINE
