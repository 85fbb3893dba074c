"""A lossy, jittery UDP relay for tests: the kernel here has no netem, so delay and reordering
are made in the application.

It receives datagrams on 127.0.0.1 (a stock sender such as ffmpeg aims at it) and forwards
them to a multicast group on loopback, TTL 1, dropping a seeded random fraction and holding
each kept one for a random time, so a later datagram may overtake an earlier one. It records
what it dropped and the order it forwarded in, so a test can derive its expectations from
what really happened on the wire.
"""

from __future__ import annotations

import heapq
import random
import select
import socket
import threading
import time

from protocol.multicast import LOOPBACK, open_sender


class LossyRelay:
    def __init__(self, group: str, port: int, loss: float, max_delay: float, seed: int) -> None:
        self.destination = (group, port)
        self.loss, self.max_delay = loss, max_delay
        self._random = random.Random(seed)
        self.received: list[bytes] = []  # in arrival order
        self.dropped: list[bytes] = []
        self.forwarded: list[bytes] = []  # in the order they were sent on
        self._lock = threading.Lock()
        self._held: list[tuple[float, int, bytes]] = []  # (due, arrival number, datagram)
        self._inbound = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._inbound.bind((LOOPBACK, 0))
            self._inbound.setblocking(False)
            self._outbound = open_sender(LOOPBACK, ttl=1)
        except OSError:
            self._inbound.close()
            raise
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="lossy-relay", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        """Where on 127.0.0.1 to send to the relay."""
        return self._inbound.getsockname()[1]

    @property
    def idle(self) -> bool:
        """Nothing is held back waiting to be forwarded, nor waiting to be read."""
        with self._lock:
            return not self._held and not select.select([self._inbound], [], [], 0)[0]

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                wait = self._held[0][0] - time.monotonic() if self._held else 0.05
            if select.select([self._inbound], [], [], min(max(wait, 0.0), 0.05))[0]:
                self._take()
            self._send_due()

    def _take(self) -> None:
        with self._lock:  # a datagram read is held before `idle` can look again
            while True:
                try:
                    datagram = self._inbound.recv(65536)
                except BlockingIOError:
                    return
                self.received.append(datagram)
                if self._random.random() < self.loss:
                    self.dropped.append(datagram)
                    continue
                due = time.monotonic() + self._random.uniform(0, self.max_delay)
                heapq.heappush(self._held, (due, len(self.received), datagram))

    def _send_due(self) -> None:
        now = time.monotonic()
        with self._lock:
            while self._held and self._held[0][0] <= now:
                datagram = heapq.heappop(self._held)[2]
                self._outbound.sendto(datagram, self.destination)
                self.forwarded.append(datagram)

    def close(self) -> None:
        """Stop the thread (what is still held back is not sent) and close both sockets."""
        self._stop.set()
        self._thread.join(timeout=5)
        self._inbound.close()
        self._outbound.close()
        if self._thread.is_alive():
            raise RuntimeError("the lossy relay's thread did not stop within 5 s of close()")

    def __enter__(self) -> LossyRelay:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()
