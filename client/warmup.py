"""Compile the client's numba kernels, or load them from numba's on-disk cache, before a session
starts: on a fresh install the first frame would otherwise stall for the compiler (about a
minute on two cores), and a timed tour or a walking bot would lose that minute.

`python -m client.warmup` does it once at set-up (`make`); `warm_up()` is cheap once cached.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from numba.core import event

from client.audio.mixer import Sources, SpatialMixer
from client.audio.spatial import Listener
from client.outgoing import LocalVideo
from client.render.renderer import Camera, Renderer
from client.render.sprites import Sprite
from client.video.capture import SyntheticScene, SyntheticSource
from protocol import cuseeme
from worlds.compiled import CompiledWorld, compile_world
from worlds.synthetic import lattice_world


@dataclass(frozen=True)
class WarmUp:
    seconds: float
    compiled: int  # kernels numba compiled because its cache did not hold them


def warm_up() -> WarmUp:
    """Run every kernel a client uses once, on a tiny world. Compiles are counted from numba's
    own events rather than guessed from the time taken: loading a cached kernel on a busy
    machine can take as long as a small compile."""
    start = time.perf_counter()
    with event.install_recorder("numba:compile") as compiles:
        _run_every_kernel()
    compiled = sum(1 for _, happened in compiles.buffer if happened.is_start)
    return WarmUp(time.perf_counter() - start, compiled)


def _run_every_kernel() -> None:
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
    done = warm_up()
    print(f"kernels ready in {done.seconds:.1f} s ({done.compiled} compiled, the rest cached)")


if __name__ == "__main__":
    main()
