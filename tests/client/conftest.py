"""Real processes on loopback for the client's end-to-end tests: one scene server per module
hosting a small world per test (each on its own multicast groups), and headless clients.

The test worlds are two rooms side by side, `west` (0..10 x 0..6) and `east` (10..30 x 0..6),
joined by a portal at x = 10, with a cylinder for pose-less participants in `east`.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from client.session import Session
from tests.processes import Client, stop
from tools.demo import free_port, wait_for_server
from worlds.builder import RoomSpec, WallOverride, build_world, cylinder, spawn
from worlds.model import WallFlag, World
from worlds.usd_store import save_world

REPO = Path(__file__).resolve().parents[2]
MCAST_RANGE = "239.255.224.0/20"
EDITOR = "client-test-editor"
# One world per test, each with groups of its own (its block of MCAST_RANGE): the modules'
# servers (one per module and xdist worker) all host these worlds at the same groups, so two
# tests sharing a world at once would hear each other. `linked` takes the next two blocks.
WORLDS = ("hop", "view", "voice", "chat", "edit", "ui", "poseless", "behind", "lurker", "budget",
          "lossy", "warmup", "resize")  # fmt: skip
SPARE_BLOCK = len(WORLDS) + 2  # the first block neither WORLDS nor `linked` uses


def two_rooms(name: str, block: int) -> World:
    rooms = [
        RoomSpec("west", [(0, 0), (10, 0), (10, 6), (0, 6)]),
        RoomSpec("east", [(10, 0), (30, 0), (30, 6), (10, 6)], wall_tex="brick"),
    ]
    things = [spawn(3, 3, 0.0), spawn(22, 3, math.pi), cylinder(26, 3, facets=6, speed=0.0)]
    return build_world(rooms, things, name=name, base_group=f"239.255.{224 + block}.0")


@dataclass
class Server:
    process: subprocess.Popen
    url: str

    def manifest(self, world: str) -> dict:
        with urllib.request.urlopen(f"{self.url}/worlds/{world}", timeout=5) as reply:
            return json.load(reply)

    def post_edit(self, world: str, body: bytes) -> dict:
        request = urllib.request.Request(
            f"{self.url}/worlds/{world}/edits", data=body, method="POST",
            headers={"Authorization": f"Bearer {EDITOR}", "Content-Type": "application/json"},
        )  # fmt: skip
        with urllib.request.urlopen(request, timeout=5) as reply:
            return json.load(reply)


def server_command(worlds: Path, state: Path, port: int) -> list[str]:
    return [sys.executable, "-m", "tools.server_cli", "--worlds", str(worlds), "--state",
            str(state), "--listen", f"127.0.0.1:{port}", "--mcast-if", "127.0.0.1",
            "--mcast-range", MCAST_RANGE, "--token", f"{EDITOR}:editor"]  # fmt: skip


def step_sessions(
    sessions: list[Session], timeout: float, done: Callable[[], object] = lambda: False
) -> bool:
    """Step in-process sessions in real time until `done()` holds (True) or `timeout` passes."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for session in sessions:
            session.step(time.monotonic())
        if done():
            return True
        time.sleep(0.01)
    return False


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    worlds = {name: two_rooms(name, block) for block, name in enumerate(WORLDS)}
    started = start_server(tmp_path_factory.mktemp("client-worlds"), worlds)
    try:
        yield started
    finally:
        stop(started.process)


def start_server(folder: Path, worlds: dict[str, World], port: int | None = None) -> Server:
    for name, world in worlds.items():
        save_world(world, folder / "worlds" / f"{name}.usda")
    port = port or free_port()
    log = folder / "server.log"
    with log.open("wb") as out:
        process = subprocess.Popen(server_command(folder / "worlds", folder / "state.sqlite", port),
                                   cwd=REPO, stdout=out, stderr=subprocess.STDOUT,
                                   start_new_session=True)  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    try:
        wait_for_server(url, process, log)
    except RuntimeError:
        stop(process)
        raise
    return Server(process, url)


@pytest.fixture(scope="module")
def linked(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Server, Server]]:
    """Two scene servers: `near` (0..10 x 0..6) has its east wall linked to `far` on the
    other server, whose `lobby` (10..20 x 0..6) has its spawn at (15, 3)."""
    far_port = free_port()
    link = f"http://127.0.0.1:{far_port}/worlds/far"
    near = build_world([RoomSpec("hall", [(0, 0), (10, 0), (10, 6), (0, 6)])], [spawn(5, 3, 0.0)],
                       [WallOverride((10, 3), WallFlag.LINK, link=link)], name="near",
                       base_group=f"239.255.{224 + len(WORLDS)}.0")  # fmt: skip
    far = build_world([RoomSpec("lobby", [(10, 0), (20, 0), (20, 6), (10, 6)])],
                      [spawn(15, 3, math.pi)], name="far",
                      base_group=f"239.255.{225 + len(WORLDS)}.0")  # fmt: skip
    far_server = start_server(tmp_path_factory.mktemp("far"), {"far": far}, far_port)
    try:
        near_server = start_server(tmp_path_factory.mktemp("near"), {"near": near})
        try:
            yield near_server, far_server
        finally:
            stop(near_server.process)
    finally:
        stop(far_server.process)


@pytest.fixture
def client(tmp_path: Path) -> Iterator:
    """Start `cuvr-client --headless` with a script; stopped at the end of the test."""
    started: list[subprocess.Popen] = []

    def start(url: str, world: str, name: str, steps: list[dict], *extra: str,
              prefix: tuple[str, ...] = ()) -> Client:  # fmt: skip
        script = tmp_path / f"{name}.json"
        script.write_text(json.dumps({"steps": steps}))
        events, log = tmp_path / f"{name}.jsonl", tmp_path / f"{name}.log"
        command = [*prefix, sys.executable, "-m", "tools.client_cli", "--server", url,
                   "--world", world, "--name", name, "--headless", "--script", str(script),
                   "--events", str(events), "--size", "160x120", *extra]  # fmt: skip
        with log.open("wb") as out:
            process = subprocess.Popen(command, cwd=REPO, stdout=out, stderr=subprocess.STDOUT,
                                       start_new_session=True)  # fmt: skip
        started.append(process)
        return Client(name, process, events, log)

    yield start
    for process in started:
        stop(process)
