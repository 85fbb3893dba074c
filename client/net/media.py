"""Per-channel RTP send and receive over the multicast helpers.

A room channel is a group and a base port: audio RTP on base, video on base + 2, pose and chat
on base + 4, RTCP one above each. Every room of a world may share the base port and differ by
group, so one socket per port receives several groups; IP_PKTINFO tells which group each
datagram was sent to, which is how a datagram is attributed to a room.
"""

from __future__ import annotations

import socket
from dataclasses import dataclass

from protocol.multicast import LOOPBACK, MembershipPool, open_sender
from worlds.model import Channel

IP_PKTINFO = getattr(socket, "IP_PKTINFO", 8)  # Python 3.11 lacks the constant
AUDIO, VIDEO, POSE = 0, 2, 4  # RTP port offsets; RTCP is one above each
PORT_OFFSETS = (0, 1, 2, 3, 4, 5)
MAX_DATAGRAM = 65536
_PKTINFO_BYTES = 12  # ifindex (4), spec_dst (4), addr (4): the header's destination


@dataclass(frozen=True)
class Datagram:
    data: bytes
    group: str  # the multicast group it was sent to
    offset: int  # port offset within the channel: 0..5
    sender: tuple[str, int]


def _destination(ancillary: list) -> str:
    for level, kind, data in ancillary:
        if level == socket.IPPROTO_IP and kind == IP_PKTINFO and len(data) >= _PKTINFO_BYTES:
            return socket.inet_ntoa(data[8:12])
    return ""


class MediaNet:
    """The client's memberships and its one sending socket."""

    def __init__(self, interface: str = LOOPBACK, ttl: int = 1) -> None:
        self.interface = interface
        self._pool = MembershipPool(interface)
        self._sender = open_sender(interface, ttl)
        self._joined: set[Channel] = set()
        self._port_base: dict[int, int] = {}  # receiving port -> channel base port
        self.sent_packets = 0
        self.sent_bytes = 0
        self.received_packets = 0
        self.received_bytes = 0

    @property
    def joined(self) -> frozenset[Channel]:
        return frozenset(self._joined)

    def set_channels(self, wanted: frozenset[Channel]) -> None:
        """Join the channels not yet joined and leave the others."""
        joined, left = set(wanted - self._joined), set(self._joined - wanted)
        for channel in left:
            for offset in PORT_OFFSETS:
                self._pool.leave(channel.group, channel.port + offset)
        for channel in joined:
            for offset in PORT_OFFSETS:
                sock = self._pool.join(channel.group, channel.port + offset)
                sock.setsockopt(socket.IPPROTO_IP, IP_PKTINFO, 1)
                self._port_base[channel.port + offset] = channel.port
        self._joined = set(wanted)

    def receive(self, limit: int = 4096) -> list[Datagram]:
        """Every datagram waiting on any socket (up to `limit`), without blocking."""
        out: list[Datagram] = []
        for sock in self._pool.sockets():
            port = sock.getsockname()[1]
            offset = port - self._port_base.get(port, port)
            while len(out) < limit:
                try:
                    data, ancillary, _, sender = sock.recvmsg(MAX_DATAGRAM, 64)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break  # e.g. ICMP-induced errors on a UDP socket: skip this round
                out.append(Datagram(data, _destination(ancillary), offset, sender))
                self.received_bytes += len(data)
        self.received_packets += len(out)
        return out

    def send(self, channel: Channel, offset: int, data: bytes) -> None:
        try:
            self._sender.sendto(data, (channel.group, channel.port + offset))
        except (BlockingIOError, InterruptedError):
            return  # the send buffer is full: media is loss-tolerant, drop this one
        self.sent_packets += 1
        self.sent_bytes += len(data)

    def close(self) -> None:
        self._pool.close()
        self._sender.close()
