"""Room SDP: round trips, strict parsing, fuzzing, and ffmpeg joining a room from it."""

from __future__ import annotations

import shutil
import subprocess
import sys
import wave
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocol import mulaw, pose, sdp
from protocol.errors import ProtocolError

REPO = Path(__file__).resolve().parents[2]

names = st.text(st.characters(min_codepoint=32, max_codepoint=0x2FF), min_size=1, max_size=40)
groups = st.tuples(st.integers(0, 255), st.integers(1, 254)).map(lambda p: f"239.255.{p[0]}.{p[1]}")
rooms = st.builds(
    sdp.RoomSession,
    name=names.filter(str.isprintable),
    group=st.one_of(groups, st.just("127.0.0.1")),
    port=st.integers(512, 32765).map(lambda half: half * 2),
    ttl=st.integers(0, 255),
    session_id=st.integers(0, 2**63),
    session_version=st.integers(0, 2**63),
)


def unicast_ttl(room: sdp.RoomSession) -> sdp.RoomSession:
    """A unicast c= line carries no TTL, so it reads back as the default."""
    return room if room.group != "127.0.0.1" else sdp.RoomSession(**{**room.__dict__, "ttl": 1})


@given(rooms)
def test_room_sdp_round_trips(room: sdp.RoomSession) -> None:
    assert sdp.room_from_sdp(sdp.room_sdp(room)) == unicast_ttl(room)


def test_room_layout_follows_the_port_plan() -> None:
    description = sdp.parse(sdp.room_sdp(sdp.RoomSession("Lobby", "239.255.1.2", 5004, ttl=1)))
    assert [(m.kind, m.port, m.formats) for m in description.media] == [
        ("audio", 5004, (0,)),
        ("video", 5006, (96, 26)),
        ("application", 5008, (97,)),
    ]
    assert description.connection == sdp.Connection("239.255.1.2", 1)
    assert sdp.POSE_PAYLOAD_TYPE == pose.PAYLOAD_TYPE


def test_payload_type_matches_the_cuseeme_codec() -> None:
    from protocol import cuseeme

    assert sdp.CUSEEME_PAYLOAD_TYPE == cuseeme.PAYLOAD_TYPE


VALID = sdp.room_sdp(sdp.RoomSession("Lobby", "239.255.1.2", 5004)).decode()


@pytest.mark.parametrize(
    ("change", "where"),
    [
        (lambda t: t.replace("v=0\r\n", ""), "v= line"),
        (lambda t: t.replace("v=0", "v=1"), "sdp.v"),
        (lambda t: t.replace("239.255.1.2/1", "239.255.1.2"), "TTL"),
        (lambda t: t.replace("239.255.1.2/1", "127.0.0.1/1"), "unicast"),
        (lambda t: t.replace("t=0 0\r\n", ""), "t="),
        (lambda t: t.replace("s=Lobby\r\nc=", "c=IN IP4 1.2.3.4\r\ns=Lobby\r\nc="), "order"),
        (lambda t: t.replace("rtpmap:26", "rtpmap:27"), "not on the m= line"),
        (lambda t: t.replace("RTP/AVP 0", "RTP/SAVP 0"), "transport"),
        (lambda t: t.replace("IN IP4 127", "IN IP6 127"), "sdp.o"),
        (lambda t: t + "x=unknown\r\n", "not allowed"),
        (lambda t: t.replace("5006", "6006"), "room layout"),
        (lambda t: t.replace("5004", "5005"), "even"),
        (lambda t: t.replace("CUSM/90000", "H264/90000"), "not ours"),
        (lambda t: t.replace("a=rtpmap:97 CUVR-POSE/1000\r\n", ""), "lacks the rtpmap"),
        (lambda t: t.replace("s=Lobby", "s=\u2028"), "printable"),
        (lambda t: t.replace("a=tool", "\x01=tool"), "type"),
    ],
)
def test_strict_parsing_rejects(change, where: str) -> None:
    with pytest.raises(ProtocolError, match=where):
        sdp.room_from_sdp(change(VALID).encode())


def test_plain_lf_line_endings_are_accepted() -> None:
    assert sdp.room_from_sdp(VALID.replace("\r\n", "\n").encode()).port == 5004


def test_static_payload_types_may_omit_their_rtpmap() -> None:
    without = VALID.replace("a=rtpmap:0 PCMU/8000\r\n", "").replace(
        "a=rtpmap:26 JPEG/90000\r\n", ""
    )
    assert sdp.room_from_sdp(without.encode()).group == "239.255.1.2"


@given(data=st.binary(max_size=400))
def test_random_bytes_raise_only_protocol_error(data: bytes, only_protocol_error) -> None:
    only_protocol_error(sdp.parse, data)
    only_protocol_error(sdp.room_from_sdp, data)


@given(room=rooms, data=st.data())
def test_mutated_sdp_raises_only_protocol_error(room, data, only_protocol_error, mutations) -> None:
    for candidate in mutations(sdp.room_sdp(room), data):
        only_protocol_error(sdp.room_from_sdp, candidate)


# --- ffmpeg as the peer ------------------------------------------------------------------

SENDER = """
import sys, time
import numpy as np
from protocol import multicast, mulaw
from protocol.rtp import RtpPacket
group, port, seconds = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
sock = multicast.open_sender()
n = mulaw.SAMPLES_PER_PACKET
start = time.monotonic()
for seq in range(int(seconds * 50)):
    samples = np.random.default_rng(seq).normal(0, 4000, n).clip(-32768, 32767).astype(np.int16)
    packet = RtpPacket(mulaw.PAYLOAD_TYPE, seq, seq * n, 0x1234, mulaw.encode(samples))
    sock.sendto(packet.encode(), (group, port))
    time.sleep(max(0.0, start + (seq + 1) * 0.02 - time.monotonic()))
"""


def sent_samples(packets: int) -> np.ndarray:
    """What SENDER puts on the wire, decoded: noise seeded by each packet's sequence number."""
    n = mulaw.SAMPLES_PER_PACKET
    sent = [np.random.default_rng(seq).normal(0, 4000, n).clip(-32768, 32767).astype(np.int16)
            for seq in range(packets)]  # fmt: skip
    return mulaw.decode(mulaw.encode(np.concatenate(sent)))


SENDER_S = 30  # longer than ffmpeg's probing and recording on a loaded machine; killed after


@pytest.fixture
def namespace():
    """A network namespace whose loopback routes 239.255/16, so ffmpeg's join lands on lo."""
    if shutil.which("ip") is None or shutil.which("ffmpeg") is None:
        pytest.skip("needs iproute2 and ffmpeg")
    name = f"cuvr-sdp-{id(object()) & 0xFFFFFF:x}"
    if subprocess.run(["ip", "netns", "add", name], capture_output=True).returncode:
        pytest.skip("cannot create a network namespace (needs root)")
    try:
        subprocess.run(["ip", "netns", "exec", name, "ip", "link", "set", "lo", "up"], check=True)
        subprocess.run(
            ["ip", "netns", "exec", name, "ip", "route", "add", "239.255.0.0/16", "dev", "lo"],
            check=True,
        )
        yield name
    finally:
        subprocess.run(["ip", "netns", "del", name], check=True)


@pytest.mark.slow
def test_ffmpeg_receives_room_audio_from_our_sdp(namespace: str, tmp_path: Path) -> None:
    room = sdp.RoomSession("ffmpeg test room", "239.255.42.7", 40004, ttl=1)
    (tmp_path / "room.sdp").write_bytes(sdp.room_sdp(room))
    in_ns = ["ip", "netns", "exec", namespace]
    sender = subprocess.Popen(
        [*in_ns, sys.executable, "-c", SENDER, room.group, str(room.port), str(SENDER_S)],
        cwd=REPO,
    )
    try:
        ffmpeg = subprocess.run(
            [*in_ns, "ffmpeg", "-hide_banner", "-nostdin", "-y", "-protocol_whitelist",
             "file,udp,rtp", "-i", "room.sdp", "-t", "1", "-f", "wav", "out.wav"],
            cwd=tmp_path, capture_output=True, text=True, timeout=30,
        )  # fmt: skip
    finally:
        sender.kill()
        sender.wait()
    assert ffmpeg.returncode == 0, ffmpeg.stderr[-2000:]
    with wave.open(str(tmp_path / "out.wav")) as wav:
        assert (wav.getframerate(), wav.getnchannels()) == (8000, 1)
        samples = np.frombuffer(wav.readframes(wav.getnframes()), "<i2").astype(float)
    assert 8000 <= len(samples) <= 8000 + 160  # -t 1 ends on a whole 20 ms packet
    # ffmpeg starts on whichever packet it hears first; from there it must decode every sample
    # exactly as sent (no packet is lost on loopback, and G.711 decoding is a fixed table).
    n = mulaw.SAMPLES_PER_PACKET
    sent = sent_samples(SENDER_S * 50)
    first = next(
        k for k in range(SENDER_S * 50) if np.array_equal(sent[k * n : (k + 1) * n], samples[:n])
    )
    np.testing.assert_array_equal(samples, sent[first * n : first * n + len(samples)])
