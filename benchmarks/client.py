"""The full client loop (the window's frame: events, session step, 3D view, map, panels) at
640x480 with 20 participants sending video and audio, beside the renderer alone.

    .venv/bin/python -m benchmarks.client [--rounds 5] [--seconds 3]

(As a module: run as a script, this file's name would shadow the `client` package.)

A real scene server process serves a 30 x 16 m hall. One light "swarm" process on the same
machine plays 20 participants standing in view: each sends segmented CU-SeeMe video at 10
fps, PCMU every 20 ms, a pose heartbeat and RTCP names, all on the hall's multicast group
(loopback). The client is a real session with its own synthetic camera (segmented) and voice,
driven by `client.ui.window.Window` under SDL's dummy driver. Reported, as medians of rounds:
frames/s of the loop unpaced, and per CPU second (what one whole core would give, whatever
else the machine runs); frames/s and CPU share (process CPU seconds per wall second, so
1.0 is one core) when paced at 60 fps; and the renderer alone drawing the same frame.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

import numpy as np
import pygame
from rich.progress import Progress

from client.outgoing import LocalVideo, Outgoing, WavVoice
from client.render.renderer import Renderer
from client.session import Session, SessionConfig
from client.ui.window import Window
from client.video.capture import SyntheticScene, SyntheticSource
from protocol import pose
from protocol.multicast import open_sender
from tools.demo import free_port, wait_for_server
from worlds.builder import RoomSpec, build_world, spawn
from worlds.usd_store import save_world

PEOPLE = 20
VIEW = (640, 480)
PACED_FPS = 60
TARGET_FPS = 60
VIDEO_FRAMES = 30  # encoded once, cycled by every participant
AUDIO_S, VIDEO_S, POSE_S = 0.02, 0.1, 1.0
MCAST_RANGE = "239.255.201.0/24"


def hall_world():
    room = RoomSpec("hall", [(0, 0), (30, 0), (30, 16), (0, 16)])
    return build_world([room], [spawn(1.5, 8, 0.0)], name="bench", base_group="239.255.201.0")


def places(count: int) -> list[tuple[float, float]]:
    """Five columns of four, staggered so the rows behind show between the rows in front, all
    inside the 90-degree view from the spawn and within the visibility radius (12 m)."""
    return [(4.5 + 1.9 * (i % 5), 5.0 + 1.6 * (i // 5) + 0.4 * (i % 5)) for i in range(count)]


def swarm(group: str, port: int, count: int) -> None:
    """Play `count` participants until killed: precomputed video, a tone each, heartbeats."""
    scene = SyntheticScene(seed=9, noise_sigma=2.0)
    video = LocalVideo(SyntheticSource(scene))
    video.capture_background(scene.clean_frame(-1))
    clips = [video.next_payloads() for _ in range(VIDEO_FRAMES)]
    senders = [Outgoing(f"bot{i:02d}") for i in range(count)]
    for out in senders:
        out.policy = pose.SendPolicy(heartbeat=0.0)  # a pose every POSE_S, as a heartbeat
    tones = [0.3 * np.sin(2 * np.pi * (200 + 20 * i) * np.arange(160) / 8000) for i in range(count)]
    flags = pose.FLAG_HAS_VIDEO | pose.FLAG_SEGMENTED
    poses = [pose.Pose((x, y, 1.6), (-1.0, 0.0, 0.0), flags=flags) for x, y in places(count)]
    sock = open_sender()
    start = time.monotonic()
    ticks = 0
    while True:
        now = start + ticks * AUDIO_S
        time.sleep(max(0.0, now - time.monotonic()))
        for i, out in enumerate(senders):
            packet = out.audio_packet(tones[i].astype(np.float32))
            sock.sendto(packet, (group, port))
            if ticks % round(VIDEO_S / AUDIO_S) == i % round(VIDEO_S / AUDIO_S):
                clip = clips[(ticks // round(VIDEO_S / AUDIO_S) + i) % VIDEO_FRAMES]
                for data in out.video_packets(clip, now):
                    sock.sendto(data, (group, port + 2))
            if ticks % round(POSE_S / AUDIO_S) == i:
                sock.sendto(out.pose_packet(poses[i], now), (group, port + 4))
                for offset, rtcp in out.rtcp_packets(now, lambda session: ()):
                    sock.sendto(rtcp, (group, port + offset))
        ticks += 1


def start_server(folder: Path) -> tuple[subprocess.Popen, str]:
    save_world(hall_world(), folder / "worlds" / "bench.usda")
    port = free_port()
    log = folder / "server.log"
    command = [sys.executable, "-m", "tools.server_cli", "--worlds", str(folder / "worlds"),
               "--state", str(folder / "state.sqlite"), "--listen", f"127.0.0.1:{port}",
               "--mcast-if", "127.0.0.1", "--mcast-range", MCAST_RANGE]  # fmt: skip
    with log.open("wb") as out:
        server = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    wait_for_server(url, server, log)
    return server, url


def channel_of(url: str) -> tuple[str, int]:
    with urllib.request.urlopen(f"{url}/worlds/bench", timeout=5) as reply:
        channel = json.load(reply)["rooms"][0]["channel"]
    return channel["group"], channel["port"]


def client_session(url: str) -> Session:
    scene = SyntheticScene(seed=4, noise_sigma=2.0)
    video = LocalVideo(SyntheticSource(scene))
    video.capture_background(scene.clean_frame(-1))
    voice = WavVoice(0.2 * np.sin(2 * np.pi * 300 * np.arange(8000) / 8000))
    session = Session(SessionConfig(url, "bench", "viewer", *VIEW), video, voice)
    session.connect(time.monotonic)
    return session


def everyone_in(window: Window, count: int, timeout: float = 60) -> int:
    deadline = time.monotonic() + timeout
    seen = 0
    while time.monotonic() < deadline:
        window.frame(time.monotonic())
        people = window.session.table.participants.values()
        seen = sum(1 for p in people if p.has_pose and p.frame is not None)
        if seen >= count:
            break
    return seen


def loop_round(window: Window, seconds: float, paced: bool) -> tuple[float, float]:
    """(frames/s, CPU share) of the window's loop for `seconds`."""
    clock = pygame.time.Clock()
    frames, wall, cpu = 0, time.perf_counter(), time.process_time()
    end = wall + seconds
    while time.perf_counter() < end:
        window.frame(time.monotonic())
        frames += 1
        if paced:
            clock.tick(PACED_FPS)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return frames / wall, cpu / wall


def renderer_round(window: Window, seconds: float) -> float:
    """Frames/s of the renderer alone on the same view, sprites and frame buffer."""
    session = window.session
    window.frame(time.monotonic())  # drain the network, refresh the participants
    now = time.monotonic()
    renderer = Renderer(*VIEW)
    out = np.zeros((VIEW[1], VIEW[0], 3), np.uint8)
    camera, sprites = session.camera(), session.sprites(now)
    frames, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        renderer.render(session.compiled, camera, sprites, out=out)
        frames += 1
    return frames / (time.perf_counter() - start)


def measure(window: Window, rounds: int, seconds: float) -> dict[str, list[float]]:
    results: dict[str, list[float]] = {"loop": [], "capacity": [], "paced": [], "paced_cpu": [],
                                       "render": []}  # fmt: skip
    with Progress(transient=True) as progress:
        task = progress.add_task("rounds", total=3 * rounds)
        for _ in range(rounds):
            fps, cpu = loop_round(window, seconds, paced=False)
            results["loop"].append(fps)
            results["capacity"].append(fps / cpu)
            progress.advance(task)
            fps, cpu = loop_round(window, seconds, paced=True)
            results["paced"].append(fps)
            results["paced_cpu"].append(cpu)
            progress.advance(task)
            results["render"].append(renderer_round(window, seconds))
            progress.advance(task)
    return results


def report(results: dict[str, list[float]], seen: int, decoded: int, load: float) -> None:
    median = {k: float(np.median(v)) for k, v in results.items()}
    print(f"participants in view with video: {seen} of {PEOPLE}, decoded {decoded}; "
          f"load average {load:.1f} on {os.cpu_count()} cores")  # fmt: skip
    print(f"{'measure':<34} {'median':>8} {'rounds':>30}")
    rows = (("full loop, unpaced (frames/s)", "loop"),
            ("full loop per CPU second (frames)", "capacity"),
            ("renderer alone (frames/s)", "render"),
            ("full loop, paced at 60 (frames/s)", "paced"),
            ("CPU share paced at 60 (cores)", "paced_cpu"))  # fmt: skip
    for label, key in rows:
        each = " ".join(f"{v:.2f}" if key == "paced_cpu" else f"{v:.0f}" for v in results[key])
        print(f"{label:<34} {median[key]:>8.2f} {each:>30}")
    ratio = median["loop"] / median["render"]
    met = median["loop"] >= TARGET_FPS and median["paced_cpu"] < 1.0
    print(
        f"summary: client loop at {VIEW[0]}x{VIEW[1]} with {PEOPLE} participants sending video "
        f"and audio runs {median['loop']:.0f} frames/s ({ratio:.2f}x the renderer alone, "
        f"{median['render']:.0f} frames/s; {median['capacity']:.0f} frames per CPU second), "
        f"{median['paced_cpu']:.2f} cores when paced at "
        f"{PACED_FPS} fps: target >= {TARGET_FPS} fps under one core "
        f"{'met' if met else 'NOT met'}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=3.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        server, url = start_server(Path(folder))
        group, port = channel_of(url)
        bots = multiprocessing.get_context("spawn").Process(
            target=swarm, args=(group, port, PEOPLE), daemon=True
        )
        bots.start()
        window = None
        try:
            window = Window(client_session(url))
            seen = everyone_in(window, PEOPLE)
            decoded = len(window.session.table.decode_video or ())
            results = measure(window, args.rounds, args.seconds)
            report(results, seen, decoded, os.getloadavg()[0])
        finally:
            bots.terminate()
            bots.join()
            if window is not None:
                window.session.close(time.monotonic())
                window.close()
            server.terminate()
            server.wait(timeout=10)


if __name__ == "__main__":
    main()
