"""Mutation-fuzz campaign over every protocol decoder: only ProtocolError may escape.

Seeds are valid datagrams from our own encoders; each round mutates one (byte changes, bit
flips, truncation, extension, slice insert/delete, splices, pure noise) and feeds it to its
decoder. Decoders: RTP, RTCP (SR/RR/SDES/BYE), CU-SeeMe (payload and receiver canvas),
RFC 2435 JPEG (fragments, and a stream through reassembly and OpenCV), pose, µ-law, chat
(datagrams and a member's SRM state machine), scene manifest, signed update (as sent, and
re-signed after mutation so the parser is reached), update fragments and their reassembly,
WebSocket client and server frames, the edit batch, SDP, room SDP and SAP. Reports escapes
per decoder (the target is 0), datagrams/s and the peak resident memory (hostile input must
not grow state without bound), one summary line last.

    .venv/bin/python benchmarks/fuzz_protocol.py --count 1000000
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import os
import random
import resource
import sys
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from protocol import chat, cuseeme, edit_batch, jpeg, mulaw, pose, rtp, sap, scene, sdp
from protocol.errors import ProtocolError

INTERESTING = (0x00, 0x01, 0x7F, 0x80, 0xFE, 0xFF)
# A fixed test key, so runs repeat; it signs nothing outside this campaign.
SERVER_KEY = Ed25519PrivateKey.from_private_bytes(bytes(range(32)))


@dataclass
class Target:
    name: str
    decode: Callable[[bytes], object]
    seeds: list[bytes]
    runs: int = 0
    rejected: int = 0
    escapes: list[tuple[bytes, str]] = field(default_factory=list)


def mutate(rng: random.Random, seeds: list[bytes]) -> bytes:
    data = bytearray(rng.choice(seeds))
    for _ in range(rng.choice((1, 1, 1, 2, 3))):
        operator = rng.randrange(9)
        position = rng.randrange(len(data) + 1)
        if operator == 0 and data:  # random byte values
            for _ in range(rng.randint(1, 4)):
                data[rng.randrange(len(data))] = rng.randrange(256)
        elif operator == 1 and data:  # bit flip
            data[position % len(data)] ^= 1 << rng.randrange(8)
        elif operator == 2 and data:  # boundary values
            data[position % len(data)] = rng.choice(INTERESTING)
        elif operator == 3:  # truncate
            del data[position:]
        elif operator == 4:  # extend with noise
            data += rng.randbytes(rng.randint(1, 64))
        elif operator == 5:  # delete a slice
            del data[position : position + rng.randint(1, 16)]
        elif operator == 6:  # insert noise
            data[position:position] = rng.randbytes(rng.randint(1, 16))
        elif operator == 7:  # splice with another seed
            other = rng.choice(seeds)
            data = data[:position] + other[rng.randrange(len(other) + 1) :]
        else:  # pure noise
            data = bytearray(rng.randbytes(rng.randint(0, 128)))
    return bytes(data)


def rtp_seeds() -> list[bytes]:
    packets = [
        rtp.RtpPacket(0, 1, 160, 0x1234, b"\xff" * 160),
        rtp.RtpPacket(96, 65535, 2**32 - 1, 7, bytes(range(40)), marker=True, csrcs=(1, 2, 3)),
        rtp.RtpPacket(97, 9, 10, 11, b"pose", extension=rtp.RtpExtension(0xBEDE, b"abcd"),
                      padding=4),
    ]  # fmt: skip
    return [p.encode() for p in packets]


def rtcp_seeds() -> list[bytes]:
    block = rtp.ReportBlock(5, 12, -3, 70000, 40, 0x12345678, 0x8000)
    sr = rtp.SenderReport(1, 0x83AA7E80_00000000, 1600, 10, 1600, (block, block))
    sdes = rtp.sdes_cname(1, "alice@127.0.0.1", "Alice")
    bye = rtp.Goodbye((1, 2), b"leaving")
    return [
        rtp.encode_rtcp([sr, sdes]),
        rtp.encode_rtcp([rtp.ReceiverReport(2, (block,)), sdes, bye]),
        rtp.encode_rtcp([rtp.ReceiverReport(3)]),
    ]


def cuseeme_seeds() -> list[bytes]:
    rng = np.random.default_rng(1)
    y, x = np.mgrid[0:240, 0:320]
    smooth = ((x // 9 + y // 13) % 16).astype(np.uint8)
    noisy = rng.integers(0, 16, (120, 160), dtype=np.uint8)
    return [
        cuseeme.encode_squares(smooth[:120, :160], np.arange(0, 300, 23)),
        cuseeme.encode_squares(smooth, np.arange(1100, 1200, 17)),
        cuseeme.encode_squares(noisy, np.arange(5, 300, 41)),
    ]


def jpeg_seeds() -> list[bytes]:
    y, x = np.mgrid[0:48, 0:64]
    image = np.dstack([x * 4, y * 5, (x ^ y) * 3]).astype(np.uint8)
    restart = [cv2.IMWRITE_JPEG_QUALITY, 60, cv2.IMWRITE_JPEG_RST_INTERVAL, 2]
    plain = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 50])[1].tobytes()
    with_restart = cv2.imencode(".jpg", image, restart)[1].tobytes()
    return jpeg.packetize_jpeg(plain, 300, q=50) + jpeg.packetize_jpeg(with_restart, 300)


def pose_seeds() -> list[bytes]:
    return [
        pose.Pose((1.0, -2.5, 0.5), (0.0, 0.0, 1.0), (0.25, 0.0, -1.0), 7, 2, 5).encode(),
        pose.Pose((0.0, 0.0, 0.0), (-1.0, 0.0, 0.0), flags=pose.FLAG_LURKER).encode(),
    ]


def jpeg_stream_decoder() -> Callable[[bytes], object]:
    """A JPEG receiver fed whole datagrams: RTP parse, reassembly across calls, OpenCV decode."""
    depacketizer = jpeg.JpegDepacketizer()

    def receive(datagram: bytes) -> object:
        whole = depacketizer.push(rtp.decode_rtp(datagram))
        return None if whole is None else jpeg.decode_pixels(whole)

    return receive


def media_targets() -> list[Target]:
    jpeg_packets = rtp.packetize_frame(jpeg_seeds(), jpeg.PAYLOAD_TYPE, 3, 0, 9000)
    return [
        Target("rtp", rtp.decode_rtp, rtp_seeds()),
        Target("rtcp", rtp.decode_rtcp, rtcp_seeds()),
        Target("cuseeme", cuseeme.decode_payload, cuseeme_seeds()),
        Target("cuseeme.canvas", cuseeme.CuSeeMeCanvas().apply, cuseeme_seeds()),
        Target("jpeg.fragment", jpeg.decode_fragment, jpeg_seeds()),
        Target("jpeg.stream", jpeg_stream_decoder(), [p.encode() for p in jpeg_packets]),
        Target("pose", pose.decode_pose, pose_seeds()),
        Target("mulaw", mulaw.decode, [bytes(range(256))]),
    ]


def chat_targets() -> list[Target]:
    datagrams = [chat.Data(1, 1, 5, "hello, room"), chat.Data(2, 1, 6, "été", repair=True),
                 chat.Request(2, 1, 5), chat.Session(1, ((1, 5), (9, 70000)))]  # fmt: skip
    seeds = [chat.encode_datagram(d) for d in datagrams]
    session = chat.ChatSession(99, random.Random(0))
    clock = itertools.count()

    def receive(datagram: bytes) -> object:
        """A member's state machine: hostile sequence numbers must not grow it unboundedly."""
        now = next(clock) * 0.01
        events = session.receive(datagram, now)
        session.poll(now)
        return events

    return [
        Target("chat", chat.decode_datagram, seeds),
        Target("chat.session", receive, seeds),
    ]


def edit_ops() -> tuple[scene.Op, ...]:
    """One of every edit operation."""
    return (
        scene.AddWall(0, 0.0, 0.0, 4.0, 0.0, -1, 3, "brick"), scene.MoveWall(2, 1, 2, 3, 4.5),
        scene.DeleteWall(7), scene.SetWallTextures(1, 1, "a", "b", "c"),
        scene.SetFlatTextures(0, "floor", "sky"), scene.AddRoom("new", 0, 3, "f", "c", 0.8),
        scene.RemoveRoom(1), scene.SetHeights(0, -0.5, 4), scene.AddExhibit(1, 2, 0, 0, 1, 1, "p"),
        scene.MoveExhibit(0, 1, 1, 0, 1.5), scene.RemoveExhibit(0),
        scene.SetChannel(0, "239.255.9.9", 6000),
    )  # fmt: skip


def scene_seeds() -> tuple[list[bytes], list[bytes]]:
    """(manifests, update bodies) covering every room field, a texture table and every edit
    operation."""
    data, mip = b"room bytes", b"texels"
    ref = scene.ChunkRef(scene.chunk_id(data), len(data), scene.ChunkKind.ROOM, "hall", 2)
    level = scene.ChunkRef(scene.chunk_id(mip), len(mip), scene.ChunkKind.TEXTURE_MIP, "brick", 3)
    rooms = (
        scene.RoomEntry("hall", (0, 0, 4, 4), (1,), scene.ChannelRef("239.255.0.2", 5004),
                        (0,), (0,)),
        scene.RoomEntry("café", (4, 0, 8.5, 4), (0,), scene.ChannelRef("239.255.0.4", 5010), ()),
    )  # fmt: skip
    manifest = scene.Manifest(
        "demo", 3, rooms, (scene.SpawnPoint(1, 1, 0, 0.5, 0),), (ref, level),
        scene.public_key_hex(SERVER_KEY.public_key()), scene.ChannelRef("239.255.0.1", 5000),
        (scene.FederationLink(7, 1, "https://far.example/worlds/lobby#hall"),),
        (scene.TextureEntry("brick", (1,)),),
    )  # fmt: skip
    updates = [scene.SceneUpdate("demo", 4, 4, edit_ops()), scene.SceneUpdate("demo", 5, 5, ())]
    manifests = [scene.encode_manifest(manifest), scene.encode_manifest(
        scene.Manifest("empty", 0, rooms[1:], (), (), manifest.server_key, manifest.update_group)
    )]  # fmt: skip
    return manifests, [scene.canonical_update_bytes(u) for u in updates]


def update_stream_decoder() -> Callable[[bytes], object]:
    """The update group's receiver: fragment reassembly across calls, then verify and parse."""
    reassembler = scene.UpdateReassembler()

    def receive(datagram: bytes) -> object:
        signed = reassembler.add(datagram)
        return None if signed is None else scene.decode_update(signed, SERVER_KEY.public_key())

    return receive


def text_decoder(decode: Callable[[str], object]) -> Callable[[bytes], object]:
    """A WebSocket text frame: the transport hands over str, so bytes are decoded first."""
    return lambda data: decode(data.decode("utf-8", "replace"))


def scene_targets() -> list[Target]:
    manifests, bodies = scene_seeds()
    public = SERVER_KEY.public_key()
    signed = [body + SERVER_KEY.sign(body) for body in bodies]
    big = scene.encode_update(
        scene.SceneUpdate("demo", 9, 9, (scene.AddRoom("x" * 200, 0, 3, "f", "c", 1),) * 40),
        SERVER_KEY,
    )
    fragments = [f for i, s in enumerate([*signed, big]) for f in scene.fragment_update(s, i)]
    client = [scene.Hello("demo", (scene.chunk_id(b"x"),)), scene.PoseUpdate(1, 2, 0, 0.5, 1.2, 0)]
    server_text = [scene.Progress(1, 2, 10, 20), scene.Done(3), scene.Error("no such world")]
    payload = b"chunk bytes"
    ref = scene.ChunkRef(scene.chunk_id(payload), len(payload), scene.ChunkKind.EXHIBIT, "poster")
    server_binary = [scene.Chunk(ref, payload), scene.UpdateFrame(signed[0])]
    return [
        Target("scene.manifest", scene.decode_manifest, manifests),
        Target("scene.update", lambda data: scene.decode_update(data, public), signed),
        # Re-signing each mutated body gets past the signature, so the parser itself is fuzzed.
        Target("scene.update.body",
               lambda body: scene.decode_update(body + SERVER_KEY.sign(body), public), bodies),
        Target("scene.fragment", scene.decode_fragment, fragments),
        Target("scene.update.stream", update_stream_decoder(), fragments),
        Target("scene.client_frame", text_decoder(scene.decode_client_frame),
               [scene.encode_text_frame(m).encode() for m in client]),
        Target("scene.server_text", text_decoder(scene.decode_server_frame),
               [scene.encode_text_frame(m).encode() for m in server_text]),
        Target("scene.server_binary", scene.decode_server_frame,
               [scene.encode_binary_frame(m) for m in server_binary]),
        Target("edits", edit_batch.decode_batch,
               [edit_batch.encode_batch(edit_ops()), edit_batch.encode_batch(edit_ops()[:1])]),
    ]  # fmt: skip


def session_targets() -> list[Target]:
    rooms = [sdp.RoomSession("Lobby", "239.255.0.1", 50000),
             sdp.RoomSession("Café 2", "239.255.3.4", 40010, ttl=0, session_version=7)]  # fmt: skip
    descriptions = [sdp.room_sdp(room) for room in rooms]
    packets = [sap.announcement(d, "127.0.0.1") for d in descriptions]
    packets.append(sap.deletion(descriptions[0], "127.0.0.1"))
    return [
        Target("sdp", sdp.parse, descriptions),
        Target("sdp.room", sdp.room_from_sdp, descriptions),
        Target("sap", sap.decode, [sap.encode(p) for p in packets]),
    ]


def all_targets() -> list[Target]:
    return media_targets() + chat_targets() + scene_targets() + session_targets()


@contextlib.contextmanager
def quiet_stderr() -> Iterator[None]:
    """libjpeg (inside OpenCV) prints a warning per corrupt JPEG straight to fd 2."""
    saved = os.dup(2)
    with open(os.devnull, "wb") as null:
        os.dup2(null.fileno(), 2)
    try:
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def run(targets: list[Target], count: int, seed: int) -> float:
    rng = random.Random(seed)
    start = time.perf_counter()
    for i in range(count):
        target = targets[i % len(targets)]
        datagram = mutate(rng, target.seeds)
        target.runs += 1
        try:
            target.decode(datagram)
        except ProtocolError:
            target.rejected += 1
        except Exception:  # an escape is exactly what the campaign looks for
            target.escapes.append((datagram, traceback.format_exc(limit=3)))
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=1_000_000, help="datagrams in all")
    parser.add_argument("--seed", type=int, default=1996)
    arguments = parser.parse_args()
    targets = all_targets()
    for target in targets:  # seeds must be valid, or the campaign tests nothing
        for seed in target.seeds:
            target.decode(seed)
    with quiet_stderr():
        seconds = run(targets, arguments.count, arguments.seed)
    print(f"{'decoder':<20}{'datagrams':>12}{'rejected':>10}{'escapes':>9}")
    for target in targets:
        rejected = target.rejected / max(target.runs, 1)
        print(f"{target.name:<20}{target.runs:>12,}{rejected:>10.1%}{len(target.escapes):>9}")
        for datagram, trace in target.escapes[:3]:
            print(f"  escape on {datagram.hex()}\n{trace}")
    escapes = sum(len(t.escapes) for t in targets)
    print(
        f"fuzz_protocol: {arguments.count:,} mutated datagrams over {len(targets)} decoders, "
        f"{escapes} escapes, {arguments.count / seconds:,.0f} datagrams/s, "
        f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB"
    )
    sys.exit(1 if escapes else 0)


if __name__ == "__main__":
    main()
