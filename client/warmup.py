"""Compile the client's numba kernels, or load them from numba's on-disk cache, before a session
starts: on a fresh install the first frame would otherwise stall for the compiler (about a
minute on two cores), and a timed tour or a walking bot would lose that minute.

`python -m client.warmup` does it once at set-up (`make`); `warm_up()` is cheap once cached.
"""

from __future__ import annotations

import math
import time

import numpy as np

from client.audio.mixer import Sources, SpatialMixer
from client.audio.spatial import Listener
from client.outgoing import LocalVideo
from client.render.renderer import Camera, Renderer
from client.render.sprites import Sprite
from client.video.capture import SyntheticScene, SyntheticSource
from protocol import cuseeme
from worlds.compiled import CompiledWorld, compile_world
from worlds.synthetic import lattice_world

SLOW_S = 2.0  # a warm-up longer than this was a compile, worth telling the user about


def warm_up() -> float:
    """Run every kernel a client uses once, on a tiny world; the seconds it took."""
    start = time.perf_counter()
    compiled = compile_world(lattice_world(2, 2))
    _render(compiled)
    mixer = SpatialMixer()
    mixer.set_world(compiled)
    here = Sources(np.array([0]), np.array([6.0]), np.array([2.0]), np.array([-1.0]),
                   np.array([0.0]))  # fmt: skip
    mixer.mix(Listener(1.0, 2.0, 0.0), here, np.zeros((1, 160), np.float32))
    scene = SyntheticScene(seed=0, noise_sigma=2.0)
    video = LocalVideo(SyntheticSource(scene))
    video.capture_background(scene.clean_frame(-1))
    canvas = cuseeme.CuSeeMeCanvas()
    for _ in range(2):
        for payload in video.next_payloads():
            canvas.apply(payload)
    return time.perf_counter() - start


def _render(compiled: CompiledWorld) -> None:
    renderer = Renderer(32, 24)
    frame = np.zeros((24, 32, 3), np.uint8)
    picture = np.full((120, 160), 5, np.uint8)
    people = [Sprite(6.0, 2.0, 0.0, 1.0, 0.75, math.pi, picture, segmented=True),
              Sprite(5.0, 5.0, 0.0, 1.0, 0.75, math.pi)]  # fmt: skip
    camera = Camera(1.0, 2.0, 1.6, 0.2)
    for painter, phase in ((False, -1), (False, 0), (True, -1)):
        renderer.render(compiled, camera, people, out=frame, painter=painter,
                        interlace_phase=phase)  # fmt: skip


def main() -> None:
    print("compiling the client's kernels (numba caches them: only the first run is slow)...")
    print(f"kernels ready in {warm_up():.1f} s")


if __name__ == "__main__":
    main()
