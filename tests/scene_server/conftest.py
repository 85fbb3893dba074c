"""Real scene-server processes on loopback, and the worlds they serve.

`server_process` starts `python -m tools.server_cli` on a free port and waits for /healthz;
`doom_worlds` imports Freedoom2 MAP12 once per session with the `cuvr-world import-doom` CLI.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from protocol import scene
from tools.demo import free_port, wait_for_server
from worlds.builder import RoomSpec, build_world, exhibit, spawn
from worlds.usd_store import save_world

REPO = Path(__file__).resolve().parents[2]
FREEDOOM2 = Path("/usr/share/games/doom/freedoom2.wad")
EDITOR, VISITOR = "editor-token", "visitor-token"


@dataclass
class ServerProcess:
    process: subprocess.Popen
    port: int
    log: Path

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def kill(self, sig: int = signal.SIGKILL) -> int:
        self.process.send_signal(sig)
        return self.process.wait(timeout=20)

    def alive(self) -> bool:
        return self.process.poll() is None


def launch(command: list[str], port: int, log: Path) -> ServerProcess:
    """Run a server command and wait until it answers /healthz."""
    with log.open("ab") as out:
        process = subprocess.Popen(command, cwd=REPO, stdout=out, stderr=subprocess.STDOUT,
                                   env={**os.environ, "PYTHONUNBUFFERED": "1"})  # fmt: skip
    server = ServerProcess(process, port, log)
    try:
        wait_for_server(server.url, process, log)
    except RuntimeError:
        if server.alive():
            server.kill()
        raise
    return server


class Launcher:
    """Starts servers for one test and stops whatever is still running afterwards."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.started: list[ServerProcess] = []

    def __call__(self, worlds: Path, *extra: str, state: Path | None = None) -> ServerProcess:
        return self.command(*self.command_line(worlds, *extra, state=state))

    def command_line(
        self, worlds: Path, *extra: str, state: Path | None = None
    ) -> tuple[list[str], int]:
        """The server command for `worlds` on a free port, and that port."""
        port = free_port()
        command = [
            sys.executable, "-m", "tools.server_cli", "--worlds", str(worlds),
            "--state", str(state or self.folder / "state.sqlite"),
            "--listen", f"127.0.0.1:{port}", "--mcast-if", "127.0.0.1",
            "--token", f"{EDITOR}:editor", "--token", f"{VISITOR}:visitor", *extra,
        ]  # fmt: skip
        return command, port

    def command(self, command: list[str], port: int) -> ServerProcess:
        server = launch(command, port, self.folder / f"server-{len(self.started)}.log")
        self.started.append(server)
        return server

    def stop_all(self) -> None:
        for server in self.started:
            if server.alive():
                server.kill(signal.SIGTERM)


@pytest.fixture
def server_process(tmp_path: Path) -> Iterator[Launcher]:
    launcher = Launcher(tmp_path)
    yield launcher
    launcher.stop_all()


@pytest.fixture
def free_tcp_port() -> int:
    return free_port()


def gallery_world(name: str = "gallery", base_group: str = "239.255.1.0"):
    """A hub opening into `east` and into a corridor `north`; from the corridor's east wall,
    out of the spawn's sight, a `bend` leads to two big rooms. Seen from the spawn (9, 2)
    facing north, hub, east and north are visible; bend and the big rooms are not, though
    hidden_b's r/d beats north's, so only a visibility-aware order puts north first.

        hidden_a (8..14, 20..30)   hidden_b (14..24, 12..30)
        north (4..6, 10..20) -- bend (6..14, 15..20)
        hub (0..10, 0..10) -- east (10..20, 2..8)
    """
    rooms = [
        RoomSpec("hub", [(0, 0), (10, 0), (10, 10), (0, 10)]),
        RoomSpec("east", [(10, 2), (20, 2), (20, 8), (10, 8)], wall_tex="brick"),
        RoomSpec("north", [(4, 10), (6, 10), (6, 20), (4, 20)]),
        RoomSpec("bend", [(6, 15), (14, 15), (14, 20), (6, 20)]),
        RoomSpec("hidden_a", [(8, 20), (14, 20), (14, 30), (8, 30)], wall_tex="stone"),
        RoomSpec("hidden_b", [(14, 12), (24, 12), (24, 30), (14, 30)], wall_tex="stone"),
    ]
    things = [spawn(9.0, 2.0, math.pi / 2), exhibit(15.0, 7.9, -math.pi / 2, "brick")]
    return build_world(rooms, things, name=name, base_group=base_group)


def closets(first: int, count: int) -> list[scene.Op]:
    """Edit operations adding `count` closets in a row south of the gallery's hub, rooms
    `first`.. of the world: each a room and its four solid walls, clockwise seen from above."""
    ops: list[scene.Op] = []
    for i in range(count):
        x = 4.0 * i
        corners = [(x, -4.0), (x, -1.0), (x + 3.0, -1.0), (x + 3.0, -4.0)]
        edges = zip(corners, corners[1:] + corners[:1], strict=True)
        ops += [scene.AddRoom(f"closet{first + i}", 0.0, 2.5, "floor", "ceiling", 0.5),
                *(scene.AddWall(first + i, *a, *b, -1, 0, "wall") for a, b in edges)]  # fmt: skip
    return ops


@pytest.fixture(scope="session")
def gallery():
    return gallery_world()


@pytest.fixture
def gallery_dir(tmp_path: Path) -> Path:
    folder = tmp_path / "worlds"
    save_world(gallery_world(), folder / "gallery.usda")
    return folder


@pytest.fixture(scope="session")
def doom_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if not FREEDOOM2.is_file():
        pytest.skip("Debian freedoom is not installed")
    folder = tmp_path_factory.mktemp("doom")
    subprocess.run(
        [sys.executable, "-m", "tools.world_cli", "import-doom", str(FREEDOOM2), "MAP12",
         "-o", str(folder / "map12.usdc")],
        cwd=REPO, check=True, capture_output=True,
    )  # fmt: skip
    return folder
