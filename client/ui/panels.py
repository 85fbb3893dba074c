"""Drawing the regions around the 3D view: chat, map caption, local video, audio and
visibility controls, navigation, and the FPS/network overlay.

The panels read the session and draw; the controls they hold (sliders, buttons, the arrow
pad) are placed from the layout each time it changes.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np
import pygame

from client.render.sprites import GREY_LUT, default_bitmap
from client.session import Session
from client.ui.layout import Layout
from client.ui.widgets import TEXT, ArrowPad, Button, Slider, draw_meter
from client.video.capture import CapturedFrame

PANEL = (30, 30, 38)
PANEL_EDGE = (70, 70, 90)
DIM = (150, 150, 165)
NAME = (255, 210, 90)
OWN_NAME = (120, 220, 255)
INPUT = (20, 20, 26)
# Transparent (segmented-out) pixels of the local video, shown as a checkerboard.
CLEAR_A, CLEAR_B = (255, 0, 255), (150, 0, 150)
CHECKER = 8
PAD = 4
LINE = 16
MAX_VOLUME = 2.0
THUMB = (104, 78)  # the raw camera beside the segmented frame


class TextCache:
    """Rendered strings, kept while they are used: most labels are the same every frame.

    Chat lines and names come from anyone: control characters (SDL_ttf refuses NUL) show as
    '?', and a line is cut at MAX_CHARS, far wider than any window."""

    LIMIT = 512
    MAX_CHARS = 240

    def __init__(self, size: int = 18) -> None:
        self.font = pygame.font.Font(None, size)
        self._cache: dict[tuple[str, tuple[int, int, int]], pygame.Surface] = {}

    def __call__(self, text: str, colour: tuple[int, int, int] = TEXT) -> pygame.Surface:
        key = (text, colour)
        found = self._cache.get(key)
        if found is None:
            if len(self._cache) >= self.LIMIT:
                self._cache.clear()
            shown = "".join(c if c.isprintable() else "?" for c in text[: self.MAX_CHARS])
            found = self._cache[key] = self.font.render(shown, True, colour)
        return found


def panel(surface: pygame.Surface, rect: pygame.Rect, text: TextCache, title: str) -> None:
    pygame.draw.rect(surface, PANEL, rect)
    pygame.draw.rect(surface, PANEL_EDGE, rect, 1)
    surface.blit(text(title, DIM), (rect.x + PAD, rect.y + 2))


@functools.cache
def checkerboard(height: int, width: int) -> np.ndarray:
    rows, columns = np.indices((height, width)) // CHECKER
    return np.where(((rows + columns) % 2 == 0)[..., None], CLEAR_A, CLEAR_B).astype(np.uint8)


def cut_out(grey4: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """What we send, as RGB: the 4-bit frame in grey, the segmented-out pixels as a checker."""
    rgb = np.repeat(GREY_LUT[grey4][..., None], 3, axis=2)
    if mask is not None:
        clear = mask == 0
        rgb[clear] = checkerboard(*grey4.shape)[clear]
    return rgb


def rgb_surface(rgb: np.ndarray) -> pygame.Surface:
    rgb = np.ascontiguousarray(rgb)
    return pygame.image.frombuffer(rgb.tobytes(), rgb.shape[1::-1], "RGB")


def local_pictures(frame: CapturedFrame, mask: np.ndarray | None) -> tuple[pygame.Surface, ...]:
    """The segmented frame we send and a thumbnail of the camera, as surfaces."""
    thumb = cv2.resize(frame.bgr, THUMB, interpolation=cv2.INTER_AREA)
    camera = rgb_surface(cv2.cvtColor(thumb, cv2.COLOR_BGR2RGB))
    return rgb_surface(cut_out(frame.grey4, mask)), camera


class Panels:
    """The controls and drawing of every region except the 3D view and the map picture."""

    def __init__(self, session: Session) -> None:
        self.session = session
        self.text = TextCache()
        self.arrows = ArrowPad()
        audio = session.audio
        self.mic_volume = Slider(0.0, MAX_VOLUME, audio.mic_volume)
        self.speaker_volume = Slider(0.0, MAX_VOLUME, audio.speaker_volume)
        self.mute = Button("mute")
        video = session.video
        self.threshold = Slider(0, 255, video.segmenter.config.threshold if video else 0)
        self.capture = Button("capture background")
        self.chat_input = ""
        self.chat_focused = False
        self.meters: dict[str, pygame.Rect] = {}
        self.local_frame: pygame.Rect | None = None  # where the segmented frame is drawn
        self._pictures: tuple = (None, None)  # (frame, mask, their two surfaces)
        self._lurker = rgb_surface(np.repeat(GREY_LUT[default_bitmap()][..., None], 3, axis=2))

    def place(self, layout: Layout) -> None:
        audio, visibility = layout.audio, layout.visibility
        row = audio.y + LINE + 2
        self.meters = {"mic": pygame.Rect(audio.x + 40, row + 4, 96, 10),
                       "speaker": pygame.Rect(audio.x + 40, row + 26, 96, 10)}  # fmt: skip
        self.mic_volume.rect = pygame.Rect(audio.x + 150, row, 120, 18)
        self.speaker_volume.rect = pygame.Rect(audio.x + 150, row + 22, 120, 18)
        self.mute.rect = pygame.Rect(audio.x + PAD, row + 46, 80, 20)
        self.threshold.rect = pygame.Rect(visibility.x + 100, visibility.y + LINE + 2, 170, 18)
        self.capture.rect = pygame.Rect(visibility.x + PAD, visibility.y + 40, 160, 20)
        navigation = layout.navigation
        self.arrows.place(pygame.Rect(navigation.x, navigation.y + LINE, navigation.width,
                                      navigation.height - LINE - 2))  # fmt: skip

    # -- input ---------------------------------------------------------------------------

    def handle(self, event: pygame.event.Event) -> None:
        """Mouse events for the controls (the window handles keys)."""
        session, audio = self.session, self.session.audio
        self.arrows.handle(event)
        if self.mic_volume.handle(event):
            audio.mic_volume = self.mic_volume.value
        if self.speaker_volume.handle(event):
            audio.speaker_volume = self.speaker_volume.value
        if self.mute.clicked(event):
            audio.muted = not audio.muted
        if session.video is not None:
            if self.threshold.handle(event):
                session.video.segmenter.set_threshold(round(self.threshold.value))
            if self.capture.clicked(event):
                session.video.capture_background()

    def send_chat(self, now: float) -> None:
        text = self.chat_input.strip()
        self.chat_input = ""
        if text:
            self.session.say(text, now)

    # -- drawing -------------------------------------------------------------------------

    def draw(self, surface: pygame.Surface, layout: Layout) -> None:
        self.draw_chat(surface, layout.chat)
        self.draw_local_video(surface, layout.local_video)
        self.draw_visibility(surface, layout.visibility)
        self.draw_audio(surface, layout.audio)
        panel(surface, layout.navigation, self.text, "navigation (arrows, WASD, Q/E)")
        self.arrows.draw(surface)

    def draw_chat(self, surface: pygame.Surface, rect: pygame.Rect) -> None:
        panel(surface, rect, self.text, "chat (Enter to type)")
        shown = (rect.height - 2 * LINE - 2 * PAD) // LINE
        y = rect.y + LINE + 2
        own = self.session.config.name
        for name, line in self.session.chat_log[-shown:] if shown > 0 else ():
            label = self.text(f"{name}:", OWN_NAME if name == own else NAME)
            surface.blit(label, (rect.x + PAD, y))
            surface.blit(self.text(line), (rect.x + PAD + label.get_width() + 6, y))
            y += LINE
        box = pygame.Rect(rect.x + PAD, rect.bottom - LINE - PAD, rect.width - 2 * PAD, LINE)
        pygame.draw.rect(surface, INPUT, box)
        if self.chat_focused:
            pygame.draw.rect(surface, OWN_NAME, box, 1)
        surface.blit(self.text("> " + self.chat_input + ("_" if self.chat_focused else "")),
                     (box.x + 2, box.y + 1))  # fmt: skip

    def draw_local_video(self, surface: pygame.Surface, rect: pygame.Rect) -> None:
        video = self.session.video
        status = "no video (lurker)" if video is None else (
            "you, segmented" if video.segmented else "you, not segmented")  # fmt: skip
        panel(surface, rect, self.text, f"local video: {status}")
        at = (rect.x + PAD, rect.y + LINE)
        self.local_frame = pygame.Rect(at, (160, 120))
        if video is None or video.frame is None:
            surface.blit(self._lurker, at)
            return
        mask = video.mask if video.segmented else None
        # Frames come at the video rate, far below the window's: convert each one once.
        if self._pictures[0] is not video.frame or self._pictures[1] is not mask:
            self._pictures = (video.frame, mask, *local_pictures(video.frame, mask))
        sent, camera = self._pictures[2:]
        surface.blit(sent, at)
        surface.blit(camera, (at[0] + 166, at[1]))
        surface.blit(self.text("camera", DIM), (at[0] + 166, at[1] + THUMB[1] + 2))

    def draw_visibility(self, surface: pygame.Surface, rect: pygame.Rect) -> None:
        panel(surface, rect, self.text, "visibility")
        video = self.session.video
        if video is None:
            surface.blit(self.text("no video to segment", DIM), (rect.x + PAD, rect.y + LINE + 4))
            return
        threshold = video.segmenter.config.threshold
        self.threshold.value = threshold
        surface.blit(self.text(f"threshold {threshold}"), (rect.x + PAD, rect.y + LINE + 4))
        self.threshold.draw(surface)
        self.capture.lit = video.background_wanted
        self.capture.draw(surface, self.text.font)

    def draw_audio(self, surface: pygame.Surface, rect: pygame.Rect) -> None:
        audio = self.session.audio
        panel(surface, rect, self.text, "audio: level, volume")
        levels = (audio.mic_level, audio.speaker_level)
        for (name, meter), level in zip(self.meters.items(), levels, strict=True):
            surface.blit(self.text(name[:3]), (rect.x + PAD, meter.y - 2))
            draw_meter(surface, meter, level)
        self.mic_volume.value, self.speaker_volume.value = audio.mic_volume, audio.speaker_volume
        self.mic_volume.draw(surface)
        self.speaker_volume.draw(surface)
        self.mute.label = "muted" if audio.muted else "mute"
        self.mute.lit = audio.muted
        self.mute.draw(surface, self.text.font)


def overlay_lines(session: Session, fps: float) -> list[str]:
    """The FPS and network overlay: frame rate, traffic, who is decoded, groups, world."""
    net, table = session.net, session.table
    names = session.compiled.world.room_names if session.compiled else ()
    groups = ", ".join(names[r] for r in sorted(session.rooms_in_reach) if r < len(names))
    decoding = table.decode_video
    decoded = len(table.participants) if decoding is None else len(decoding)
    version = session.assembled.version if session.assembled else 0
    shared = session.link.shared
    stream = "up" if shared.connected else "down, retrying"
    return [
        f"{fps:5.1f} fps",
        f"sent {net.sent_packets} packets, {net.sent_bytes / 1024:.0f} KiB",
        f"received {net.received_packets} packets, {net.received_bytes / 1024:.0f} KiB",
        f"people {len(table.participants)}, decoding {decoded}, malformed {table.malformed}",
        f"groups: {groups or '-'}",
        f"world version {version}, scene stream {stream}, repairs {shared.repairs}",
    ]


def draw_overlay(surface: pygame.Surface, rect: pygame.Rect, text: TextCache,
                 lines: list[str]) -> None:  # fmt: skip
    shade = pygame.Surface((min(rect.width, 300), LINE * len(lines) + PAD), pygame.SRCALPHA)
    shade.fill((0, 0, 0, 160))
    surface.blit(shade, rect.topleft)
    for i, line in enumerate(lines):
        surface.blit(text(line), (rect.x + PAD, rect.y + 2 + i * LINE))


def draw_map_caption(surface: pygame.Surface, rect: pygame.Rect, session: Session,
                     text: TextCache) -> None:  # fmt: skip
    """Name the rooms whose groups we are in (the map fills them) under the map's title."""
    names = session.compiled.world.room_names if session.compiled else ()
    joined = [names[r] for r in sorted(session.rooms_in_reach) if r < len(names)]
    surface.blit(text("map", DIM), (rect.x + PAD, rect.y + 2))
    caption = text("groups: " + (", ".join(joined) or "none"), DIM)
    visible = pygame.Rect(0, 0, rect.width - 2 * PAD, LINE)
    surface.blit(caption, (rect.x + PAD, rect.bottom - LINE), visible)
