"""One trial on a lab: a scene server on host 0, headless clients on the other hosts, and the
agents (tests/system/agents.py) that watch sockets, post edits and play the hostile host.

The world is a row of four rooms, each with its own multicast group, joined by portals:

    A (0..10)  |  B (10..20)  |  C (20..30)  |  D (30..40)     all 0..6 in y

Every process runs in its own session so it can be stopped with its children, and everything
still running is stopped before the lab's namespaces are deleted.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from tests.processes import Client, stop
from worlds.builder import RoomSpec, build_world, spawn
from worlds.model import World
from worlds.usd_store import save_world

REPO = Path(__file__).resolve().parents[2]
AGENTS = Path(__file__).with_name("agents.py")
WORLD = "row"
PORT = 8700
EDITOR = "trial-editor"
ROOM_NAMES = ("A", "B", "C", "D")
ROOM_LENGTH, ROOM_WIDTH = 10.0, 6.0
SPAWNS = {"A": 0, "B": 1, "C": 2, "D": 3}


def row_world() -> World:
    rooms = [
        RoomSpec(name, [(x, 0), (x + ROOM_LENGTH, 0), (x + ROOM_LENGTH, ROOM_WIDTH),
                        (x, ROOM_WIDTH)])
        for name, x in zip(ROOM_NAMES, (0.0, 10.0, 20.0, 30.0), strict=True)
    ]  # fmt: skip
    things = [spawn(2, 3, 0.0), spawn(12, 3, 0.0), spawn(25, 3, 0.0), spawn(35, 3, 3.14159)]
    return build_world(rooms, things, name=WORLD)


@dataclass
class Trial:
    lab: object
    folder: Path
    started: list[subprocess.Popen] = field(default_factory=list)
    server_process: subprocess.Popen | None = None
    server_answered: float = 0.0  # when the server last started answering /healthz
    world: str = WORLD  # the world the clients visit (the server hosts every world in worlds/)
    mcast_range: str = ""  # the server's range; by default a /24 of the lab's own

    @property
    def server_host(self):
        return self.lab.hosts[0]

    @property
    def url(self) -> str:
        return f"http://{self.server_host.address}:{PORT}"

    def _popen(self, host, argv: list[str], log: Path) -> subprocess.Popen:
        with log.open("ab") as out:
            process = host.popen(*argv, cwd=REPO, stdout=out, stderr=subprocess.STDOUT,
                                 start_new_session=True,
                                 env={**os.environ, "PYTHONUNBUFFERED": "1"})  # fmt: skip
        self.started.append(process)
        return process

    # -- the scene server --

    def start_server(self, world: World | None = None) -> subprocess.Popen:
        worlds = self.folder / "worlds"
        if not (worlds / f"{WORLD}.usda").exists():
            save_world(world or row_world(), worlds / f"{WORLD}.usda")
        lab_range = self.mcast_range or f"239.255.{self.lab.lab_id}.0/24"
        command = [sys.executable, "-m", "tools.server_cli", "--worlds", str(worlds),
                   "--state", str(self.folder / "state.sqlite"),
                   "--listen", f"{self.server_host.address}:{PORT}",
                   "--mcast-if", self.server_host.address, "--mcast-range", lab_range,
                   "--token", f"{EDITOR}:editor"]  # fmt: skip
        self.server_process = self._popen(self.server_host, command, self.folder / "server.log")
        health = self.agent(self.server_host, "healthy", self.url)
        assert health["healthy"], self.server_log()
        self.server_answered = health["at"]
        return self.server_process

    def server_log(self) -> str:
        log = self.folder / "server.log"
        return log.read_text()[-2000:] if log.exists() else ""

    def manifest(self) -> dict:
        url = f"{self.url}/worlds/{self.world}"
        return json.loads(self.run(self.lab.hosts[1], "curl", "-sf", url))

    def room_channels(self) -> dict[str, tuple[str, int]]:
        rooms = self.manifest()["rooms"]
        return {r["name"]: (r["channel"]["group"], r["channel"]["port"]) for r in rooms}

    # -- clients --

    def start_client(self, host, name: str, steps: list[dict], *extra: str,
                     room: str = "A", video: bool = True) -> Client:  # fmt: skip
        script = self.folder / f"{name}.json"
        script.write_text(json.dumps({"steps": steps}))
        events, log = self.folder / f"{name}.jsonl", self.folder / f"{name}.log"
        media = ["--synthetic", str(len(self.started))] if video else ["--no-video"]
        command = [sys.executable, "-m", "tools.client_cli", "--server", self.url,
                   "--world", self.world, "--name", name, "--headless", "--script", str(script),
                   "--events", str(events), "--size", "160x120", "--spawn", str(SPAWNS[room]),
                   "--mcast-if", host.address, *media, *extra]  # fmt: skip
        return Client(name, self._popen(host, command, log), events, log)

    # -- agents --

    def run(self, host, *argv: str, timeout: float = 120) -> str:
        done = subprocess.run(host.command(*argv), cwd=REPO, capture_output=True, text=True,
                              timeout=timeout)  # fmt: skip
        assert done.returncode == 0, f"{argv[:3]} on {host.namespace}: {done.stderr[-2000:]}"
        return done.stdout

    def agent(self, host, *argv: str, timeout: float = 120) -> dict:
        lines = self.run(host, sys.executable, str(AGENTS), *argv, timeout=timeout).splitlines()
        return json.loads(lines[-1])

    def start_agent(self, host, *argv: str, script: Path = AGENTS) -> subprocess.Popen:
        process = host.popen(sys.executable, str(script), *argv, cwd=REPO, stdout=subprocess.PIPE,
                             text=True, start_new_session=True)  # fmt: skip
        self.started.append(process)
        return process

    def close(self) -> None:
        for process in self.started:
            stop(process)


def wait_for(condition, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return False


def frames_between(stats: list[dict], start: float, end: float) -> int:
    """Video frames a client decoded between two instants, from its stats events."""
    inside = [e["stats"]["frames"] for e in stats if start <= e["time"] <= end]
    return inside[-1] - inside[0] if len(inside) >= 2 else 0


def agent_result(process: subprocess.Popen, timeout: float = 120) -> dict:
    out, _ = process.communicate(timeout=timeout)
    return json.loads(out.splitlines()[-1])


def ssrc_names(*clients: Client) -> dict[int, str]:
    """Who is who, as the clients learnt it from RTCP SDES."""
    names: dict[int, str] = {}
    for client in clients:
        for event in client.kinds("participant-named"):
            names[event["ssrc"]] = event["name"]
    return names
