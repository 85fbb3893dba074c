"""Shared fuzz helpers (as fixtures: test modules cannot import each other under importlib mode).

A decoder may reject bytes only with ProtocolError."""

from __future__ import annotations

import contextlib
import select
import shutil
import socket
import subprocess
from collections.abc import Callable

import pytest
from hypothesis import strategies as st

from protocol.errors import ProtocolError


def assert_only_protocol_error(decode: Callable[[bytes], object], data: bytes) -> None:
    with contextlib.suppress(ProtocolError):
        decode(data)


def mutate(raw: bytes, data: st.DataObject) -> list[bytes]:
    """A few random byte changes of a valid message, and a random truncation of them."""
    changed = bytearray(raw)
    if changed:
        for _ in range(data.draw(st.integers(1, 4))):
            changed[data.draw(st.integers(0, len(changed) - 1))] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(changed)))
    return [bytes(changed), bytes(changed[:cut])]


@pytest.fixture(scope="session")
def only_protocol_error() -> Callable[[Callable[[bytes], object], bytes], None]:
    return assert_only_protocol_error


@pytest.fixture(scope="session")
def mutations() -> Callable[[bytes, st.DataObject], list[bytes]]:
    return mutate


def run_ffmpeg(*arguments: str, stdin: bytes = b"") -> bytes:
    """ffmpeg's stdout for the given arguments (errors only on stderr)."""
    command = ["ffmpeg", "-loglevel", "error", *arguments]
    return subprocess.run(command, input=stdin, capture_output=True, check=True, timeout=60).stdout


def bound_port_pair() -> tuple[socket.socket, socket.socket]:
    """UDP sockets on 127.0.0.1 bound to an even port and the odd port above it."""
    while True:
        even = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        even.bind(("127.0.0.1", 0))
        port = even.getsockname()[1]
        if port % 2 == 0:
            odd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            with contextlib.suppress(OSError):
                odd.bind(("127.0.0.1", port + 1))
                return even, odd
            odd.close()
        even.close()


def receive_ffmpeg_rtp(*arguments: str) -> tuple[list[bytes], list[bytes]]:
    """(RTP, RTCP) datagrams ffmpeg (`-re`, the given input/codec arguments) sends to loopback."""
    rtp_socket, rtcp_socket = bound_port_pair()
    received: dict[socket.socket, list[bytes]] = {rtp_socket: [], rtcp_socket: []}
    url = f"rtp://127.0.0.1:{rtp_socket.getsockname()[1]}"
    command = ["ffmpeg", "-loglevel", "error", "-re", *arguments, "-f", "rtp", url]
    with rtp_socket, rtcp_socket:
        sender = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
        while True:
            ready, _, _ = select.select(list(received), [], [], 0.3)
            if not ready and sender.poll() is not None:
                break
            for sock in ready:
                received[sock].append(sock.recv(65536))
        assert sender.wait() == 0
    return received[rtp_socket], received[rtcp_socket]


@pytest.fixture(scope="session")
def ffmpeg() -> Callable[..., bytes]:
    if shutil.which("ffmpeg") is None:
        pytest.skip("needs ffmpeg")
    return run_ffmpeg


@pytest.fixture(scope="session")
def ffmpeg_rtp() -> Callable[..., tuple[list[bytes], list[bytes]]]:
    if shutil.which("ffmpeg") is None:
        pytest.skip("needs ffmpeg")
    return receive_ffmpeg_rtp
