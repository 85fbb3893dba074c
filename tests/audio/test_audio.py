"""Spatial audio: pan law, cardioid, wall occlusion and the jitter buffer, measured on output."""

import itertools
import shutil
import socket
import subprocess
import time
import wave

import numpy as np
import pytest

from client.audio.devices import WavWriter, read_wav
from client.audio.jitter import JitterBuffer
from client.audio.mixer import Sources, SpatialMixer
from client.audio.reverb import Reverb, RoomAcoustics
from client.audio.spatial import Directivity, Distance, Listener, Pan, SpatialModel
from protocol import mulaw, rtp
from tests.audio.clicks import assert_no_clicks
from worlds.builder import RoomSpec, WallOverride, build_world
from worlds.compiled import compile_world
from worlds.model import WallFlag

RATE = 8000
FRAME = 160


def noise(seconds: float, seed: int = 0) -> np.ndarray:
    return (np.random.default_rng(seed).uniform(-0.5, 0.5, int(seconds * RATE))).astype(np.float32)


def render_wav(path, mixer: SpatialMixer, listener: Listener, x, y, fx, fy, signal) -> None:
    sources = Sources(np.array([0]), np.array([x]), np.array([y]), np.array([fx]), np.array([fy]))
    with WavWriter(path) as out:
        for start in range(0, len(signal) - FRAME + 1, FRAME):
            out.write(mixer.mix(listener, sources, signal[None, start : start + FRAME]))


def channel_rms(path) -> tuple[float, float]:
    """Read the WAV back with the standard library, independently of our writer."""
    with wave.open(str(path), "rb") as file:
        assert (file.getnchannels(), file.getframerate()) == (2, RATE)
        pcm = np.frombuffer(file.readframes(file.getnframes()), "<i2").reshape(-1, 2) / 32768
    return tuple(float(np.sqrt(np.mean(pcm[:, c] ** 2))) for c in (0, 1))


# Source 2 m away at azimuth q (positive = to the listener's left), facing the listener.
AZIMUTHS = {"left": 90.0, "front-left": 30.0, "centre": 0.0, "front-right": -40.0,
            "right": -90.0, "behind": 180.0, "behind-left": 150.0}  # fmt: skip


def place(q_deg: float, distance: float = 2.0) -> tuple[float, float, float, float]:
    q = np.radians(q_deg)
    x, y = distance * np.cos(q), distance * np.sin(q)
    return x, y, -x, -y


@pytest.mark.parametrize("name", AZIMUTHS)
def test_paper_pan_law_interaural_level_difference(tmp_path, name):
    q = np.radians(AZIMUTHS[name])
    path = tmp_path / f"{name}.wav"
    model = SpatialModel(pan=Pan.PAPER, directivity=Directivity.NONE)
    render_wav(path, SpatialMixer(model), Listener(0, 0, 0), *place(AZIMUTHS[name]), noise(1))
    left, right = channel_rms(path)
    expected_left, expected_right = (1 + np.sin(q)) / 2, (1 - np.sin(q)) / 2
    if min(expected_left, expected_right) < 1e-6:
        silent = right if expected_right < 1e-6 else left
        assert silent < 1e-4  # fully panned: the far speaker is silent
        return
    ild = 20 * np.log10(left / right)
    assert ild == pytest.approx(20 * np.log10(expected_left / expected_right), abs=0.2)


@pytest.mark.parametrize("q_deg", [60.0, 0.0, -30.0, -90.0])
def test_equal_power_pan_follows_web_audio(tmp_path, q_deg):
    path = tmp_path / "ep.wav"
    model = SpatialModel(pan=Pan.EQUAL_POWER, directivity=Directivity.NONE)
    render_wav(path, SpatialMixer(model), Listener(0, 0, 0), *place(q_deg), noise(1))
    left, right = channel_rms(path)
    x = (90 - q_deg) / 180  # Web Audio's pan position for azimuth -q (it counts right positive)
    expected = np.array([np.cos(x * np.pi / 2), np.sin(x * np.pi / 2)])
    measured = np.array([left, right])
    # Equal power: the two channels' energies sum to the same total wherever the source is.
    np.testing.assert_allclose(measured / np.hypot(*measured), expected, atol=3e-3)


@pytest.mark.skipif(shutil.which("sox") is None, reason="sox is not installed")
def test_sox_measures_the_same_pan_as_we_expect(tmp_path):
    path = tmp_path / "left30.wav"
    model = SpatialModel(pan=Pan.PAPER, directivity=Directivity.NONE)
    render_wav(path, SpatialMixer(model), Listener(0, 0, 0), *place(30.0), noise(1))
    levels = []
    for channel in (1, 2):
        stats = subprocess.run(["sox", str(path), "-n", "remix", str(channel), "stats"],
                               capture_output=True, text=True, check=True).stderr  # fmt: skip
        line = next(x for x in stats.splitlines() if x.startswith("RMS lev dB"))
        levels.append(float(line.split()[-1]))
    q = np.radians(30)
    assert levels[0] - levels[1] == pytest.approx(
        20 * np.log10((1 + np.sin(q)) / (1 - np.sin(q))), abs=0.2
    )


@pytest.mark.parametrize("theta_deg", [0.0, 90.0, 180.0])
def test_cardioid_attenuation_matches_the_formula(tmp_path, theta_deg):
    a = 0.3
    model = SpatialModel(directivity=Directivity.CARDIOID, cardioid_minimum=a)
    listener = Listener(0, 0, 0)
    x, y = 3.0, 0.0  # straight ahead: both channels equal
    levels = []
    for facing in (np.pi, np.pi + np.radians(theta_deg)):  # facing the listener, then turned
        path = tmp_path / f"face{facing:.2f}.wav"
        render_wav(path, SpatialMixer(model), listener, x, y, np.cos(facing), np.sin(facing),
                   noise(0.5))  # fmt: skip
        levels.append(sum(channel_rms(path)))
    theta = np.radians(theta_deg)
    assert levels[1] / levels[0] == pytest.approx(a + (np.cos(theta) + 1) * (1 - a) / 2, rel=1e-3)


def door_world(door_open: bool, absorption: float):
    """Two rooms 0.2 m apart, joined by a one-metre door room in the middle of the gap."""
    door_ceiling = 2.2 if door_open else 0.0
    rooms = [
        RoomSpec("west", [(0, 0), (4, 0), (4, 4), (0, 4)], absorption=absorption),
        RoomSpec("door", [(4, 1.5), (4.2, 1.5), (4.2, 2.5), (4, 2.5)], ceiling=door_ceiling,
                 absorption=absorption),
        RoomSpec("east", [(4.2, 0), (8, 0), (8, 4), (4.2, 4)], absorption=absorption),
    ]  # fmt: skip
    overrides = [WallOverride((4, 2), WallFlag.DOOR), WallOverride((4.2, 2), WallFlag.DOOR)]
    return compile_world(build_world(rooms, overrides=overrides))


def level_through(tmp_path, compiled, listener_y: float, source_y: float) -> float:
    path = tmp_path / "wall.wav"
    mixer = SpatialMixer(SpatialModel(directivity=Directivity.NONE), compiled)
    render_wav(path, mixer, Listener(2, listener_y, 0), 6, source_y, -1, 0, noise(0.5))
    return sum(channel_rms(path))


def test_a_wall_lowers_the_level_by_its_absorption_and_an_open_door_restores_it(tmp_path):
    absorption = 0.7
    free = level_through(tmp_path, None, 2, 2)
    through_walls = level_through(tmp_path, door_world(True, absorption), 0.5, 0.5)
    closed = level_through(tmp_path, door_world(False, absorption), 2, 2)
    opened = level_through(tmp_path, door_world(True, absorption), 2, 2)
    # Two solid walls (the west room's and the east room's) lie on each blocked path.
    assert through_walls / free == pytest.approx((1 - absorption) ** 2, rel=1e-3)
    assert closed / free == pytest.approx((1 - absorption) ** 2, rel=1e-3)
    assert opened / free == pytest.approx(1.0, rel=1e-3)


def test_gains_ramp_without_a_step_when_a_wall_comes_between():
    compiled = door_world(True, 0.9)
    mixer = SpatialMixer(SpatialModel(directivity=Directivity.NONE), compiled)
    tone = np.full((1, FRAME), 0.5, np.float32)  # DC makes any gain step visible
    listener = Listener(2, 2, 0)
    blocks = []
    for y in (3.5, 3.5, 2.0, 2.0):  # behind two solid walls, then through the open door
        sources = Sources(np.array([0]), np.array([6.0]), np.array([y]), np.ones(1), np.zeros(1))
        blocks.append(mixer.mix(listener, sources, tone)[:, 0])
    signal = np.concatenate(blocks)
    assert signal[-1] > 50 * signal[0]  # the wall really was between them
    assert np.max(np.abs(np.diff(signal))) < 0.5 * 1.0 / FRAME + 1e-6


def sine_packets(count: int, frequency: float = 440.0):
    t = np.arange(count * FRAME) / RATE
    wave_ = (0.5 * np.sin(2 * np.pi * frequency * t)).astype(np.float32)
    return [wave_[i * FRAME : (i + 1) * FRAME] for i in range(count)]


def test_jitter_buffer_survives_loss_and_reordering_without_clicks():
    rng = np.random.default_rng(7)
    packets = sine_packets(500)
    buffer = JitterBuffer()
    arrivals = []
    for seq, samples in enumerate(packets):
        if rng.random() < 0.30:
            continue  # lost
        arrivals.append((seq * 0.02 + rng.uniform(0, 0.06), seq, samples))  # jitter reorders
    arrivals.sort(key=lambda item: item[0])
    assert any(a[1] > b[1] for a, b in itertools.pairwise(arrivals))  # reordered
    output, clock, pending = [], 0.0, list(arrivals)
    while clock < 500 * 0.02 + 0.5:
        while pending and pending[0][0] <= clock:
            when, seq, samples = pending.pop(0)
            buffer.push(seq * FRAME, samples, when)
        output.append(buffer.pop(clock))
        clock += 0.02
    assert_no_clicks(np.concatenate(output), 0.5, 440)
    stats = buffer.stats()
    lost = 500 - len(arrivals)
    assert stats.concealed >= lost - stats.late
    assert stats.received + stats.late == len(arrivals)


def play(buffer: JitterBuffer, arrivals: list[tuple[float, int, np.ndarray]], seconds: float):
    """Push (arrival, timestamp, samples) as the clock reaches them, popping every 20 ms."""
    output, clock, pending = [], 0.0, sorted(arrivals, key=lambda item: item[0])
    while clock < seconds:
        while pending and pending[0][0] <= clock:
            when, timestamp, samples = pending.pop(0)
            buffer.push(timestamp & 0xFFFFFFFF, samples, when)
        output.append(buffer.pop(clock))
        clock += 0.02
    return np.concatenate(output)


def test_jitter_buffer_plays_long_packets_whole_across_a_timestamp_wrap():
    """Stock ffmpeg sends 1,024 samples a packet: every sample must play, in order."""
    signal = np.concatenate(sine_packets(150))  # 3 s
    rng = np.random.default_rng(11)
    origin = 2**32 - 5000  # the RTP timestamp wraps 0.6 s in
    arrivals = [(start / RATE + rng.uniform(0, 0.03), origin + start, signal[start : start + 1024])
                for start in range(0, len(signal), 1024)]  # fmt: skip
    buffer = JitterBuffer()
    output = play(buffer, arrivals, 3.5)
    begin = np.flatnonzero(output)[0] - 1  # the sine starts at 0, its next sample does not
    np.testing.assert_allclose(output[begin : begin + len(signal)], signal, atol=1e-6)
    stats = buffer.stats()
    assert (stats.received, stats.late, stats.dropped_for_latency) == (len(arrivals), 0, 0)
    assert begin / RATE < 0.128 + 0.2  # about one packet of delay, not more


def ffmpeg_pcmu_arrivals(seconds: int) -> list[tuple[float, int, np.ndarray]]:
    """(arrival, timestamp, samples) of a real `ffmpeg -re ... -f rtp` PCMU stream on loopback."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(3.0)
        url = f"rtp://127.0.0.1:{sock.getsockname()[1]}?rtcpport=9"  # RTCP to the discard port
        sender = subprocess.Popen(
            ["ffmpeg", "-loglevel", "error", "-re", "-f", "lavfi", "-i",
             f"sine=frequency=300:sample_rate=8000:duration={seconds}", "-c:a", "pcm_mulaw",
             "-f", "rtp", url], stdin=subprocess.DEVNULL,
        )  # fmt: skip
        arrivals = []
        try:
            while len(arrivals) < seconds * RATE // 1024:
                packet = rtp.decode_rtp(sock.recv(65536))
                samples = mulaw.decode(packet.payload).astype(np.float32) / 32768
                arrivals.append((time.monotonic(), packet.timestamp, samples))
        finally:
            sender.wait(timeout=30)
    start = arrivals[0][0]
    return [(when - start, timestamp, samples) for when, timestamp, samples in arrivals]


@pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="needs ffmpeg")
def test_jitter_buffer_plays_a_real_ffmpeg_stream_whole():
    arrivals = ffmpeg_pcmu_arrivals(2)
    assert {len(samples) for _, _, samples in arrivals} == {1024}  # ffmpeg's packet size
    sent = np.concatenate([samples for _, _, samples in arrivals])
    output = play(JitterBuffer(), arrivals, arrivals[-1][0] + 0.5)
    begin = int(np.argmax(np.all(np.lib.stride_tricks.sliding_window_view(output, 8) == sent[:8],
                                 axis=1)))  # fmt: skip
    np.testing.assert_array_equal(output[begin : begin + len(sent)], sent)


@pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="needs ffmpeg")
def test_a_lost_ffmpeg_packet_is_concealed_whole_not_silenced():
    """ffmpeg's packets are 128 ms: losing one must smear over all of it, not fall silent
    partway as after a pause."""
    arrivals = ffmpeg_pcmu_arrivals(2)
    lost = len(arrivals) // 2
    buffer = JitterBuffer()
    output = play(buffer, arrivals[:lost] + arrivals[lost + 1 :], arrivals[-1][0] + 0.5)
    frames = output.reshape(-1, FRAME)
    audible = np.abs(frames).max(axis=1) > 1e-3
    first, last = np.flatnonzero(audible)[[0, -1]]
    assert audible[first : last + 1].all()  # no silent frame from first sound to last
    assert buffer.stats().concealed >= 1024 // FRAME


def test_one_long_packet_stops_costing_delay_once_short_packets_follow():
    """A sender that once sent 1,024 samples and then 160 a packet gets back a short delay
    and the usual concealment limit, instead of paying for that one packet forever."""
    short = JitterBuffer()
    for seq, samples in enumerate(sine_packets(60)):
        short.push(seq * FRAME, samples, seq * 0.02)
    changed = JitterBuffer()
    changed.push(0, np.concatenate(sine_packets(1024 // FRAME + 1))[:1024], 0.0)
    assert changed.stats().target_delay >= 1024 / RATE  # a long packet must arrive whole
    for seq, samples in enumerate(sine_packets(60)):
        changed.push(1024 + seq * FRAME, samples, 0.128 + seq * 0.02)
    assert changed.stats().target_delay == short.stats().target_delay


def test_jitter_buffer_reports_depth_and_adapts_its_delay():
    packets = sine_packets(100)
    calm, jumpy = JitterBuffer(), JitterBuffer()
    rng = np.random.default_rng(3)
    for seq, samples in enumerate(packets):
        calm.push(seq * FRAME, samples, seq * 0.02)
        jumpy.push(seq * FRAME, samples, seq * 0.02 + rng.uniform(0, 0.08))
    assert jumpy.stats().target_delay > calm.stats().target_delay
    assert calm.stats().depth_frames == 100


def test_wav_round_trip_through_reader(tmp_path):
    path = tmp_path / "tone.wav"
    tone = sine_packets(10)
    with WavWriter(path, channels=1) as out:
        for frame in tone:
            out.write(frame)
    np.testing.assert_allclose(read_wav(path), np.concatenate(tone), atol=1 / 32767)


def web_audio_distance_gain(model: str, d: float, ref=1.0, rolloff=1.0, far=50.0) -> float:
    """The PannerNode distance formulas, written from the Web Audio specification."""
    d = max(d, ref)
    if model == "inverse":
        return ref / (ref + rolloff * (d - ref))
    if model == "linear":
        return 1 - rolloff * (min(d, far) - ref) / (far - ref)
    return (d / ref) ** -rolloff


def level_at(tmp_path, model: SpatialModel, distance: float) -> float:
    path = tmp_path / f"d{distance}.wav"
    mixer = SpatialMixer(model)
    render_wav(path, mixer, Listener(0, 0, 0), distance, 0.0, -1.0, 0.0, noise(0.25))
    return sum(channel_rms(path))


@pytest.mark.parametrize(
    ("distance", "per_doubling_db"),
    [(Distance.INVERSE_SQUARE, -12.04), (Distance.INVERSE, -6.02), (Distance.EXPONENTIAL, -6.02)],
)
def test_distance_laws_fall_per_doubling_and_clamp_near_zero(tmp_path, distance, per_doubling_db):
    model = SpatialModel(distance=distance, directivity=Directivity.NONE)
    near, far = level_at(tmp_path, model, 2.0), level_at(tmp_path, model, 4.0)
    assert 20 * np.log10(far / near) == pytest.approx(per_doubling_db, abs=0.05)
    at_reference = level_at(tmp_path, model, model.ref_distance)
    assert level_at(tmp_path, model, 0.05) == pytest.approx(at_reference, rel=1e-3)


@pytest.mark.parametrize("name", ["inverse", "linear", "exponential"])
@pytest.mark.parametrize("rolloff", [0.5, 2.0])
def test_web_audio_distance_models_follow_the_specification(tmp_path, name, rolloff):
    model = SpatialModel(distance=Distance(name), directivity=Directivity.NONE, rolloff=rolloff,
                         ref_distance=1.5, max_distance=20.0)  # fmt: skip
    base = level_at(tmp_path, model, 1.5)
    for d in (3.0, 9.0):
        expected = web_audio_distance_gain(name, d, 1.5, rolloff, 20.0) / web_audio_distance_gain(
            name, 1.5, 1.5, rolloff, 20.0
        )
        assert level_at(tmp_path, model, d) / base == pytest.approx(max(expected, 0), abs=2e-4)


@pytest.mark.parametrize("theta_deg", [0.0, 30.0, 90.0, 120.0, 180.0])
def test_cone_gain_follows_web_audio(tmp_path, theta_deg):
    """Inner 90°, outer 270°: full gain within 45° of the facing, outer gain beyond 135°."""
    model = SpatialModel(directivity=Directivity.CONE, pan=Pan.EQUAL_POWER)
    inner, outer, outer_gain = model.cone_inner_deg / 2, model.cone_outer_deg / 2, 0.3
    blend = min(max((theta_deg - inner) / (outer - inner), 0.0), 1.0)
    expected = 1 + blend * (outer_gain - 1)
    levels = []
    for turn in (0.0, np.radians(theta_deg)):
        facing = np.pi + turn  # the source at (3, 0) faces the listener, then turns away
        path = tmp_path / f"cone{turn:.2f}.wav"
        render_wav(path, SpatialMixer(model), Listener(0, 0, 0), 3.0, 0.0, np.cos(facing),
                   np.sin(facing), noise(0.25))  # fmt: skip
        levels.append(sum(channel_rms(path)))
    assert levels[1] / levels[0] == pytest.approx(expected, rel=1e-3)


def test_reverb_tail_decays_in_the_sabine_time():
    acoustics = RoomAcoustics(width=10, depth=8, height=3, absorption=0.3)
    sabine = 0.161 * 10 * 8 * 3 / (2 * (10 * 8 + 10 * 3 + 8 * 3) * 0.3)
    reverb = Reverb(acoustics)
    impulse = np.zeros((2 * RATE, 2), np.float32)
    impulse[0] = 1.0
    tail = np.concatenate([reverb.process(block) for block in np.split(impulse, 100)])[:, 0]
    tail[0] -= 1.0  # the dry impulse
    # Schroeder's backward integration; T20 (-5 to -25 dB) times 3 estimates RT60.
    decay = 10 * np.log10(np.cumsum(tail[::-1] ** 2)[::-1] / np.sum(tail**2))
    t5, t25 = np.argmax(decay <= -5) / RATE, np.argmax(decay <= -25) / RATE
    assert 3 * (t25 - t5) == pytest.approx(sabine, rel=0.15)
    dead_room = Reverb(RoomAcoustics(10, 8, 3, absorption=0.9))
    dead = np.concatenate([dead_room.process(block) for block in np.split(impulse, 100)])[:, 0]
    assert np.sum(dead[RATE // 4 :] ** 2) < 0.1 * np.sum(tail[RATE // 4 :] ** 2)
