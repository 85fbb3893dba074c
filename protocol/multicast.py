"""UDP multicast sockets: the only socket code in `protocol`.

Linux facts these helpers encode (see DESIGN.md):
- a socket bound to 0.0.0.0:port receives every group *anyone* on the host joined on that
  port unless IP_MULTICAST_ALL is 0, so we always clear it;
- one socket holds at most `net.ipv4.igmp_max_memberships` (20) groups, so `MembershipPool`
  spreads memberships over several sockets sharing the port (SO_REUSEADDR/SO_REUSEPORT);
- join and send on the same explicit interface, loopback with TTL 1 by default, so media
  never leaves the machine unless configured to.
"""

from __future__ import annotations

import ipaddress
import socket
import struct
from dataclasses import dataclass, field

IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)  # Python 3.11 lacks the constant
RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024
MEMBERSHIPS_PER_SOCKET = 20
LOOPBACK = "127.0.0.1"


def _membership(group: str, interface: str) -> bytes:
    address = ipaddress.IPv4Address(group)
    if not address.is_multicast:
        raise ValueError(f"{group} is not an IPv4 multicast group (224.0.0.0/4)")
    return socket.inet_aton(group) + socket.inet_aton(interface)


def open_receiver(port: int, interface: str = LOOPBACK) -> socket.socket:
    """A non-blocking UDP socket on 0.0.0.0:port that will receive only the groups it joins."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        sock.setsockopt(socket.IPPROTO_IP, IP_MULTICAST_ALL, 0)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(interface))
        sock.bind(("0.0.0.0", port))
        sock.setblocking(False)
    except OSError:
        sock.close()
        raise
    return sock


def join(sock: socket.socket, group: str, interface: str = LOOPBACK) -> None:
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, _membership(group, interface))


def leave(sock: socket.socket, group: str, interface: str = LOOPBACK) -> None:
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_DROP_MEMBERSHIP, _membership(group, interface))


def open_sender(interface: str = LOOPBACK, ttl: int = 1, loop: bool = True) -> socket.socket:
    """A non-blocking UDP socket that sends multicast out of `interface` only."""
    if not 0 <= ttl <= 255:
        raise ValueError(f"multicast TTL {ttl} is outside 0..255")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    try:
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(interface))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, struct.pack("B", ttl))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, struct.pack("B", int(loop)))
        sock.bind((interface, 0))
        sock.setblocking(False)
    except OSError:
        sock.close()
        raise
    return sock


@dataclass
class _PooledSocket:
    sock: socket.socket
    groups: set[str] = field(default_factory=set)


class MembershipPool:
    """Group memberships on one interface, spread over as many sockets per port as needed.

    `join` returns the socket that will receive the group; read every socket in `sockets()`.
    """

    def __init__(self, interface: str = LOOPBACK, per_socket: int = MEMBERSHIPS_PER_SOCKET):
        self.interface = interface
        self.per_socket = per_socket
        self._ports: dict[int, list[_PooledSocket]] = {}

    def join(self, group: str, port: int) -> socket.socket:
        pooled = self._ports.setdefault(port, [])
        for entry in pooled:
            if group in entry.groups:
                return entry.sock
        entry = next((e for e in pooled if len(e.groups) < self.per_socket), None)
        if entry is None:
            entry = _PooledSocket(open_receiver(port, self.interface))
            pooled.append(entry)
        join(entry.sock, group, self.interface)
        entry.groups.add(group)
        return entry.sock

    def leave(self, group: str, port: int) -> None:
        """Drop the membership; a socket left with no groups is closed."""
        pooled = self._ports.get(port, [])
        for entry in pooled:
            if group in entry.groups:
                leave(entry.sock, group, self.interface)
                entry.groups.discard(group)
                if not entry.groups:
                    entry.sock.close()
                    pooled.remove(entry)
                return
        raise KeyError(f"not a member of {group} on port {port}")

    def memberships(self) -> set[tuple[str, int]]:
        return {(g, port) for port, pooled in self._ports.items() for e in pooled for g in e.groups}

    def sockets(self) -> list[socket.socket]:
        return [entry.sock for pooled in self._ports.values() for entry in pooled]

    def close(self) -> None:
        for group, port in sorted(self.memberships()):
            self.leave(group, port)

    def __enter__(self) -> MembershipPool:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()
