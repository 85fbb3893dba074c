"""The client end to end: real scene server, real headless clients, real multicast on loopback.

Expectations come from the geometry, not from running the client: a pinhole camera gives the
screen column a pose implies, the paper's pan law gives which ear a voice belongs in.
"""

from __future__ import annotations

import itertools
import math
import select
import shutil
import subprocess
import sys
import time
import wave
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from client.audio.devices import read_wav
from client.audio.jitter import JitterBuffer
from client.participants import Participant
from client.render.sprites import SpriteKind, default_bitmap
from client.session import Session, SessionConfig
from protocol import pose, rtp
from protocol.chat import is_chat
from protocol.edit_batch import encode_batch
from protocol.multicast import join, open_receiver
from protocol.scene import SetHeights
from tests.audio.clicks import assert_no_clicks
from tests.client.conftest import step_sessions
from tests.relay import LossyRelay
from tools.demo import free_port

pytestmark = pytest.mark.slow
ALSA_VOICE = "/usr/share/sounds/alsa/Front_Center.wav"
SINE_HZ = 440  # what the ffmpeg participant says
FRAME_SAMPLES = 160  # 20 ms, the jitter buffer's frame
WIDTH, HEIGHT = 640, 480
REPO = Path(__file__).resolve().parents[2]


def _in_process(url: str, world: str, name: str = "bob") -> Session:
    session = Session(SessionConfig(url, world, name, WIDTH, HEIGHT))
    session.connect(time.monotonic)
    return session


def _run_until(session: Session, done, timeout: float) -> bool:
    return step_sessions([session], timeout, done)


def _kinds(events: list[dict], kind: str) -> list[dict]:
    return [e for e in events if e["kind"] == kind]


def test_walking_into_the_next_room_hops_groups(server, client) -> None:
    west = server.manifest("hop")["rooms"][0]["channel"]
    watch = open_receiver(west["port"] + 4)
    join(watch, west["group"])
    steps = [{"wait": 1}, {"goto": [18, 3]}, {"wait": 2}]
    ada = client(server.url, "hop", "ada", steps, "--synthetic", "1", "--no-audio",
                 "--radius", "4")  # fmt: skip
    # The room each pose on west's group says it was sent from: read from the packet, not
    # from when this loop got round to it (a loaded machine can hold a packet here for long).
    sent_from: list[int] = []
    while ada.process.poll() is None:
        if select.select([watch], [], [], 0.1)[0]:
            data = watch.recv(65536)
            if not is_chat(data) and (packet := rtp.decode_rtp(data)).payload_type == 97:
                sent_from.append(pose.decode_pose(packet.payload).room_id)
    ada.finish()
    watch.close()
    events = ada.read_events()
    entered = _kinds(events, "entered-room")
    assert [e["room"] for e in entered] == [1]
    crossed = entered[0]["time"]
    joined = {e["room"]: e["time"] for e in _kinds(events, "joined-group")}
    left = {e["room"]: e["time"] for e in _kinds(events, "left-group")}
    assert joined[0] < joined[1] < crossed, "east's group is joined before the doorway"
    assert crossed < left[0], "west's group is left after crossing, not before"
    assert 0 in sent_from, "ada's poses were on west's group while there"
    assert 1 not in sent_from, "ada still sends to west's group from east"


def _standing_at(session: Session, place: tuple[float, float]) -> bool:
    """Someone who sends a pose has stopped at `place` in `session`'s view of the world."""
    people = [p for p in session.table.participants.values() if p.has_pose]
    return (
        bool(people)
        and people[0].remote_pose.pose.velocity == (0.0, 0.0, 0.0)
        and (math.dist(people[0].position(time.monotonic())[:2], place) < 0.35)
    )


def _pinhole_column(session: Session, x: float, y: float) -> float:
    """Column of a point for a 90-degree camera: right = forward rotated clockwise."""
    fx, fy = math.cos(session.yaw), math.sin(session.yaw)
    ahead = (x - session.x) * fx + (y - session.y) * fy
    right = (x - session.x) * fy - (y - session.y) * fx
    return WIDTH / 2 + (WIDTH / 2) * right / ahead


def test_video_plane_is_drawn_where_the_pose_says_and_cut_out(server, client) -> None:
    steps = [{"goto": [7, 4]}, {"face": 180}, {"wait": 30}]
    client(server.url, "view", "ada", steps, "--spawn", "1", "--synthetic", "1", "--segment",
           "--no-audio")  # fmt: skip
    bob = _in_process(server.url, "view")
    try:

        def ada_still() -> bool:
            people = list(bob.table.participants.values())
            return _standing_at(bob, (7, 4)) and people[0].frame is not None

        assert _run_until(bob, ada_still, 40), "ada never arrived in bob's view"
        now = time.monotonic()
        ada = next(iter(bob.table.participants.values()))
        assert ada.segmented
        with_ada = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
        bob.render(with_ada, now)
        empty = np.zeros_like(with_ada)
        bob.renderer.render(bob.compiled, bob.camera(), [], out=empty)
        x, y, _ = ada.position(now)
        left = _pinhole_column(bob, x, y + 0.6)  # the plane faces -x: its ends at y +- 0.6
        right = _pinhole_column(bob, x, y - 0.6)
        changed = np.any(with_ada != empty, axis=2)
        columns = np.flatnonzero(changed.any(axis=0))
        assert len(columns), "ada's plane is not drawn"
        assert left - 3 <= columns.min() and columns.max() <= right + 3
        centre = _pinhole_column(bob, x, y)
        assert columns.min() < centre < columns.max()
        inside = changed[:, math.ceil(left) : math.floor(right)]
        rows = np.flatnonzero(inside.any(axis=1))
        plane = inside[rows.min() : rows.max() + 1]
        # Segmented: the figure is drawn, the background around it is transparent.
        assert 0.05 < plane.mean() < 0.9
    finally:
        bob.close(time.monotonic())


def test_a_lurker_shows_the_default_bitmap(server, client) -> None:
    client(server.url, "lurker", "lou", [{"goto": [7, 4]}, {"face": 180}, {"wait": 30}],
           "--spawn", "1", "--no-video", "--no-audio")  # fmt: skip
    bob = _in_process(server.url, "lurker")
    try:
        assert _run_until(bob, lambda: _standing_at(bob, (7, 4)), 40), "lou never arrived"
        now = time.monotonic()
        (lou,) = [s for s in bob.sprites(now) if s.kind == SpriteKind.PARTICIPANT]
        assert lou.frame is None, "a lurker sends no video"
        seen = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
        bob.render(seen, now)
        # The same plane carrying the default bitmap as its (segmented) video looks the same.
        shown = replace(lou, frame=default_bitmap(), segmented=True)
        expected = np.zeros_like(seen)
        bob.renderer.render(bob.compiled, bob.camera(), [shown], out=expected)
        empty = np.zeros_like(seen)
        bob.renderer.render(bob.compiled, bob.camera(), [], out=empty)
        assert np.any(seen != empty) and np.array_equal(seen, expected)
    finally:
        bob.close(time.monotonic())


def _frames_decoded(session: Session) -> dict[str, int]:
    return {p.name: p.frame_serial for p in session.table.participants.values()}


def test_video_is_decoded_within_the_radius_and_the_budget_only(server, client) -> None:
    """bob (budget 1) and bea (budget 8) stand at (3, 3), visibility radius 12 m (outer 16)."""
    sessions = [Session(SessionConfig(server.url, "budget", name, 160, 120, decode_budget=n))
                for name, n in (("bob", 1), ("bea", 8))]  # fmt: skip
    for session in sessions:
        session.connect(time.monotonic)
    try:
        step_sessions(sessions, 0.2)
        places = {"ada": (5, 3), "cleo": (8, 4), "dan": (28, 3)}  # dan: 25 m away, in east
        for seed, (name, place) in enumerate(places.items(), start=1):
            client(server.url, "budget", name, [{"goto": list(place)}, {"wait": 30}], "--spawn",
                   "1", "--synthetic", str(seed), "--no-audio")  # fmt: skip

        def placed(session: Session) -> bool:
            now = time.monotonic()
            where = {p.name: p.position(now)[:2] for p in session.table.participants.values()}
            return set(places) <= set(where) and all(  # bob and bea see each other too
                math.dist(where[n], places[n]) < 0.35 for n in places
            )

        assert step_sessions(sessions, 40, lambda: all(map(placed, sessions))), "not arrived"
        # While they walked the ranking changed; standing, it holds.
        before = [_frames_decoded(session) for session in sessions]

        def decoded() -> list[dict[str, int]]:
            return [{name: count - was[name] for name, count in _frames_decoded(session).items()}
                    for session, was in zip(sessions, before, strict=True)]  # fmt: skip

        def enough() -> bool:
            bob, bea = decoded()
            return min(bob["ada"], bea["ada"], bea["cleo"]) >= 5

        step_sessions(sessions, 2.0)  # 20 frames sent by each
        step_sessions(sessions, 20, enough)  # on, if a loaded machine held the senders up
        bob, bea = decoded()
        assert bob["ada"] >= 5 and bob["cleo"] == bob["dan"] == 0, bob  # the best-ranked only
        assert bea["ada"] >= 5 and bea["cleo"] >= 5 and bea["dan"] == 0, bea  # pruned: dan
    finally:
        for session in sessions:
            session.close(time.monotonic())


def test_voice_is_panned_to_the_side_the_speaker_stands(server, client, tmp_path) -> None:
    # bob stands at (3, 3) facing +x; ada talks from (5, 5): 45 degrees to his left.
    steps = [{"goto": [5, 5]}, {"wait": 8}]
    client(server.url, "voice", "ada", steps, "--spawn", "1", "--no-video", "--wav", ALSA_VOICE)
    wav = tmp_path / "bob.wav"
    bob = client(server.url, "voice", "bob", [{"wait": 14}], "--no-video", "--no-audio",
                 "--audio-out", str(wav))  # fmt: skip
    bob.finish()
    with wave.open(str(wav)) as file:
        stereo = np.frombuffer(file.readframes(file.getnframes()), "<i2").reshape(-1, 2)
    energy = (stereo.astype(np.float64) ** 2).sum(axis=0)
    assert energy[0] > 0, "bob heard nothing"
    # The paper's pan law at q = 45 degrees: L/R amplitude (1 + sin q)/(1 - sin q) = 5.8.
    assert energy[0] > 4 * energy[1]
    assert len(read_wav(wav)) > 8000 * 10  # the mix ran for the whole stay


def test_every_chat_line_arrives(server, client) -> None:
    lines = [f"line {n}: {'x' * n}" for n in range(8)]
    steps = [{"wait": 2}, *({"say": text} for text in lines), {"wait": 3}]
    ada = client(server.url, "chat", "ada", steps, "--spawn", "1", "--no-video", "--no-audio")
    bob = _in_process(server.url, "chat")
    try:
        # A line may come before ada's first RTCP NAME; it is labelled once the name comes.
        _run_until(bob, lambda: bob.chat_log == [("ada", text) for text in lines], 30)
    finally:
        bob.close(time.monotonic())
    ada.finish()
    assert bob.chat_log == [("ada", text) for text in lines]


def test_an_edit_appears_in_the_view_within_a_second(server) -> None:
    bob = _in_process(server.url, "edit")
    try:
        before = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
        _run_until(bob, lambda: False, 1.0)
        bob.render(before, time.monotonic())
        version = bob.assembled.version
        server.post_edit("edit", encode_batch([SetHeights(0, 0.0, 4.5)]))
        posted = time.monotonic()
        assert _run_until(bob, lambda: bob.assembled.version > version, 1.0)
        after = np.zeros_like(before)
        bob.render(after, time.monotonic())
        assert time.monotonic() - posted < 1.0
        assert float(bob.compiled.world.rooms["ceiling"][0]) == pytest.approx(4.5)
        # The ceiling rose: rows above the horizon changed, the floor below did not move.
        upper = np.any(before[: HEIGHT // 2] != after[: HEIGHT // 2], axis=2).mean()
        assert upper > 0.05
        assert any(e.kind == "world-updated" for e in bob.events)
    finally:
        bob.close(time.monotonic())


def test_a_client_behind_the_world_version_catches_up_when_a_pose_says_so(server, client):
    bob = _in_process(server.url, "behind")
    try:

        async def lost(signed: bytes) -> None:
            """The update's stream frame and its multicast datagram both go missing."""

        bob.link._on_update = lost
        version = bob.assembled.version
        server.post_edit("behind", encode_batch([SetHeights(0, 0.0, 4.5)]))
        _run_until(bob, lambda: False, 1.5)
        assert bob.assembled.version == version, "bob missed the edit"
        # ada arrives after the edit: her poses carry the new version.
        client(server.url, "behind", "ada", [{"wait": 8}], "--no-video", "--no-audio")
        assert _run_until(bob, lambda: bob.assembled.version > version, 20), "bob stayed behind"
        assert float(bob.compiled.world.rooms["ceiling"][0]) == pytest.approx(4.5)
        assert [e.version for e in bob.events if e.kind == "world-behind"][:1] == [version + 1]
    finally:
        bob.close(time.monotonic())


def _ffmpeg(seconds: int, audio: str, video: str | None = None,
            packet_samples: int = 1024) -> subprocess.Popen:  # fmt: skip
    """Stock ffmpeg as a participant: lavfi's sine as PCMU over RTP to the `audio` URL, in
    packets of `packet_samples` (ffmpeg's own default is 1,024), and, given a `video` URL,
    testsrc as MJPEG over RTP to it."""
    sine = f"sine=frequency={SINE_HZ}:sample_rate=8000:samples_per_frame={packet_samples}"
    command = ["ffmpeg", "-loglevel", "error", "-re", "-t", str(seconds), "-f", "lavfi", "-i", sine]
    if video is not None:
        command += ["-t", str(seconds), "-f", "lavfi", "-i", "testsrc=size=160x120:rate=10",
                    "-map", "1:v", "-c:v", "mjpeg", "-huffman", "default", "-pix_fmt", "yuvj420p",
                    "-f", "rtp", video]  # fmt: skip
    command += ["-map", "0:a", "-c:a", "pcm_mulaw", "-ar", "8000", "-ac", "1", "-f", "rtp", audio]
    return subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True)  # fmt: skip


def _ffmpeg_into(group: str, port: int, seconds: int) -> subprocess.Popen:
    """ffmpeg sending MJPEG on the room's video port, PCMU on its audio port. Bound to
    127.0.0.1, its multicast leaves by loopback (Linux routes a bound source's multicast so)."""
    where = "?localaddr=127.0.0.1&ttl=1"
    return _ffmpeg(seconds, f"rtp://{group}:{port}{where}", f"rtp://{group}:{port + 2}{where}")


@pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="needs ffmpeg")
def test_an_ffmpeg_sender_rides_the_cylinder(server) -> None:
    east = server.manifest("poseless")["rooms"][1]["channel"]
    bob = _in_process(server.url, "poseless")
    sender = _ffmpeg_into(east["group"], east["port"], 30)
    try:
        # The cylinder (26, 3) has facet 0 at (27, 3) facing +x: stand east of it, facing west.
        bob.teleport(29.5, 3.0, math.pi)
        people = bob.table.participants

        def seen_and_heard() -> bool:
            poseless = [p for p in people.values() if not p.has_pose]
            return any(p.frame is not None for p in poseless) and any(
                p.heard_audio >= 0 for p in poseless
            )

        assert _run_until(bob, seen_and_heard, 20), "ffmpeg's streams never arrived"
        assert not any(p.has_pose for p in people.values())
        video = next(p for p in people.values() if p.frame is not None)
        assert len(np.unique(video.frame)) > 4, "testsrc's bars and gradients, not a flat frame"
        now = time.monotonic()
        drawn = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
        bob.render(drawn, now)
        empty = np.zeros_like(drawn)
        bob.renderer.render(bob.compiled, bob.camera(), [], out=empty)
        half = math.tan(math.pi / 6)  # facet half-width for six facets of apothem 1
        left, right = _pinhole_column(bob, 27, 3 - half), _pinhole_column(bob, 27, 3 + half)
        columns = np.flatnonzero(np.any(drawn != empty, axis=2).any(axis=0))
        assert len(columns), "nothing drawn on the cylinder"
        assert left - 3 <= columns.min() and columns.max() <= right + 3
        assert columns.max() - columns.min() > 0.8 * (right - left), "the facet is not filled"
        # Its voice comes from the cylinder straight ahead: both ears alike.
        mixed = np.concatenate([bob.mix_block(now + i * 0.02) for i in range(25)])
        energy = (mixed.astype(np.float64) ** 2).sum(axis=0)
        assert energy.min() > 0 and energy.max() / energy.min() < 1.5
    finally:
        sender.terminate()
        sender.wait(timeout=10)
        bob.close(time.monotonic())


LOSSY_SECONDS = 8


def _sequences(datagrams: list[bytes]) -> list[int]:
    return [rtp.decode_rtp(d).sequence for d in datagrams]


def _calm_target_delay(voice: Participant) -> float:
    """The playout delay the same buffer settles on when the same packets come evenly."""
    calm = JitterBuffer(voice.jitter.config)
    for n in range(50):
        calm.push(n * FRAME_SAMPLES, np.zeros(FRAME_SAMPLES, np.float32), n * FRAME_SAMPLES / 8000)
    return calm.stats().target_delay


def _voices(session: Session) -> list[Participant]:
    return [p for p in session.table.participants.values() if p.heard_audio >= 0]


def _played_out(session: Session) -> bool:
    """Someone was heard, and everything they sent has been played."""
    voices = _voices(session)
    return bool(voices) and all(p.jitter.stats().depth_frames == 0 for p in voices)


@pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="needs ffmpeg")
def test_an_ffmpeg_voice_through_a_lossy_reordering_relay_plays_without_clicks(server) -> None:
    """ffmpeg's 20 ms PCMU packets reach bob's room through a relay that drops 30% and holds
    each kept packet 0-80 ms, so they arrive reordered. bob's jitter buffer must stretch its
    delay over the reordering and conceal only what the relay dropped, and what bob plays
    must have no step sharper than concealment allows."""
    east = server.manifest("lossy")["rooms"][1]["channel"]
    played: list[np.ndarray] = []
    bob = _in_process(server.url, "lossy")
    bob.audio_sink = played.append
    try:
        bob.teleport(29.5, 3.0, math.pi)  # before the cylinder the ffmpeg voice rides

        def in_east() -> bool:
            return any(e.kind == "joined-group" and e.room == 1 for e in bob.events)

        assert _run_until(bob, in_east, 20), "bob never joined east's group"
        with LossyRelay(east["group"], east["port"], loss=0.3, max_delay=0.08, seed=5) as relay:
            url = f"rtp://127.0.0.1:{relay.port}?localaddr=127.0.0.1&rtcpport=9"  # RTCP: discard
            sender = _ffmpeg(LOSSY_SECONDS, url, packet_samples=FRAME_SAMPLES)

            def sent_and_played() -> bool:
                return sender.poll() is not None and relay.idle and _played_out(bob)

            try:
                finished = _run_until(bob, sent_and_played, LOSSY_SECONDS + 10)
            finally:
                sender.terminate()
                sender.wait(timeout=10)
        assert sender.returncode == 0, (
            f"ffmpeg failed: {sender.stderr.read().decode(errors='replace')}"
        )
        voices = _voices(bob)
        assert finished and len(voices) == 1, (
            f"ffmpeg's voice did not play out within {LOSSY_SECONDS + 10} s: the relay took "
            f"{len(relay.received)} packets and forwarded {len(relay.forwarded)}; bob hears "
            f"{[p.jitter.stats() for p in voices]}"
        )
        stats = voices[0].jitter.stats()
        calm = _calm_target_delay(voices[0])
        unvalidated = bob.table.unvalidated
    finally:
        bob.close(time.monotonic())
    order = _sequences(relay.forwarded)
    assert sum(a > b for a, b in itertools.pairwise(order)) > 0, "the relay reordered nothing"
    # Every forwarded packet reached the buffer, but those a new source sends on probation
    # (all but the one held until it is believed).
    assert stats.received + stats.late + stats.duplicates == len(order) - (unvalidated - 1)
    # One 20 ms packet is one frame, and each frame is either received (played, or skipped
    # to cut latency) or concealed: had no packet when due, so a packet the buffer let come
    # too late (reordered past its delay) counts as a loss too. What the relay dropped in the
    # first and last few frames may fall outside playout.
    frames = stats.received + stats.concealed
    dropped = len(relay.dropped) / len(relay.received)
    assert stats.concealed / frames == pytest.approx(dropped, abs=0.03), stats
    assert stats.target_delay > calm, "the playout delay did not stretch over the jitter"
    left = np.concatenate(played)[:, 0]  # the voice is straight ahead: both ears alike
    assert_no_clicks(left, float(np.max(np.abs(left))), SINE_HZ)


def test_walking_through_a_federation_link_hops_to_the_other_server(linked, client) -> None:
    near, far = linked
    hall = near.manifest("near")["rooms"][0]["channel"]["group"]
    lobby = far.manifest("far")["rooms"][0]["channel"]["group"]
    # (12, 3) lies past near's linked east wall; in far's lobby it is a spot 3 m from the spawn.
    carl = client(near.url, "near", "carl", [{"goto": [12, 3]}, {"wait": 1}], "--no-video",
                  "--no-audio")  # fmt: skip
    output = carl.finish()
    events = carl.read_events()
    hopped = _kinds(events, "hopped")
    assert [e["text"] for e in hopped] == [f"{far.url}/worlds/far"]
    at = hopped[0]["time"]
    assert [e["group"] for e in _kinds(events, "left-group") if e["time"] <= at] == [hall]
    assert [e["group"] for e in _kinds(events, "joined-group") if e["time"] >= at] == [lobby]
    assert "carl (you): lobby at (12." in output, output


@pytest.mark.parametrize("where", ["no-server", "no-such-world"])
def test_a_missing_server_or_world_is_one_clear_line(server, where: str) -> None:
    url = f"http://127.0.0.1:{free_port()}" if where == "no-server" else server.url
    command = [sys.executable, "-m", "tools.client_cli", "--server", url, "--world", "nowhere",
               "--name", "ada", "--headless", "--no-video", "--no-audio"]  # fmt: skip
    done = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode == 1
    lines = [line for line in done.stderr.splitlines() if line.startswith("cuvr-client:")]
    assert len(lines) == 1 and "nowhere" in lines[0] and "Traceback" not in done.stderr
