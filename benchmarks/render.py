"""Renderer throughput, side by side with its peers, in one run.

    .venv/bin/python benchmarks/render.py [--quick]

Frames are timed along a fixed camera path per world (a full turn at the first player
start, then seeded random poses in rooms): per frame size, every configuration's pose i is
timed back to back, best of three, so that the machine's load falls on all alike; medians
over the path. Times are the CPU time of the thread doing the work (of the process, for
Embree), since the two cores are shared with other jobs; one and two threads compared
against each other are wall time.
Peers: Embree (trimesh) casting one primary ray per pixel of the same view, `np.copyto` of a
frame, Chocolate Doom's `-timedemo demo1` under Xvfb (its own wall-clock figure). One thread,
and two (numba prange over columns).
Two synthetic 100k-wall worlds against MAP01: `lattice_world(50, 50, segments=20)`, one open
field where every wall is a portal (the worst case: no column closes before the world's
edge), and `building_world(50, 50, segments=8)`, rooms behind solid walls joined by doorways.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

# The repository before this folder: benchmarks/client.py must not shadow the client package.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from client.render.renderer import Camera, Renderer, camera_in_room
from client.render.sprites import Sprite, default_bitmap
from worlds.compiled import CompiledWorld, compile_world
from worlds.geometry import room_meshes
from worlds.model import ThingKind
from worlds.synthetic import building_world, lattice_world

FREEDOOM2 = Path("/usr/share/games/doom/freedoom2.wad")
SIZES = ((320, 200), (640, 480), (1280, 720))
DOOM_EYE = 41 / 32
TIMEDEMO = re.compile(r"timed (\d+) gametics in (\d+) realtics \(([\d.]+) fps\)")


def freedoom_map(name: str) -> CompiledWorld:
    from worlds.doom import import_map, texture_images
    from worlds.wad import read_wad

    wad = read_wad(FREEDOOM2)
    doom_map = import_map(wad, name)
    return compile_world(doom_map.world, dict(texture_images(wad, doom_map)))


def camera_path(compiled: CompiledWorld, frames: int, eye: float) -> list[Camera]:
    """Half the frames turn a full circle at the first spawn (or the world's middle), half
    stand at seeded random points of rooms tall enough to stand in."""
    things = compiled.world.things
    spawns = things[things["kind"] == ThingKind.SPAWN]
    if len(spawns):
        x, y = float(spawns[0]["x"]), float(spawns[0]["y"])
    else:
        x, y = compiled.room_bounds[0, :2] + 0.5 * np.ptp(compiled.room_bounds[0].reshape(2, 2), 0)
    turn = [camera_in_room(compiled, x, y, 2 * math.pi * i / (frames // 2), eye)
            for i in range(frames // 2)]  # fmt: skip
    rng = np.random.default_rng(1996)
    rooms = compiled.world.rooms
    tall = np.flatnonzero(rooms["ceiling"] - rooms["floor"] > eye + 0.1)
    wander: list[Camera] = []
    while len(wander) < frames - len(turn):
        room = int(rng.choice(tall))
        x0, y0, x1, y1 = compiled.room_bounds[room]
        px, py = rng.uniform(x0, x1), rng.uniform(y0, y1)
        if compiled.room_at(px, py) == room:
            wander.append(camera_in_room(compiled, px, py, rng.uniform(-math.pi, math.pi), eye))
    return turn + wander


@dataclass(frozen=True, eq=False)
class Variant:
    """One measured configuration: a renderer drawing a world along a path."""

    renderer: Renderer
    world: CompiledWorld
    path: list[Camera]
    sprites_for: Callable[[Camera], list[Sprite]] | None = None
    painter: bool = False
    interlace_phase: int = -1
    wall_clock: bool = False  # else the rendering thread's CPU time (preemption not counted)

    def clock(self) -> Callable[[], float]:
        return time.perf_counter if self.wall_clock else time.thread_time


def interleaved_ms(variants: dict[str, Variant], passes: int = 3) -> dict[str, float]:
    """Median ms per frame of each variant. Pose i of every variant is timed back to back,
    `passes` times, keeping the best: other jobs' load falls on all variants alike, and a
    pass another process preempts does not count."""
    outs = {name: np.zeros((v.renderer.height, v.renderer.width, 3), np.uint8)
            for name, v in variants.items()}  # fmt: skip
    for name, v in variants.items():  # warm: tables, caches, compiled kernels
        v.renderer.render(v.world, v.path[0], out=outs[name])
    frames = min(len(v.path) for v in variants.values())
    best = {name: np.full(frames, np.inf) for name in variants}
    for i in range(frames):
        poses = {name: (v.path[i], v.sprites_for(v.path[i]) if v.sprites_for else ())
                 for name, v in variants.items()}  # fmt: skip
        for _ in range(passes):
            for name, v in variants.items():
                camera, sprites = poses[name]
                clock = v.clock()
                start = clock()
                v.renderer.render(v.world, camera, sprites, out=outs[name], painter=v.painter,
                                  interlace_phase=v.interlace_phase)  # fmt: skip
                best[name][i] = min(best[name][i], clock() - start)
    return {name: float(np.median(seconds) * 1000) for name, seconds in best.items()}


def participants(count: int) -> Callable[[Camera], list[Sprite]]:
    """`count` segmented 160x120 video planes spread across the view, 1.5 to 4 m ahead."""
    rng = np.random.default_rng(7)
    mask = default_bitmap() > 0
    frames = []
    for _ in range(count):
        frame = rng.integers(1, 16, (120, 160)).astype(np.uint8)
        frame[~mask] = 0
        frames.append(frame)

    def around(camera: Camera) -> list[Sprite]:
        sprites = []
        for i, frame in enumerate(frames):
            bearing = camera.yaw + math.radians(40) * (2 * i / max(count - 1, 1) - 1)
            distance = 1.5 + 2.5 * (i % 5) / 4
            x = camera.x + distance * math.cos(bearing)
            y = camera.y + distance * math.sin(bearing)
            sprites.append(Sprite(x, y, camera.z - DOOM_EYE, 0.8, 0.6, bearing + math.pi, frame,
                                  True))  # fmt: skip
        return sprites

    return around


def embree_frame_seconds(compiled: CompiledWorld, camera: Camera, width: int, height: int):
    """One primary ray per pixel of the same view, first hits only (Embree via trimesh)."""
    triangles = []
    for mesh in room_meshes(compiled.world):
        quads = mesh.wall_quads
        triangles += [quads[:, [0, 1, 2]], quads[:, [0, 2, 3]], mesh.floor, mesh.ceiling]
    triangles = np.concatenate([t for t in triangles if len(t)])
    mesh = trimesh.Trimesh(triangles.reshape(-1, 3), np.arange(len(triangles) * 3).reshape(-1, 3),
                           process=False)  # fmt: skip
    focal = (width / 2) / math.tan(math.radians(camera.fov_degrees) / 2)
    cols = (width / 2 - (np.arange(width) + 0.5)) / focal
    rows = (height / 2 - (np.arange(height) + 0.5)) / focal
    fx, fy = math.cos(camera.yaw), math.sin(camera.yaw)
    k, v = np.meshgrid(cols, rows)
    directions = np.stack([fx - k * fy, fy + k * fx, v], axis=-1).reshape(-1, 3)
    origins = np.tile([camera.x, camera.y, camera.z], (len(directions), 1))
    caster = RayMeshIntersector(mesh)
    caster.intersects_first(origins[:10], directions[:10])  # build the BVH outside the timing
    times = []
    for _ in range(3):
        start = time.process_time()  # all of Embree's threads, if it uses several
        hits = caster.intersects_first(origins, directions)
        times.append(time.process_time() - start)
    return min(times), float(np.mean(hits >= 0)), len(triangles)


def chocolate_doom_fps(timeout: float = 180.0) -> tuple[float, str]:
    """Chocolate Doom's timedemo fps under Xvfb; it opens a blocking box after printing."""
    # Debian installs games in /usr/games, which a non-login shell's PATH may lack.
    doom = shutil.which("chocolate-doom", path=f"{os.environ.get('PATH', '')}:/usr/games")
    if doom is None:
        return math.nan, "chocolate-doom not found (Debian package chocolate-doom)"
    command = ["xvfb-run", "-a", doom, "-iwad", str(FREEDOOM2), "-timedemo", "demo1",
               "-nosound"]  # fmt: skip
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True, start_new_session=True)  # fmt: skip
    deadline = time.monotonic() + timeout
    line = ""
    try:
        for line in process.stdout:
            match = TIMEDEMO.search(line)
            if match:
                return float(match.group(3)), line.strip()
            if time.monotonic() > deadline:
                break
        return math.nan, line.strip() or "no timedemo line"
    finally:
        os.killpg(process.pid, signal.SIGTERM)
        process.wait(timeout=10)


def walls_crossed(compiled: CompiledWorld, renderer: Renderer, cameras: list[Camera]) -> float:
    """Mean walls each column's eye ray crosses up to its depth: how much a view sees."""
    out = np.zeros((renderer.height, renderer.width, 3), np.uint8)
    counts = []
    for camera in cameras:
        depth = renderer.render(compiled, camera, out=out).copy()
        focal = (renderer.width / 2) / math.tan(math.radians(camera.fov_degrees) / 2)
        fx, fy = math.cos(camera.yaw), math.sin(camera.yaw)
        for c in range(0, renderer.width, 8):
            k = (renderer.width / 2 - (c + 0.5)) / focal
            dx, dy = fx - k * fy, fy + k * fx
            reach = depth[c] * math.hypot(dx, dy) if np.isfinite(depth[c]) else np.inf
            counts.append(len(compiled.walls_along_ray(camera.x, camera.y, dx, dy, reach)[0]))
    return float(np.mean(counts))


def copy_ms(width: int, height: int) -> float:
    frame = np.zeros((height, width, 3), np.uint8)
    target = np.empty_like(frame)
    copies = []
    for _ in range(200):
        start = time.thread_time()
        np.copyto(target, frame)
        copies.append(time.thread_time() - start)
    return float(np.median(copies) * 1000)


@dataclass(frozen=True)
class SizeFigures:
    """One frame size's medians (ms) and ratios, all measured in this run."""

    width: int
    height: int
    map01: float
    map12: float
    one_thread_beside_two: float  # MAP01, timed alongside two_threads
    two_threads: float
    people: float
    lattice: float
    building: float
    painter: float
    interlaced: float
    embree: float
    ours_same_view: float
    copy: float

    @property
    def people_added(self) -> float:
        return self.people / self.map01 - 1


def measure_size(worlds, paths, width: int, height: int) -> SizeFigures:
    def along(name: str, threads: int = 1, **options) -> Variant:
        # A renderer per variant: a renderer keeps one world's tables at a time.
        return Variant(Renderer(width, height, threads), worlds[name], paths[name], **options)

    start = paths["MAP01"][0]
    embree_s, _, _ = embree_frame_seconds(worlds["MAP01"], start, width, height)
    ms = interleaved_ms({
        "map01": along("MAP01"),
        "map12": along("MAP12"),
        "people": along("MAP01", sprites_for=participants(20)),
        "lattice": along("lattice100k"),
        "building": along("building100k"),
        "painter": along("MAP01", painter=True),
        "interlaced": along("MAP01", interlace_phase=0),
    })  # fmt: skip
    # Apart from the rest: OpenMP's idle workers spin for a while after each parallel frame.
    threads = interleaved_ms({"one": along("MAP01", wall_clock=True),
                              "two": along("MAP01", threads=2, wall_clock=True)})  # fmt: skip
    same_view = Variant(Renderer(width, height), worlds["MAP01"], [start] * 5)
    return SizeFigures(width, height, embree=embree_s * 1000,
                       ours_same_view=interleaved_ms({"ours": same_view})["ours"],
                       copy=copy_ms(width, height), one_thread_beside_two=threads["one"],
                       two_threads=threads["two"], **ms)  # fmt: skip


def report_size(f: SizeFigures) -> None:
    size = f"{f.width}x{f.height}"
    print(f"\n{size}, medians over the path, 1 thread unless said:")
    print(f"  MAP01 {f.map01:7.2f} ms {1000 / f.map01:6.0f} fps (target >= 300 at 640x480)")
    print(f"  MAP12 {f.map12:7.2f} ms {1000 / f.map12:6.0f} fps; MAP12/MAP01 "
          f"{f.map12 / f.map01:.2f}x (target <= 1.5x)")  # fmt: skip
    print(f"  MAP01 2 threads {f.two_threads:7.2f} ms {1000 / f.two_threads:6.0f} fps "
          f"(speed-up {f.one_thread_beside_two / f.two_threads:.2f}x over 1 thread's "
          f"{f.one_thread_beside_two:.2f} ms timed alongside)")  # fmt: skip
    print(f"  +20 masked 160x120 participants: {f.people:.2f} ms ({f.people_added * 100:+.0f}%,"
          " target <= +30%)")  # fmt: skip
    print(f"  100k walls, open-field lattice (worst case) {f.lattice:.2f} ms, lattice/MAP01 "
          f"{f.lattice / f.map01:.2f}x; building (rooms and doorways) {f.building:.2f} ms, "
          f"building/MAP01 {f.building / f.map01:.2f}x (target <= 2x)")  # fmt: skip
    print(f"  painter's {f.painter:.2f} ms; painter/front-to-back {f.painter / f.map01:.2f}x")
    print(f"  interlaced field {f.interlaced:.2f} ms; field/full {f.interlaced / f.map01:.2f}x")
    rays = f.width * f.height
    print(
        f"  Embree {rays:,} primary rays {f.embree:.1f} ms vs ours {f.ours_same_view:.2f} ms "
        f"for the same view: ours {f.embree / f.ours_same_view:.0f}x faster (target >= 20x)"
    )
    print(f"  np.copyto of the frame {f.copy:.3f} ms; our frame = {f.map01 / f.copy:.0f} copies")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a shorter path, no Chocolate Doom")
    args = parser.parse_args()
    frames = 24 if args.quick else 60
    print(f"load average before: {os.getloadavg()[0]:.2f} (2 cores shared with other jobs)")

    worlds = {"MAP01": freedoom_map("MAP01"), "MAP12": freedoom_map("MAP12"),
              "lattice100k": compile_world(lattice_world(50, 50, segments=20)),
              "building100k": compile_world(building_world(50, 50, segments=8))}  # fmt: skip
    paths = {name: camera_path(w, frames, DOOM_EYE if name.startswith("MAP") else 1.6)
             for name, w in worlds.items()}  # fmt: skip
    for name, w in worlds.items():
        print(f"{name}: {len(w.world.walls)} walls, {len(w.world.rooms)} rooms")
    figures = {}
    for width, height in SIZES:
        figures[width, height] = f = measure_size(worlds, paths, width, height)
        report_size(f)

    probe = Renderer(640, 480)
    seen = {name: walls_crossed(worlds[name], probe, paths[name])
            for name in ("MAP01", "lattice100k", "building100k")}  # fmt: skip
    f640 = figures[640, 480]
    big = {"lattice100k": f640.lattice, "building100k": f640.building}
    per_wall = {name: (ms / seen[name]) / (f640.map01 / seen["MAP01"])
                for name, ms in big.items()}  # fmt: skip
    print(f"\nwalls an eye ray crosses per column: lattice {seen['lattice100k']:.1f}, building "
          f"{seen['building100k']:.1f}, MAP01 {seen['MAP01']:.1f}; 640x480 frame time per wall "
          f"crossed against MAP01: lattice {per_wall['lattice100k']:.2f}x, building "
          f"{per_wall['building100k']:.2f}x (cost follows what is visible)")  # fmt: skip

    doom_fps = math.nan
    if args.quick:
        print("Chocolate Doom: skipped (--quick)")
    else:
        doom_fps, line = chocolate_doom_fps()
        print(f"Chocolate Doom timedemo demo1 (320x200 software renderer, game logic and window "
              f"blit included): {line}")  # fmt: skip
    ours_320 = 1000 / figures[320, 200].map01
    print(f"ours MAP01 320x200 {ours_320:.0f} fps, Chocolate Doom {doom_fps:.0f} fps: "
          f"{ours_320 / doom_fps:.2f}x")  # fmt: skip
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    print(
        f"SUMMARY render 640x480: MAP01 {1000 / f640.map01:.0f} fps 1 thread (target >= 300), "
        f"{1000 / f640.two_threads:.0f} fps 2 threads; +20 participants "
        f"{f640.people_added * 100:+.0f}% (<= +30%); MAP12/MAP01 {f640.map12 / f640.map01:.2f}x "
        f"(<= 1.5); 100k walls/MAP01 lattice {f640.lattice / f640.map01:.2f}x, building "
        f"{f640.building / f640.map01:.2f}x (<= 2); Embree/ours "
        f"{f640.embree / f640.ours_same_view:.0f}x (>= 20); painter/f2b "
        f"{f640.painter / f640.map01:.2f}x; frame = {f640.map01 / f640.copy:.0f} np.copyto; "
        f"Chocolate Doom {doom_fps:.0f} fps vs ours {ours_320:.0f} at 320x200"
    )


if __name__ == "__main__":
    main()
