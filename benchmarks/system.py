"""Many people: 100 headless participants over 10 rooms, a scene server, and one observer, in
network namespaces of our own (as root; the tests/system lab), on this machine's cores.

    .venv/bin/python benchmarks/system.py [--measure SECONDS]

The world is a row of ten 12 x 6 m rooms, each its own multicast group, holding
2, 4, 6, 8, 10, 10, 10, 14, 16 and 20 people (benchmarks/system_swarm.py: still-picture
video, pose heartbeats, RTCP, no audio). The observer is a full headless client (3D view at
15 frames a second, moving synthetic video) standing in the middle of a room; its running
totals give the per-client figures, as medians of per-second rates over the measurement:
downstream kB/s, datagrams/s, video frames decoded/s, people decoded, and its CPU share.

1. per-client cost against people in the world: observer in room 5 (10 people), radius 5 m
   (its own room only), with 10, 50 and 100 people in the world;
2. per-client cost against people in range: world of 100, observer radius 5 m in rooms of 2,
   6, 10 and 20 people;
3. pruning and budget on against off, world of 100, observer in room 5: on is radius 12 m
   (its room and both neighbours: 30 people in range) with a decode budget of 16; off joins
   every room's group and decodes everyone;
and the scene server's CPU share and resident memory during each observer run.
"""

from __future__ import annotations

import argparse
import importlib.util
import itertools
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from worlds.builder import RoomSpec, build_world, spawn  # noqa: E402

SWARM = Path(__file__).with_name("system_swarm.py")
ROOM_LENGTH, ROOM_WIDTH = 12.0, 6.0
OCCUPANCY = (2, 4, 6, 8, 10, 10, 10, 14, 16, 20)
STAGES = ((5,), (0, 1, 2, 3, 9), (4, 6, 7, 8))  # rooms populated at each step of sweep 1
OWN_ROOM_RADIUS = 5.0  # portals are 6 m from a room's centre
ON = ("12", "16")  # radius, budget
OFF = ("1000", "off")
TICKS = os.sysconf("SC_CLK_TCK")


def _load(name: str):
    path = REPO / "tests" / "system" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def world():
    rooms = [RoomSpec(f"R{i}", [(ROOM_LENGTH * i, 0), (ROOM_LENGTH * (i + 1), 0),
                                (ROOM_LENGTH * (i + 1), ROOM_WIDTH), (ROOM_LENGTH * i, ROOM_WIDTH)])
             for i in range(len(OCCUPANCY))]  # fmt: skip
    things = [spawn(ROOM_LENGTH * (i + 0.5), ROOM_WIDTH / 2, 0.0) for i in range(len(OCCUPANCY))]
    return build_world(rooms, things, name="row")


def _server_sample(pid: int) -> tuple[float, float]:
    """CPU seconds so far and resident MiB of the scene server."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    cpu = (int(fields[11]) + int(fields[12])) / TICKS
    rss = next(line for line in Path(f"/proc/{pid}/status").read_text().splitlines()
               if line.startswith("VmRSS"))  # fmt: skip
    return cpu, int(rss.split()[1]) / 1024


def _rates(events: list[dict], warmup: float) -> dict:
    """Medians of the per-second rates after `warmup` seconds, from the stats events."""
    stats = [e for e in events if e["kind"] == "stats"]
    stats = [e for e in stats if e["time"] >= stats[0]["time"] + warmup]
    pairs = list(itertools.pairwise(stats))

    def rate(key: str) -> float:
        return statistics.median((b["stats"][key] - a["stats"][key]) / (b["time"] - a["time"])
                                 for a, b in pairs)  # fmt: skip

    return {
        "kB/s": rate("bytes") / 1000,
        "datagrams/s": rate("datagrams"),
        "frames/s": rate("frames"),
        "cpu": rate("cpu"),
        "decoding": statistics.median(e["stats"]["decoding"] for e in stats),
        "heard": statistics.median(e["stats"]["heard"] for e in stats),
    }


class Bench:
    def __init__(self, trial, measure: float) -> None:
        self.trial, self.measure = trial, measure
        self.runs = 0

    def swarm(self, host, rooms: tuple[int, ...]) -> subprocess.Popen:
        places = [f"--place={r}:{OCCUPANCY[r]}" for r in rooms]
        process = self.trial.start_agent(
            host,
            "bots",
            self.trial.url,
            "row",
            host.address,
            "--seconds",
            "3600",
            *places,
            script=SWARM,
        )
        ready = json.loads(process.stdout.readline())
        assert ready["ready"] == sum(OCCUPANCY[r] for r in rooms), ready
        return process

    def observe(self, room: int, radius: str, budget: str) -> dict:
        self.runs += 1
        events = self.trial.folder / f"observer{self.runs}.jsonl"
        seconds = self.measure + 4
        host = self.trial.lab.hosts[3]
        pid = self.trial.server_process.pid
        cpu0, _ = _server_sample(pid)
        start = time.monotonic()
        self.trial.run(host, sys.executable, str(SWARM), "observer", self.trial.url, "row",
                       host.address, "--room", str(room), "--radius", radius, "--budget", budget,
                       "--seconds", str(seconds), "--events", str(events), timeout=120)  # fmt: skip
        cpu1, rss = _server_sample(pid)
        lines = [json.loads(line) for line in events.read_text().splitlines()]
        figures = _rates(lines, warmup=3.0)
        figures["server cpu"] = (cpu1 - cpu0) / (time.monotonic() - start)
        figures["server MiB"] = rss
        return figures


def _row(label: str, figures: dict) -> str:
    return (f"{label:<34} {figures['kB/s']:8.1f} kB/s {figures['datagrams/s']:7.0f} dgram/s "
            f"{figures['frames/s']:6.1f} frames/s decoding {figures['decoding']:4.0f} "
            f"heard {figures['heard']:4.0f}  client cpu {figures['cpu']:5.1%}  "
            f"server cpu {figures['server cpu']:5.1%} "
            f"{figures['server MiB']:5.0f} MiB")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--measure", type=float, default=10.0, help="seconds per observer run")
    args = parser.parse_args()
    netlab, trial_module = _load("netlab"), _load("trial")
    with tempfile.TemporaryDirectory(prefix="cuvr-system-") as name, \
            netlab.NetLab(host_count=4) as lab:  # fmt: skip
        trial = trial_module.Trial(lab, Path(name))
        try:
            trial.start_server(world())
            print(_run(Bench(trial, args.measure), lab))
        finally:
            trial.close()


def _run(bench: Bench, lab) -> str:
    bots_a, bots_b = lab.hosts[1], lab.hosts[2]
    _, idle_mib = _server_sample(bench.trial.server_process.pid)
    by_world, by_range = {}, {}
    swarms = []
    for stage, host in zip(STAGES, (bots_a, bots_b, bots_a), strict=True):
        swarms.append(bench.swarm(host, stage))
        people = sum(OCCUPANCY[r] for s in STAGES[: len(swarms)] for r in s)
        by_world[people] = bench.observe(5, str(OWN_ROOM_RADIUS), "off")
        print(_row(f"world {people:3}, in range 10", by_world[people]), flush=True)
    _, full_mib = _server_sample(bench.trial.server_process.pid)
    per_client = (full_mib - idle_mib) * 1024 / sum(OCCUPANCY)
    print(
        f"scene server resident: {idle_mib:.0f} MiB idle, {full_mib:.0f} MiB with "
        f"{sum(OCCUPANCY)} clients streaming ({per_client:.0f} KiB per client)",
        flush=True,
    )
    by_range[OCCUPANCY[5]] = by_world[100]
    for room in (0, 2, 9):
        by_range[OCCUPANCY[room]] = bench.observe(room, str(OWN_ROOM_RADIUS), "off")
        print(_row(f"world 100, in range {OCCUPANCY[room]:3}", by_range[OCCUPANCY[room]]),
              flush=True)  # fmt: skip
    on = bench.observe(5, *ON)
    print(_row("pruning+budget on (r 12, budget 16)", on), flush=True)
    off = bench.observe(5, *OFF)
    print(_row("pruning+budget off (all 100)", off), flush=True)
    for process in swarms:
        process.terminate()
    bot_rates = []
    for process in swarms:
        result = json.loads(process.communicate(timeout=60)[0].splitlines()[-1])
        bot_rates += [b / result["seconds"] / 1000 for b in result["received_bytes"]]
        print(
            f"bot swarm of {result['bots']}: stepped at {result['step_rate']:.1f} Hz, "
            f"{result['cpu'] / result['seconds']:.0%} of a core"
        )
    print(
        f"bots' downstream: median {statistics.median(bot_rates):.1f} kB/s, "
        f"max {max(bot_rates):.1f} kB/s"
    )
    world_growth = by_world[100]["kB/s"] / by_world[10]["kB/s"]
    range_slope = (by_range[20]["kB/s"] - by_range[2]["kB/s"]) / 18
    return (
        f"summary: 100 people in 10 rooms; observer with pruning+budget on/off: "
        f"downstream {on['kB/s']:.0f}/{off['kB/s']:.0f} kB/s "
        f"({on['kB/s'] / off['kB/s']:.2f}), frames decoded {on['frames/s']:.0f}/"
        f"{off['frames/s']:.0f} per s, cpu {on['cpu']:.0%}/{off['cpu']:.0%}; "
        f"cost vs people in world 10->100: downstream x{world_growth:.2f}; vs people in "
        f"range: +{range_slope:.1f} kB/s per person; scene server "
        f"{max(f['server cpu'] for f in (on, off)):.1%} cpu, {full_mib:.0f} MiB "
        f"({per_client:.0f} KiB per client)"
    )


if __name__ == "__main__":
    main()
