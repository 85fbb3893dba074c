"""The pygame window: the paper's seven regions around one session.

`Window.frame(now)` is one round: take pygame's events, turn held keys and held on-screen
arrows into motion, step the session (the same loop headless runs use), draw. While the user
moves, the 3D view is interlaced: each frame draws every other row, alternating, so walking
stays smooth at half the raycasting cost; standing still draws whole frames.
"""

from __future__ import annotations

import time

import numpy as np
import pygame

from client.render.renderer import Renderer
from client.session import Session
from client.ui.layout import layout, window_size_for
from client.ui.panels import LINE, PANEL, Panels, draw_map_caption, draw_overlay, overlay_lines
from client.ui.widgets import Arrow

BACKGROUND = (16, 16, 20)
FPS_SMOOTHING = 0.1
# Keyboard accelerators: key -> (forward, strafe, turn), as the on-screen arrows.
KEYS = {
    pygame.K_UP: Arrow.FORWARD, pygame.K_w: Arrow.FORWARD,
    pygame.K_DOWN: Arrow.BACK, pygame.K_s: Arrow.BACK,
    pygame.K_LEFT: Arrow.TURN_LEFT, pygame.K_a: Arrow.TURN_LEFT,
    pygame.K_RIGHT: Arrow.TURN_RIGHT, pygame.K_d: Arrow.TURN_RIGHT,
    pygame.K_q: Arrow.STRAFE_LEFT, pygame.K_e: Arrow.STRAFE_RIGHT,
}  # fmt: skip


class Window:
    def __init__(self, session: Session, size: tuple[int, int] | None = None,
                 interlace: bool = True) -> None:  # fmt: skip
        pygame.display.init()
        pygame.font.init()
        pygame.display.set_caption(f"cuvr: {session.config.name} in {session.config.world}")
        self.session = session
        self.interlace = interlace
        self.size = size or window_size_for(session.config.width, session.config.height)
        self.screen = pygame.display.set_mode(self.size, pygame.RESIZABLE)
        self.panels = Panels(session)
        self.held_keys: set[int] = set()
        self.show_overlay = False
        self.running = True
        self.fps = 0.0
        self.frames = 0
        self._phase = 0
        self._last_frame: float | None = None
        self._relayout(self.size)

    def _relayout(self, size: tuple[int, int]) -> None:
        self.layout = layout(*size)
        if self.layout.size != tuple(size):
            self.screen = pygame.display.set_mode(self.layout.size, pygame.RESIZABLE)
        self.size = self.layout.size
        view, plan = self.layout.view, self.map_area
        self.renderer = Renderer(view.width, view.height)
        self.view_pixels = np.zeros((view.height, view.width, 3), np.uint8)
        self.map_pixels = np.zeros((plan.height, plan.width, 3), np.uint8)
        # Surfaces over the arrays' memory: drawing into the arrays updates them, no copies.
        self._view_surface = pygame.image.frombuffer(self.view_pixels, view.size, "RGB")
        self._map_surface = pygame.image.frombuffer(self.map_pixels, plan.size, "RGB")
        self._whole_frame_due = True  # a new view buffer has no rows to keep from before
        self.panels.place(self.layout)

    @property
    def map_area(self) -> pygame.Rect:
        """The map picture: the map region less its title and caption lines."""
        rect = self.layout.map
        return pygame.Rect(rect.x + 1, rect.y + LINE, rect.width - 2,
                           rect.height - 2 * LINE)  # fmt: skip

    # -- input ---------------------------------------------------------------------------

    def handle(self, event: pygame.event.Event, now: float) -> None:
        if event.type == pygame.QUIT:
            self.running = False
        elif event.type == pygame.VIDEORESIZE:
            self.screen = pygame.display.set_mode(event.size, pygame.RESIZABLE)
            self._relayout(event.size)
        elif event.type in (pygame.KEYDOWN, pygame.KEYUP):
            self._key(event, now)
        elif event.type == pygame.TEXTINPUT and self.panels.chat_focused:
            self.panels.chat_input += event.text
        elif event.type in (pygame.MOUSEBUTTONDOWN, pygame.MOUSEBUTTONUP, pygame.MOUSEMOTION):
            if event.type == pygame.MOUSEBUTTONDOWN:
                self.panels.chat_focused = self.layout.chat.collidepoint(event.pos)
            self.panels.handle(event)

    def _key(self, event: pygame.event.Event, now: float) -> None:
        panels = self.panels
        if event.type == pygame.KEYUP:
            self.held_keys.discard(event.key)
        elif panels.chat_focused:
            if event.key in (pygame.K_RETURN, pygame.K_KP_ENTER):
                panels.send_chat(now)
                panels.chat_focused = False
            elif event.key == pygame.K_ESCAPE:
                panels.chat_input, panels.chat_focused = "", False
            elif event.key == pygame.K_BACKSPACE:
                panels.chat_input = panels.chat_input[:-1]
        elif event.key in (pygame.K_RETURN, pygame.K_KP_ENTER, pygame.K_t):
            panels.chat_focused = True
            self.held_keys.clear()
        elif event.key == pygame.K_F3:
            self.show_overlay = not self.show_overlay
        elif event.key == pygame.K_ESCAPE:
            self.running = False
        else:
            self.held_keys.add(event.key)

    def _apply_motion(self) -> None:
        asked = [KEYS[k] for k in self.held_keys if k in KEYS]
        if self.panels.arrows.held is not None:
            asked.append(self.panels.arrows.held)
        motion = self.session.motion
        forward, strafe, turn = (sum(a.value[i] for a in asked) for i in range(3))
        motion.forward = max(-1.0, min(1.0, forward))
        motion.strafe = max(-1.0, min(1.0, strafe))
        motion.turn = max(-1.0, min(1.0, turn))

    # -- one round -------------------------------------------------------------------------

    def frame(self, now: float) -> None:
        for event in pygame.event.get():
            self.handle(event, now)
        self._apply_motion()
        self.session.step(now, time.monotonic)
        self.draw(now)
        pygame.display.flip()
        self._count(now)

    def _count(self, now: float) -> None:
        if self._last_frame is not None and now > self._last_frame:
            rate = 1.0 / (now - self._last_frame)
            self.fps = rate if not self.fps else self.fps + FPS_SMOOTHING * (rate - self.fps)
        self._last_frame = now
        self.frames += 1

    def draw(self, now: float) -> None:
        session, screen, regions = self.session, self.screen, self.layout
        screen.fill(BACKGROUND)
        phase = -1
        if self.interlace and session.moving and not self._whole_frame_due:
            phase, self._phase = self._phase, 1 - self._phase
        self._whole_frame_due = False
        self.renderer.render(session.compiled, session.camera(), session.sprites(now),
                             out=self.view_pixels, interlace_phase=phase)  # fmt: skip
        screen.blit(self._view_surface, regions.view.topleft)
        if self.show_overlay:
            lines = overlay_lines(session, self.fps)
            draw_overlay(screen, regions.view, self.panels.text, lines)
        session.draw_map(self.map_pixels, now)
        screen.fill(PANEL, regions.map)
        screen.blit(self._map_surface, self.map_area.topleft)
        draw_map_caption(screen, regions.map, session, self.panels.text)
        self.panels.draw(screen, regions)

    def screenshot(self) -> np.ndarray:
        """The window as an (H, W, 3) RGB array."""
        return np.ascontiguousarray(pygame.surfarray.array3d(self.screen).swapaxes(0, 1))

    def close(self) -> None:
        pygame.display.quit()


def run_window(session: Session, max_fps: float = 120.0) -> None:
    """Open the window on a connected session and run until the user quits."""
    try:
        window = Window(session)
    except pygame.error as error:
        raise RuntimeError(
            f"cannot open a window ({error}); set DISPLAY, or run with --headless"
        ) from None
    clock = pygame.time.Clock()
    try:
        while window.running:
            window.frame(time.monotonic())
            clock.tick(max_fps)
    finally:
        window.close()
