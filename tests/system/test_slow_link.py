"""A slow link: the scene server's host sends at most RATE (tc tbf on its egress) while a client
on another host arrives in a big world (Freedoom2 MAP12, 1,661 rooms).

First the limit is shown to bite: the whole-world `.usdc` download takes at least its bytes
over the rate. Then the client arrives: its spawn room is there, drawn and its room groups
joined long before the manifest and all the world's chunks could have crossed the link, and it
sees the people in its room while the rest of the rooms follow (progressive streaming).
Meanwhile those two people, on unlimited hosts, keep decoding each other's video.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from trial import PORT, REPO, Trial, frames_between, stop, wait_for

from client.headless import FRAME_FPS

pytestmark = [pytest.mark.system, pytest.mark.slow]

FREEDOOM2 = Path("/usr/share/games/doom/freedoom2.wad")
MAP, WORLD = "MAP12", "map12"
USDC = f"/worlds/{WORLD}/world.usdc"
RATE_BITS = 4_000_000  # per second: tc's "4mbit"
RATE_BYTES = RATE_BITS / 8
BITE = 0.9  # a limited transfer takes at least this share of bytes/rate (tbf's burst is small)
WELL_BEFORE = 0.5  # the spawn room is in within this share of the whole world's floor
MANIFEST_SHARE = 0.25  # at most this share of the world's bytes: everything waits for it
STAY_S = 240.0  # the clients' scripts outlast the test on a loaded machine; stopped at its end
DETAILED_COLOURS = 8  # a view with more distinct colours than this is not flat


@pytest.fixture
def slow_trial(lab, tmp_path):
    """A lab whose scene server hosts MAP12, with a multicast range that holds its rooms."""
    if not FREEDOOM2.is_file():
        pytest.skip("Debian freedoom is not installed")
    subprocess.run([sys.executable, "-m", "tools.world_cli", "import-doom", str(FREEDOOM2), MAP,
                    "-o", str(tmp_path / "worlds" / f"{WORLD}.usdc")],
                   cwd=REPO, check=True, capture_output=True)  # fmt: skip
    made = Trial(lab, tmp_path, world=WORLD, mcast_range="239.255.16.0/20")
    try:
        made.start_server()
        yield made
    finally:
        made.close()


def _download(trial: Trial, host, path: str, *options: str) -> tuple[int, float]:
    """Bytes (as they crossed the link) and seconds of one GET, as curl measured them."""
    measured = ("-o", "/dev/null", "-w", "%{size_download} %{time_total}", f"{trial.url}{path}")
    size, seconds = trial.run(host, "curl", "-sf", *options, *measured).split()
    return int(size), float(seconds)


def _connected(trial: Trial, host) -> bool:
    """The scene server holds an established TCP connection from `host`."""
    lines = trial.run(trial.server_host, "ss", "-Htn", "state", "established", "sport", "=",
                      f":{PORT}").splitlines()  # fmt: skip
    return any(line.split()[-1].rsplit(":", 1)[0] == host.address for line in lines)


def _first_detailed_frame_s(video: Path) -> float | None:
    """Seconds into the recording of the first frame with more than a few colours: the first
    views may be flat, drawn from the coarsest mips that arrive first."""
    capture = cv2.VideoCapture(str(video))
    index = 0
    try:
        while True:
            ok, frame = capture.read()
            if not ok:
                return None
            if len(np.unique(frame.reshape(-1, 3), axis=0)) > DETAILED_COLOURS:
                return index / FRAME_FPS
            index += 1
    finally:
        capture.release()


def test_progressive_streaming_over_a_slow_link(slow_trial):
    trial = slow_trial
    server_host, slow_host, anne_host, bert_host = trial.lab.hosts
    manifest = trial.manifest()
    world_bytes = sum(c["size"] for c in manifest["chunks"])
    room_bytes = sum(c["size"] for c in manifest["chunks"] if c["kind"] != "texture-mip")
    served = trial.agent(slow_host, "digest", trial.url, WORLD)
    # Everyone starts at MAP12's first spawn (the trial's room A is spawn 0).
    people = [trial.start_client(host, name, [{"wait": STAY_S}], "--no-audio", room="A")
              for host, name in ((anne_host, "anne"), (bert_host, "bert"))]  # fmt: skip
    met = wait_for(lambda: all(c.kinds("first-frame") for c in people), 45)
    assert met, "anne and bert never saw each other's video"
    manifest_bytes, _ = _download(trial, slow_host, f"/worlds/{WORLD}", "--compressed")
    assert manifest_bytes < MANIFEST_SHARE * world_bytes, (
        f"the manifest crosses the link as {manifest_bytes} B, the world's chunks are "
        f"{world_bytes} B: a slow link spends most of the wait on the manifest"
    )
    _download(trial, slow_host, USDC)  # the server builds the file once a version: not timed
    usdc_bytes, unlimited_s = _download(trial, slow_host, USDC)

    server_host.limit_rate(f"{RATE_BITS // 1000}kbit")
    _, limited_s = _download(trial, slow_host, USDC)
    usdc_floor = usdc_bytes / RATE_BYTES
    assert limited_s >= BITE * usdc_floor > unlimited_s, (
        f"{usdc_bytes} bytes took {limited_s:.2f} s limited, {unlimited_s:.2f} s not: "
        f"the {RATE_BITS} bit/s limit does not bite"
    )

    video = trial.folder / "slow.mp4"
    started = time.monotonic()
    slow = trial.start_client(slow_host, "slow", [{"wait": STAY_S}], "--no-audio",
                              "--record", str(video), room="A", video=False)  # fmt: skip
    # The link's clock starts when the client reaches the server, not at its launch: how long
    # a loaded machine takes to start a client process is not the link's doing.
    assert wait_for(lambda: _connected(trial, slow_host), 60), slow.log.read_text()[-2000:]
    reached = time.monotonic()
    # Nothing streams before the manifest is in: it crosses the link too.
    floor = (manifest_bytes + world_bytes) / RATE_BYTES
    rooms_floor = (manifest_bytes + room_bytes) / RATE_BYTES
    whole = wait_for(lambda: any(e["stats"]["digest"] == served["digest"]
                                 for e in slow.kinds("stats")), 3 * floor + 30)  # fmt: skip
    stop(slow.process)  # SIGTERM: the client closes its recording
    events = slow.read_events()
    assert whole, f"the slow client never had the whole world: {slow.log.read_text()[-2000:]}"
    first = min(e["time"] for e in events)
    everything = next(e["time"] for e in slow.kinds("stats")
                      if e["stats"]["digest"] == served["digest"])  # fmt: skip
    spawn_s, all_rooms_s = first - reached, everything - reached
    joined = [e for e in slow.kinds("joined-group") if e["time"] == first]
    assert joined, "the slow client joined no room group when its spawn room arrived"
    assert spawn_s < WELL_BEFORE * floor, (
        f"the spawn room took {spawn_s:.2f} s, the whole world's floor is {floor:.2f} s"
    )
    assert all_rooms_s >= BITE * rooms_floor, "the rooms came faster than the link allows"
    detailed = _first_detailed_frame_s(video)
    assert detailed is not None, "the slow client never drew more than a flat view"
    assert spawn_s + detailed < all_rooms_s, "the view had no detail until the world was whole"

    seen = [e["time"] - reached for e in slow.kinds("first-frame")]
    assert len(seen) == len(people) and max(seen) < all_rooms_s, (
        f"the slow client saw {len(seen)} of {len(people)} people before its world was whole"
    )
    decoded = {c.name: frames_between(c.kinds("stats"), reached, everything) for c in people}
    assert all(decoded.values()), f"video stopped while the world streamed: {decoded}"
    print(
        f"\nMAP12 over {RATE_BITS / 1e6:g} Mbit/s: world.usdc {usdc_bytes} B in {limited_s:.2f} s "
        f"(floor {usdc_floor:.2f} s, {unlimited_s:.3f} s unlimited); stream {world_bytes} B "
        f"(rooms {room_bytes} B), manifest {manifest_bytes} B: floor {floor:.2f} s "
        f"(rooms {rooms_floor:.2f} s); "
        f"the client reached the server {reached - started:.2f} s after its launch; "
        f"spawn room drawn {spawn_s:.2f} s after that, with detail {spawn_s + detailed:.2f} s, "
        f"all {len(manifest['rooms'])} rooms "
        f"{all_rooms_s:.2f} s; it saw both people's video {max(seen):.2f} s after reaching it; "
        f"video decoded by them meanwhile: {decoded}"
    )
