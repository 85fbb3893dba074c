"""The few controls the panels need: a slider, a button, a level meter and the arrow pad.

Each control owns its rectangle (set by the panel from the layout) and reads pygame mouse
events; none holds session state, so the window decides what a change means.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import pygame

TRACK = (70, 70, 84)
KNOB = (230, 230, 240)
FACE = (60, 64, 80)
FACE_HELD = (110, 140, 200)
EDGE = (150, 150, 170)
TEXT = (235, 235, 235)
METER_EMPTY = (40, 40, 48)
METER_FILL = (80, 200, 90)
METER_LOUD = (230, 90, 60)
LOUD_LEVEL = 0.8  # past this the meter's bar turns red: the signal is near clipping
KNOB_WIDTH = 8


@dataclass
class Slider:
    low: float
    high: float
    value: float
    rect: pygame.Rect = field(default_factory=pygame.Rect)
    dragging: bool = False

    def fraction(self) -> float:
        return (self.value - self.low) / (self.high - self.low)

    def knob_x(self) -> int:
        return self.rect.x + round(self.fraction() * (self.rect.width - 1))

    def handle(self, event: pygame.event.Event) -> bool:
        """True when the value changed."""
        if event.type == pygame.MOUSEBUTTONDOWN and event.button == 1:
            self.dragging = self.rect.collidepoint(event.pos)
        elif event.type == pygame.MOUSEBUTTONUP and event.button == 1:
            self.dragging = False
            return False
        if not (self.dragging and event.type in (pygame.MOUSEBUTTONDOWN, pygame.MOUSEMOTION)):
            return False
        share = (event.pos[0] - self.rect.x) / max(1, self.rect.width - 1)
        value = self.low + min(1.0, max(0.0, share)) * (self.high - self.low)
        changed, self.value = value != self.value, value
        return changed

    def draw(self, surface: pygame.Surface) -> None:
        track = self.rect.inflate(0, -self.rect.height + 4)
        pygame.draw.rect(surface, TRACK, track)
        knob = pygame.Rect(0, self.rect.y, KNOB_WIDTH, self.rect.height)
        knob.centerx = self.knob_x()
        pygame.draw.rect(surface, KNOB, knob)


@dataclass
class Button:
    label: str
    rect: pygame.Rect = field(default_factory=pygame.Rect)
    lit: bool = False  # drawn pressed (a toggle that is on)

    def clicked(self, event: pygame.event.Event) -> bool:
        return (event.type == pygame.MOUSEBUTTONDOWN and event.button == 1
                and self.rect.collidepoint(event.pos))  # fmt: skip

    def draw(self, surface: pygame.Surface, font: pygame.font.Font) -> None:
        pygame.draw.rect(surface, FACE_HELD if self.lit else FACE, self.rect)
        pygame.draw.rect(surface, EDGE, self.rect, 1)
        text = font.render(self.label, True, TEXT)
        surface.blit(text, text.get_rect(center=self.rect.center))


def draw_meter(surface: pygame.Surface, rect: pygame.Rect, level: float) -> int:
    """A horizontal bar filled to `level` (0..1); returns the filled width in pixels."""
    pygame.draw.rect(surface, METER_EMPTY, rect)
    filled = round(min(1.0, max(0.0, level)) * rect.width)
    if filled:
        colour = METER_LOUD if level > LOUD_LEVEL else METER_FILL
        pygame.draw.rect(surface, colour, (rect.x, rect.y, filled, rect.height))
    return filled


class Arrow(enum.Enum):
    """The navigation panel's arrows: (forward, strafe, turn) each asks for while held."""

    STRAFE_LEFT = (0, -1, 0)
    FORWARD = (1, 0, 0)
    STRAFE_RIGHT = (0, 1, 0)
    TURN_LEFT = (0, 0, 1)
    BACK = (-1, 0, 0)
    TURN_RIGHT = (0, 0, -1)


# Arrow heads as unit-square polygons (y down), one per arrow, in Arrow's order.
_SHAPES = {
    Arrow.FORWARD: ((0.5, 0.15), (0.85, 0.7), (0.15, 0.7)),
    Arrow.BACK: ((0.5, 0.85), (0.85, 0.3), (0.15, 0.3)),
    Arrow.STRAFE_LEFT: ((0.15, 0.5), (0.7, 0.15), (0.7, 0.85)),
    Arrow.STRAFE_RIGHT: ((0.85, 0.5), (0.3, 0.15), (0.3, 0.85)),
    Arrow.TURN_LEFT: ((0.1, 0.55), (0.45, 0.2), (0.45, 0.4), (0.9, 0.4), (0.9, 0.7),
                      (0.45, 0.7), (0.45, 0.9)),
    Arrow.TURN_RIGHT: ((0.9, 0.55), (0.55, 0.2), (0.55, 0.4), (0.1, 0.4), (0.1, 0.7),
                       (0.55, 0.7), (0.55, 0.9)),
}  # fmt: skip


@dataclass
class ArrowPad:
    """Six arrows in two rows; an arrow acts for as long as the mouse button is held on it."""

    rects: dict[Arrow, pygame.Rect] = field(default_factory=dict)
    held: Arrow | None = None

    def place(self, area: pygame.Rect) -> None:
        size = min(area.width // 3, area.height // 2)
        left = area.centerx - 3 * size // 2
        self.rects = {
            arrow: pygame.Rect(left + (i % 3) * size, area.y + (i // 3) * size, size, size)
            for i, arrow in enumerate(Arrow)
        }

    def handle(self, event: pygame.event.Event) -> None:
        if event.type == pygame.MOUSEBUTTONDOWN and event.button == 1:
            self.held = next((a for a, r in self.rects.items() if r.collidepoint(event.pos)), None)
        elif event.type == pygame.MOUSEBUTTONUP and event.button == 1:
            self.held = None

    def draw(self, surface: pygame.Surface) -> None:
        for arrow, rect in self.rects.items():
            face = FACE_HELD if arrow is self.held else FACE
            pygame.draw.rect(surface, face, rect.inflate(-4, -4))
            shape = _SHAPES[arrow]
            points = [(rect.x + u * rect.width, rect.y + v * rect.height) for u, v in shape]
            pygame.draw.polygon(surface, TEXT, points)
