"""People for the many-people benchmark, run inside a lab host by `benchmarks/system.py`.

    system_swarm.py bots URL WORLD IF --place ROOM:COUNT ... --seconds S
    system_swarm.py observer URL WORLD IF --room R --radius M --budget N|off --seconds S \\
        --events OUT.jsonl

Bots are real `Session`s stepped round-robin in one process at 20 Hz: they walk nowhere, send
a pose heartbeat, RTCP and light video (a still picture, so conditional replenishment sends
only its refresh squares, about a thirtieth of the picture a frame) and no audio; they decode
nobody (budget 0) and join only their own room's group. The observer is one full headless
client (`run_headless`: 3D view at 15 frames a second, synthetic moving video) whose running
totals, logged every second, are the per-client figures.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from client.headless import Recorder, run_headless  # noqa: E402
from client.net.groups import Reach  # noqa: E402
from client.outgoing import LocalVideo  # noqa: E402
from client.session import Session, SessionConfig  # noqa: E402
from client.video.capture import CapturedFrame, SyntheticScene, SyntheticSource  # noqa: E402

BOT_STEP_S = 0.05
BOT_RADIUS = 1.0  # metres: portals are farther than this from the room centres


class StillSource:
    """One picture, again and again: the lightest video a sender can send."""

    def __init__(self, seed: int) -> None:
        self._frame = SyntheticScene(seed=seed).frame(0)

    def read(self) -> CapturedFrame:
        return self._frame


def _spread(session: Session, index: int, count: int) -> None:
    """Stand the `index`th of `count` people of a room on a grid inside it, 1 m from walls."""
    room = session.room
    xs, ys = session.compiled.world.vertices["x"], session.compiled.world.vertices["y"]
    walls = session.compiled.world.walls
    mine = walls[walls["front"] == room]
    corners = [*mine["v0"], *mine["v1"]]
    x0, x1 = float(xs[corners].min()) + 1, float(xs[corners].max()) - 1
    y0, y1 = float(ys[corners].min()) + 1, float(ys[corners].max()) - 1
    columns = max(1, math.ceil(math.sqrt(count * (x1 - x0) / (y1 - y0))))
    rows = max(1, math.ceil(count / columns))
    column, row = index % columns, index // columns
    x = x0 + (x1 - x0) * (column + 0.5) / columns
    y = y0 + (y1 - y0) * (row + 0.5) / rows
    session.teleport(x, y, yaw=math.atan2(3 - y, (x0 + x1) / 2 - x))


def bots(args: argparse.Namespace) -> dict:
    sessions = []
    for spec in args.place:
        room, count = (int(v) for v in spec.split(":"))
        for i in range(count):
            config = SessionConfig(args.url, args.world, f"bot{room}-{i}", 160, 120,
                                   Reach(BOT_RADIUS, BOT_RADIUS * 4 / 3), decode_budget=0,
                                   interface=args.interface, spawn=room)  # fmt: skip
            video = LocalVideo(StillSource(room * 1000 + i))
            session = Session(config, video=video)
            session.connect(time.monotonic)
            _spread(session, i, count)
            sessions.append(session)
    print(json.dumps({"ready": len(sessions)}), flush=True)
    start, steps = time.monotonic(), 0
    try:
        while time.monotonic() - start < args.seconds:
            began = time.monotonic()
            for session in sessions:
                session.step(time.monotonic())
            steps += 1
            time.sleep(max(0.0, BOT_STEP_S - (time.monotonic() - began)))
    except KeyboardInterrupt:
        pass
    elapsed = time.monotonic() - start
    received = [s.net.received_bytes for s in sessions]
    for session in sessions:
        session.close(time.monotonic())
    return {"bots": len(sessions), "step_rate": steps / elapsed, "cpu": time.process_time(),
            "seconds": elapsed, "received_bytes": received}  # fmt: skip


def observer(args: argparse.Namespace) -> dict:
    budget = None if args.budget == "off" else int(args.budget)
    config = SessionConfig(args.url, args.world, "observer", 160, 120,
                           Reach(args.radius, args.radius * 4 / 3), decode_budget=budget,
                           interface=args.interface, spawn=args.room)  # fmt: skip
    video = LocalVideo(SyntheticSource(SyntheticScene(seed=7)))
    session = Session(config, video=video)
    recorder = Recorder(session, None, None, Path(args.events))
    try:
        session.connect(time.monotonic)
        run_headless(session, None, args.seconds, recorder)
    finally:
        session.close(time.monotonic())
        recorder.close(session)
    return {"observer": True}


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("mode", choices=("bots", "observer"))
    parser.add_argument("url")
    parser.add_argument("world")
    parser.add_argument("interface")
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--place", action="append", default=[], metavar="ROOM:COUNT")
    parser.add_argument("--room", type=int, default=0)
    parser.add_argument("--radius", type=float, default=1.0)
    parser.add_argument("--budget", default="off")
    parser.add_argument("--events")
    args = parser.parse_args()
    signal.signal(signal.SIGTERM, _interrupt)
    result = bots(args) if args.mode == "bots" else observer(args)
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
