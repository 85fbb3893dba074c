"""Regenerate the renderer's golden images: `.venv/bin/python tests/render/make_goldens.py`.

Each sample world is drawn from its first spawn point (eye 1.6 m, 160x120, 90 degrees) with
its exhibits. Run it only after checking by eye that a changed image is right.
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from client.render.renderer import Renderer, camera_in_room
from tools.world_commands.render import load_compiled, world_exhibits
from worlds import samples
from worlds.model import ThingKind

GOLDEN_DIR = Path(__file__).resolve().parent / "goldens"
WIDTH, HEIGHT = 160, 120


def render_sample(name: str) -> np.ndarray:
    compiled = load_compiled(samples.path(name))
    things = compiled.world.things
    start = things[things["kind"] == ThingKind.SPAWN][0]
    camera = camera_in_room(compiled, float(start["x"]), float(start["y"]), float(start["angle"]))
    frame = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    Renderer(WIDTH, HEIGHT).render(compiled, camera, world_exhibits(compiled), out=frame)
    return frame


def main() -> None:
    GOLDEN_DIR.mkdir(exist_ok=True)
    for name in samples.list_samples():
        path = GOLDEN_DIR / f"{name}.png"
        cv2.imwrite(str(path), cv2.cvtColor(render_sample(name), cv2.COLOR_RGB2BGR))
        print(path)


if __name__ == "__main__":
    main()
