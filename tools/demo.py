"""The demo (`make demo`, `python -m tools.demo`): a scene server on the sample mall, three bots
who walk between the shops, talk (espeak-ng) and chat, and your client.

With a display (DISPLAY set) the client opens its window; without one it takes a scripted
tour of about a minute and leaves, in the output folder, a recording of the 3D view
(`tour.mp4`), the spatial mix (`tour.wav`), the events (`tour.jsonl`) and a contact sheet
(`tour.png`) of the views with people in them beside the map; then it prints where everyone
is. Ctrl-C ends it cleanly: every process it started is in its own process group, and each
group is terminated (then killed) on the way out.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path

from worlds.samples import path as sample_path

WORLD = "mall"
SERVER_START_S = 60.0
STOP_GRACE_S = 5.0


@dataclass(frozen=True)
class Bot:
    name: str
    seed: int
    line: str  # what they say aloud, looped
    steps: tuple[dict, ...]


# Mall plan: the concourse runs x 0..40, y 0..8; shops open off it to the north (y 8..15:
# bookshop x 1..9, cafe 11..19, electronics 21..29) and south (y -7..0: shoes x 11..19).
BOTS = (
    Bot("ada", 1, "Welcome to the bookshop.", (
        {"goto": [5, 5]}, {"look": "nearest"}, {"wait": 4}, {"goto": [5, 11]},
        {"say": "the bookshop has a sale on"}, {"face": -90}, {"wait": 6},
    )),
    Bot("bob", 2, "Coffee is ready in the cafe.", (
        {"goto": [15, 5]}, {"look": "nearest"}, {"say": "coffee in the cafe, anyone?"},
        {"wait": 6}, {"goto": [15, 11]}, {"face": -90}, {"wait": 6},
    )),
    Bot("cleo", 3, "The shoe shop is this way.", (
        {"goto": [16, 3]}, {"look": "nearest"}, {"say": "meet me at the shoe shop"}, {"wait": 5},
        {"goto": [15, -3]}, {"face": 90}, {"wait": 6},
    )),
)  # fmt: skip

TOUR = (
    {"wait": 2}, {"say": "hello everyone"}, {"goto": [8, 4]}, {"look": "nearest"}, {"wait": 4},
    {"goto": [12, 5]}, {"look": "nearest"}, {"wait": 4}, {"goto": [14, 9]},
    {"look": "nearest"}, {"say": "nice cafe"}, {"wait": 4}, {"goto": [15, 4]},
    {"look": "nearest"}, {"wait": 4}, {"goto": [15, -2]}, {"look": "nearest"}, {"wait": 4},
    {"goto": [15, 4]}, {"look": "nearest"}, {"wait": 30},
)  # fmt: skip


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class Processes:
    """Children, each the leader of its own process group, stopped group by group."""

    def __init__(self) -> None:
        self.children: list[tuple[str, subprocess.Popen]] = []

    def start(self, name: str, command: list[str], log: Path | None = None) -> subprocess.Popen:
        out = log.open("wb") if log else subprocess.DEVNULL
        child = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT,
                                 start_new_session=True,
                                 env={**os.environ, "PYTHONUNBUFFERED": "1"})  # fmt: skip
        self.children.append((name, child))
        return child

    def stop(self) -> None:
        for _, child in self.children:
            if child.poll() is None:
                _signal_group(child, signal.SIGTERM)
        deadline = time.monotonic() + STOP_GRACE_S
        for _, child in self.children:
            try:
                child.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                _signal_group(child, signal.SIGKILL)
                child.wait()


def _signal_group(child: subprocess.Popen, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(child.pid, sig)


def wait_for_server(url: str, server: subprocess.Popen, log: Path) -> None:
    deadline = time.monotonic() + SERVER_START_S
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise RuntimeError(f"the scene server exited: {log.read_text()[-1500:]}")
        try:
            with urllib.request.urlopen(f"{url}/healthz", timeout=1):
                return
        except OSError:
            time.sleep(0.2)
    raise RuntimeError(f"the scene server did not answer within {SERVER_START_S:.0f} s; see {log}")


def client_command(url: str, name: str, *extra: str) -> list[str]:
    return [sys.executable, "-m", "tools.client_cli", "--server", url, "--world", WORLD,
            "--name", name, *extra]  # fmt: skip


def bot_command(url: str, bot: Bot, folder: Path, duration: float) -> list[str]:
    script = folder / f"{bot.name}.json"
    script.write_text(json.dumps({"loop": True, "steps": list(bot.steps)}))
    return client_command(url, bot.name, "--synthetic", str(bot.seed), "--segment", "--say",
                          bot.line, "--headless", "--script", str(script), "--duration",
                          str(duration), "--spawn", str(bot.seed), "--size", "160x120")  # fmt: skip


def tour_command(url: str, folder: Path, duration: float) -> list[str]:
    script = folder / "tour-script.json"
    script.write_text(json.dumps({"steps": list(TOUR)}))
    return client_command(url, "you", "--no-video", "--no-audio", "--headless", "--script",
                          str(script), "--duration", str(duration), "--record",
                          str(folder / "tour.mp4"), "--audio-out", str(folder / "tour.wav"),
                          "--events", str(folder / "tour.jsonl"), "--contact-sheet",
                          str(folder / "tour.png"))  # fmt: skip


def print_outputs(folder: Path) -> None:
    print(f"recording {folder / 'tour.mp4'}, mix {folder / 'tour.wav'}, events "
          f"{folder / 'tour.jsonl'}, contact sheet {folder / 'tour.png'}")  # fmt: skip


def run(folder: Path, duration: float, windowed: bool) -> int:
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    processes = Processes()
    try:
        log = folder / "server.log"
        server = processes.start("server", [
            sys.executable, "-m", "tools.server_cli", "--worlds", str(sample_path(WORLD).parent),
            "--state", str(folder / "state.sqlite"), "--listen", f"127.0.0.1:{port}",
            "--mcast-if", "127.0.0.1",
        ], log)  # fmt: skip
        wait_for_server(url, server, log)
        print(f"scene server: {url}/worlds/{WORLD}")
        for bot in BOTS:
            command = bot_command(url, bot, folder, duration + 10)
            processes.start(bot.name, command, folder / f"{bot.name}.log")
            print(f"bot {bot.name}: walking and talking (log {folder / bot.name}.log)")
        if windowed:
            log = folder / "you.log"
            client = processes.start("you", client_command(url, "you", "--no-video"), log)
            print(f"your window is open: walk with the arrows or WASD, Esc ends (log {log})")
        else:
            client = processes.start("you", tour_command(url, folder, duration),
                                     folder / "tour.log")  # fmt: skip
            print(f"your headless tour: {duration:.0f} s")
        code = client.wait()
        if not windowed:
            print((folder / "tour.log").read_text(), end="")
            if code == 0:
                print_outputs(folder)
        return code
    except KeyboardInterrupt:
        print("\ninterrupted: stopping the server and the bots")
        if not windowed:
            print_outputs(folder)
        return 0
    finally:
        processes.stop()


def main(argv: list[str] | None = None) -> int:
    summary = __doc__.split("\n\n")[0]
    parser = argparse.ArgumentParser(prog="python -m tools.demo", description=summary)
    parser.add_argument("--duration", type=float, default=55.0, help="tour length in seconds")
    parser.add_argument("--out", type=Path, default=Path("demo-out"), help="output folder")
    parser.add_argument("--headless", action="store_true", help="tour even if a display exists")
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, _interrupt)
    windowed = bool(os.environ.get("DISPLAY")) and not args.headless
    if not 0 < args.duration < math.inf:
        print(f"demo: --duration {args.duration:g} is not a length in seconds (use e.g. 55)",
              file=sys.stderr)  # fmt: skip
        return 2
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        reason = "it is a file" if isinstance(error, FileExistsError) else error.strerror
        print(f"demo: cannot make the output folder {args.out}: {reason} "
              "(choose another --out)", file=sys.stderr)  # fmt: skip
        return 2
    try:
        return run(args.out.resolve(), args.duration, windowed)
    except RuntimeError as error:
        print(f"demo: {error}", file=sys.stderr)
        return 1


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


if __name__ == "__main__":
    sys.exit(main())
