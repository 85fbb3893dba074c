"""Multicast helpers on real loopback sockets."""

from __future__ import annotations

import random
import select
import socket

import pytest

from protocol import multicast


def free_port() -> int:
    """An even UDP port nobody here is using right now."""
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind(("0.0.0.0", 0))
            port = probe.getsockname()[1]
        if port % 2 == 0:
            return port


def groups(count: int) -> list[str]:
    base = random.randrange(100, 250)
    return [f"239.255.{base}.{host}" for host in range(1, count + 1)]


def drain(socks: list[socket.socket], timeout: float = 0.2) -> list[tuple[socket.socket, bytes]]:
    received = []
    while True:
        ready, _, _ = select.select(socks, [], [], timeout)
        if not ready:
            return received
        for sock in ready:
            received.append((sock, sock.recv(65536)))


@pytest.fixture
def sender():
    with multicast.open_sender() as sock:
        yield sock


def test_two_groups_on_one_port_do_not_leak(sender: socket.socket) -> None:
    port = free_port()
    first, second = groups(2)
    with multicast.open_receiver(port) as a, multicast.open_receiver(port) as b:
        multicast.join(a, first)
        multicast.join(b, second)
        sender.sendto(b"to first", (first, port))
        sender.sendto(b"to second", (second, port))
        got = drain([a, b])
    assert sorted((sock is a, data) for sock, data in got) == [
        (False, b"to second"),
        (True, b"to first"),
    ]


def test_a_socket_with_multicast_all_set_hears_groups_it_never_joined(sender) -> None:
    """The kernel default the helper clears: without it the no-leak test above would fail."""
    port = free_port()
    first, second = groups(2)
    with multicast.open_receiver(port) as ours, multicast.open_receiver(port) as leaky:
        assert ours.getsockopt(socket.IPPROTO_IP, multicast.IP_MULTICAST_ALL) == 0
        leaky.setsockopt(socket.IPPROTO_IP, multicast.IP_MULTICAST_ALL, 1)
        multicast.join(ours, first)
        multicast.join(leaky, second)
        sender.sendto(b"to first", (first, port))
        got = drain([ours, leaky])
    assert sorted((sock is ours, data) for sock, data in got) == [
        (False, b"to first"),
        (True, b"to first"),
    ]


def test_sender_sends_on_loopback_with_ttl_one(sender: socket.socket) -> None:
    interface = sender.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, 4)
    assert socket.inet_ntoa(interface) == multicast.LOOPBACK
    assert sender.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL) == 1
    assert sender.getsockname()[0] == multicast.LOOPBACK
    with pytest.raises(ValueError, match="TTL"):
        multicast.open_sender(ttl=256)


def test_receive_buffer_is_large() -> None:
    with multicast.open_receiver(free_port()) as sock:
        # Linux reports twice the requested size (bookkeeping overhead); root may exceed rmem_max
        assert (
            sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) >= multicast.RECEIVE_BUFFER_BYTES
        )


def test_one_socket_hits_the_kernel_membership_limit() -> None:
    with open("/proc/sys/net/ipv4/igmp_max_memberships") as limit_file:
        limit = int(limit_file.read())
    with multicast.open_receiver(free_port()) as sock:
        many = groups(limit + 1)
        for group in many[:limit]:
            multicast.join(sock, group)
        with pytest.raises(OSError):
            multicast.join(sock, many[limit])


def test_pool_spreads_25_groups_and_leave_stops_delivery(sender: socket.socket) -> None:
    port = free_port()
    wanted = groups(25)
    with multicast.MembershipPool() as pool:
        for group in wanted:
            pool.join(group, port)
        assert len(pool.sockets()) == 2
        for group in wanted:
            sender.sendto(group.encode(), (group, port))
        got = drain(pool.sockets())
        assert sorted(data.decode() for _, data in got) == sorted(wanted)

        pool.leave(wanted[0], port)
        sender.sendto(b"after leave", (wanted[0], port))
        sender.sendto(b"still joined", (wanted[1], port))
        assert [data for _, data in drain(pool.sockets())] == [b"still joined"]
        with pytest.raises(KeyError):
            pool.leave(wanted[0], port)
    assert pool.sockets() == []
