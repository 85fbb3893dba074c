"""Small programs the system trials run inside a lab host (`python agents.py COMMAND ...`).

Each prints one JSON document on stdout (or JSON lines to a file, flushed as it goes, so a
kill leaves what was done on disk):

    watch SECONDS PORT...             what this host's sockets receive, per group (until
                                      SIGTERM, if that comes first)
    healthy URL                       wait until a scene server answers /healthz
    edit-burst URL WORLD TOKEN N OUT  post N edits one after another, retrying while the server
                                      is down; each acknowledgement is a line of OUT
    journal URL WORLD                 the server's version and its journal, decoded
    digest URL WORLD                  version and world_digest of the world the server serves
    hostile ...                       see `hostile` below
"""

from __future__ import annotations

import argparse
import json
import os
import random
import select
import signal
import socket
import struct
import sys
import time
import urllib.error
import urllib.request

from client.net.assembly import assemble_partial
from client.session import world_digest
from protocol import pose, rtp, scene
from protocol.edit_batch import encode_batch

IP_PKTINFO = 8
SO_TIMESTAMPNS = 35  # Linux: each datagram's arrival time (CLOCK_REALTIME) as ancillary data
WATCH_PORT_SPAN = 6  # audio, video, pose and their RTCP
RATE_LIMITED_S = 0.05  # the server refills its request bucket at 200 a second


def _get(url: str, timeout: float = 5.0) -> bytes:
    """The body at `url`, waiting out the server's per-address rate limit (429): a big world
    has more chunks than the request burst."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            with urllib.request.urlopen(url, timeout=timeout) as reply:
                return reply.read()
        except urllib.error.HTTPError as error:
            if error.code != 429 or time.monotonic() > deadline:
                raise
            time.sleep(RATE_LIMITED_S)


def watch(seconds: float, ports: list[int]) -> dict:
    """Sockets bound to the room ports that join nothing and leave IP_MULTICAST_ALL at its
    default (1): they receive whatever group this *host* is a member of, which is the host's
    membership as the network sees it. Each datagram is timed by the kernel as it arrived, on
    the monotonic clock, however late a loaded machine lets this loop read it."""
    stopped: list[int] = []
    signal.signal(signal.SIGTERM, lambda signum, _: stopped.append(signum))
    socks = []
    for port in ports:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        sock.setsockopt(socket.IPPROTO_IP, IP_PKTINFO, 1)
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        sock.bind(("0.0.0.0", port))
        sock.setblocking(False)
        socks.append(sock)
    print(json.dumps({"ready": True}), flush=True)
    heard: dict[str, list[float]] = {}
    senders: dict[str, set[str]] = {}
    end = time.monotonic() + seconds
    while not stopped and (left := end - time.monotonic()) > 0:
        for sock in select.select(socks, [], [], min(left, 0.1))[0]:
            while True:
                try:
                    _, ancillary, _, sender = sock.recvmsg(65536, 128)
                except BlockingIOError:
                    break
                data = {kind: d for _, kind, d in ancillary}
                group = socket.inet_ntoa(data[IP_PKTINFO][8:12])
                seconds, nanoseconds = struct.unpack("qq", data[SO_TIMESTAMPNS])
                arrived = seconds + nanoseconds / 1e9 - (time.time() - time.monotonic())
                heard.setdefault(group, []).append(round(arrived, 3))
                senders.setdefault(group, set()).add(sender[0])
    return {"heard": heard, "senders": {g: sorted(s) for g, s in senders.items()}}


def healthy(url: str, timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            _get(f"{url}/healthz", 1.0)
            return {"healthy": True, "at": time.monotonic()}
        except OSError:
            time.sleep(0.1)
    return {"healthy": False}


def edit_burst(url: str, world: str, token: str, count: int, out_path: str) -> dict:
    """Raise room 0's ceiling by a centimetre per edit; an edit is acknowledged when the server
    answers 200 with its sequence number. While the server is down, keep retrying the same
    edit (an unacknowledged edit may or may not have been journaled: the trial allows both)."""
    acked, refused = 0, 0
    with open(out_path, "a") as out:
        for i in range(count):
            ceiling = 3.0 + 0.01 * (i + 1)
            body = encode_batch([scene.SetHeights(0, 0.0, ceiling)])
            while True:
                request = urllib.request.Request(
                    f"{url}/worlds/{world}/edits", data=body, method="POST",
                    headers={"Authorization": f"Bearer {token}"},
                )  # fmt: skip
                try:
                    with urllib.request.urlopen(request, timeout=5) as reply:
                        seq = json.load(reply)["seq"]
                    break
                except urllib.error.HTTPError as error:
                    refused += 1
                    if error.code < 500:
                        raise
                except OSError:
                    refused += 1
                time.sleep(0.05)
            out.write(json.dumps({"seq": seq, "ceiling": ceiling, "time": time.monotonic()}))
            out.write("\n")
            out.flush()
            acked += 1
    return {"acked": acked, "retries": refused}


def journal(url: str, world: str) -> dict:
    manifest = scene.decode_manifest(_get(f"{url}/worlds/{world}"))
    body = json.loads(_get(f"{url}/worlds/{world}/updates?since=0"))
    key = scene.public_key_from_hex(manifest.server_key)
    entries = []
    for hex_update in body["updates"]:
        update = scene.decode_update(bytes.fromhex(hex_update), key)
        ceilings = [op.ceiling for op in update.ops if isinstance(op, scene.SetHeights)]
        entries.append({"seq": update.seq, "ceilings": ceilings})
    return {"version": manifest.version, "entries": entries}


def digest(url: str, world: str) -> dict:
    """The served world fetched whole over HTTP, digested the way clients digest theirs."""
    manifest = scene.decode_manifest(_get(f"{url}/worlds/{world}"))
    chunks = {c.id: _get(f"{url}/chunks/{c.id}") for c in manifest.chunks
              if c.kind != scene.ChunkKind.TEXTURE_MIP}  # fmt: skip
    assembled = assemble_partial(manifest, chunks)
    return {"version": manifest.version, "digest": world_digest(assembled.world)}


# -- the hostile host ---------------------------------------------------------------------------


def _forged_update(world: str, seq: int) -> bytes:
    """A well-formed update signed with a key of our own, not the server's."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    update = scene.SceneUpdate(world, seq, seq, (scene.SetHeights(0, 0.0, 9.5),))
    return scene.encode_update(update, Ed25519PrivateKey.generate())


def _claimed_pose(ssrc: int, sequence: int) -> bytes:
    """A pose packet in someone else's name, putting them far off in the corner."""
    claimed = pose.Pose((0.5, 0.5, 1.6), (1.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0, 0, 0)
    stamp = sequence * 100 & 0xFFFFFFFF
    packet = rtp.RtpPacket(pose.PAYLOAD_TYPE, sequence & 0xFFFF, stamp, ssrc, claimed.encode())
    return packet.encode()


def hostile(args: argparse.Namespace) -> dict:
    """Everything at once, paced to `rate` datagrams a second for `seconds`: forged updates
    to the update group, random and oversized datagrams to every room port of every group,
    and pose packets claiming the SSRCs given."""
    manifest = scene.decode_manifest(_get(f"{args.url}/worlds/{args.world}"))
    rooms = sorted({(r.channel.group, r.channel.port) for r in manifest.rooms})
    update_target = (manifest.update_group.group, manifest.update_group.port)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(args.interface))
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, struct.pack("B", 1))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
    rng = random.Random(args.seed)
    sent = {"forged_updates": 0, "random": 0, "oversized": 0, "claimed_poses": 0, "errors": 0}
    forged = [scene.fragment_update(_forged_update(args.world, manifest.version + 1 + i),
                                    manifest.version + 1 + i) for i in range(4)]  # fmt: skip
    assert all(len(f) == 1 for f in forged), "a one-op update fits one datagram"
    start = time.monotonic()
    count = 0
    while (now := time.monotonic()) - start < args.seconds:
        due = int((now - start) * args.rate)
        while count < due:
            count += 1
            kind, datagram, target = _hostile_datagram(count, rng, rooms, update_target,
                                                       forged, args.ssrc)  # fmt: skip
            try:
                sock.sendto(datagram, target)
                sent[kind] += 1
            except OSError:
                sent["errors"] += 1
        time.sleep(0.001)
    return {"sent": sent, "seconds": round(time.monotonic() - start, 3)}


def _hostile_datagram(count, rng, rooms, update_target, forged, ssrcs):
    group, port = rooms[count % len(rooms)]
    offset = rng.randrange(WATCH_PORT_SPAN)
    if count % 50 == 0:
        fragments = forged[count // 50 % len(forged)]
        return "forged_updates", fragments[0], update_target
    if count % 10 == 0 and ssrcs:
        group, port = rooms[count // 10 % len(rooms)]
        ssrc = ssrcs[count // (10 * len(rooms)) % len(ssrcs)]
        return "claimed_poses", _claimed_pose(ssrc, count // 10), (group, port + 4)
    if count % 25 == 1:
        return "oversized", os.urandom(rng.randrange(9000, 65000)), (group, port + offset)
    return "random", os.urandom(rng.randrange(1, 1400)), (group, port + offset)


def main() -> None:
    parser = argparse.ArgumentParser()
    commands = parser.add_subparsers(dest="command", required=True)
    w = commands.add_parser("watch")
    w.add_argument("seconds", type=float)
    w.add_argument("ports", type=int, nargs="+")
    commands.add_parser("healthy").add_argument("url")
    e = commands.add_parser("edit-burst")
    for name in ("url", "world", "token"):
        e.add_argument(name)
    e.add_argument("count", type=int)
    e.add_argument("out")
    for name in ("journal", "digest"):
        c = commands.add_parser(name)
        c.add_argument("url")
        c.add_argument("world")
    h = commands.add_parser("hostile")
    h.add_argument("url")
    h.add_argument("world")
    h.add_argument("interface")
    h.add_argument("--seconds", type=float, default=5.0)
    h.add_argument("--rate", type=float, default=10_000)
    h.add_argument("--seed", type=int, default=1)
    h.add_argument("--ssrc", type=int, action="append", default=[])
    args = parser.parse_args()
    match args.command:
        case "watch":
            result = watch(args.seconds, args.ports)
        case "healthy":
            result = healthy(args.url)
        case "edit-burst":
            result = edit_burst(args.url, args.world, args.token, args.count, args.out)
        case "journal":
            result = journal(args.url, args.world)
        case "digest":
            result = digest(args.url, args.world)
        case _:
            result = hostile(args)
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    sys.exit(main())
