"""Mutation-fuzz campaign over every protocol decoder: only ProtocolError may escape.

Seeds are valid datagrams from our own encoders; each round mutates one (byte changes, bit
flips, truncation, extension, slice insert/delete, splices, pure noise) and feeds it to its
decoder. Reports escapes per decoder (the target is 0) and datagrams/s, one summary line last.

    .venv/bin/python benchmarks/fuzz_protocol.py --count 1000000
"""

from __future__ import annotations

import argparse
import importlib.util
import random
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from protocol import cuseeme, jpeg, mulaw, pose, rtp
from protocol.errors import ProtocolError

INTERESTING = (0x00, 0x01, 0x7F, 0x80, 0xFE, 0xFF)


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
    """A JPEG receiver fed whole datagrams: RTP parse, then reassembly across calls."""
    depacketizer = jpeg.JpegDepacketizer()
    return lambda datagram: depacketizer.push(rtp.decode_rtp(datagram))


def our_targets() -> list[Target]:
    jpeg_packets = rtp.packetize_frame(jpeg_seeds(), jpeg.PAYLOAD_TYPE, 3, 0, 9000)
    return [
        Target("rtp", rtp.decode_rtp, rtp_seeds()),
        Target("rtcp", rtp.decode_rtcp, rtcp_seeds()),
        Target("cuseeme", cuseeme.decode_payload, cuseeme_seeds()),
        Target("jpeg.fragment", jpeg.decode_fragment, jpeg_seeds()),
        Target("jpeg.stream", jpeg_stream_decoder(), [p.encode() for p in jpeg_packets]),
        Target("pose", pose.decode_pose, pose_seeds()),
        Target("mulaw", mulaw.decode, [bytes(range(256))]),
    ]


def other_targets() -> list[Target]:
    """Decoders of the rest of protocol/ (chat, scene, SDP, SAP), when their modules exist."""
    targets = []
    if importlib.util.find_spec("protocol.chat"):
        from protocol import chat

        datagrams = [chat.Data(1, 1, 5, "hello, room"), chat.Request(2, 1, 5),
                     chat.Session(1, ((1, 5), (9, 70000)))]  # fmt: skip
        seeds = [chat.encode_datagram(d) for d in datagrams]
        targets.append(Target("chat", chat.decode_datagram, seeds))
    if importlib.util.find_spec("protocol.scene"):
        from protocol import scene

        fragments = scene.fragment_update(bytes(range(256)) * 8, seq=42)
        targets.append(Target("scene.fragment", scene.decode_fragment, fragments))
        frames = [scene.encode_binary_frame(scene.UpdateFrame(b"signed update"))]
        targets.append(Target("scene.server_frame", scene.decode_server_frame, frames))
    if importlib.util.find_spec("protocol.sdp") and importlib.util.find_spec("protocol.sap"):
        from protocol import sap, sdp

        description = sdp.room_sdp(sdp.RoomSession("Lobby", "239.255.0.1", 50000))
        targets.append(Target("sdp", sdp.parse, [description]))
        packets = [sap.announcement(description, "127.0.0.1"),
                   sap.deletion(description, "127.0.0.1")]  # fmt: skip
        targets.append(Target("sap", sap.decode, [sap.encode(p) for p in packets]))
    return targets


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
    targets = our_targets() + other_targets()
    for target in targets:  # seeds must be valid, or the campaign tests nothing
        for seed in target.seeds:
            target.decode(seed)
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
        f"{escapes} escapes, {arguments.count / seconds:,.0f} datagrams/s"
    )
    sys.exit(1 if escapes else 0)


if __name__ == "__main__":
    main()
