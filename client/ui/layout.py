"""Where the paper's seven regions sit in a window of a given size.

The 3D view takes what the fixed-size panels leave: the chat dialogue runs under it, and the
side column stacks the map (which stretches), the local video, the visibility control, the
audio control and the navigation panel. A pure function of the window size, so a resize is a
new layout and tests can find every region.
"""

from __future__ import annotations

from dataclasses import dataclass

import pygame

SIDE_WIDTH = 280
CHAT_HEIGHT = 150
LOCAL_VIDEO_HEIGHT = 140
VISIBILITY_HEIGHT = 64
AUDIO_HEIGHT = 92
NAVIGATION_HEIGHT = 104
MIN_MAP_HEIGHT = 80
MIN_VIEW = (160, 120)
MIN_WINDOW = (
    MIN_VIEW[0] + SIDE_WIDTH,
    max(MIN_VIEW[1] + CHAT_HEIGHT, MIN_MAP_HEIGHT + LOCAL_VIDEO_HEIGHT + VISIBILITY_HEIGHT
        + AUDIO_HEIGHT + NAVIGATION_HEIGHT),
)  # fmt: skip


@dataclass(frozen=True)
class Layout:
    size: tuple[int, int]
    view: pygame.Rect
    chat: pygame.Rect
    map: pygame.Rect
    local_video: pygame.Rect
    visibility: pygame.Rect
    audio: pygame.Rect
    navigation: pygame.Rect

    def regions(self) -> dict[str, pygame.Rect]:
        return {name: getattr(self, name) for name in REGIONS}


REGIONS = ("view", "chat", "map", "local_video", "visibility", "audio", "navigation")


def window_size_for(view_width: int, view_height: int) -> tuple[int, int]:
    """The window whose 3D view is exactly `view_width` x `view_height`."""
    width = max(view_width, MIN_VIEW[0]) + SIDE_WIDTH
    height = max(view_height + CHAT_HEIGHT, MIN_WINDOW[1])
    return width, height


def layout(width: int, height: int) -> Layout:
    width, height = max(width, MIN_WINDOW[0]), max(height, MIN_WINDOW[1])
    left = width - SIDE_WIDTH
    view = pygame.Rect(0, 0, left, height - CHAT_HEIGHT)
    chat = pygame.Rect(0, view.bottom, left, CHAT_HEIGHT)
    fixed = (LOCAL_VIDEO_HEIGHT, VISIBILITY_HEIGHT, AUDIO_HEIGHT, NAVIGATION_HEIGHT)
    map_rect = pygame.Rect(left, 0, SIDE_WIDTH, height - sum(fixed))
    stacked, top = [], map_rect.bottom
    for panel_height in fixed:
        stacked.append(pygame.Rect(left, top, SIDE_WIDTH, panel_height))
        top += panel_height
    return Layout((width, height), view, chat, map_rect, *stacked)
