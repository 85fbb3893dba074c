"""Chat datagrams and the SRM state machine, over a simulated lossy multicast channel."""

from __future__ import annotations

import heapq
import json
import math
import random
import select
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocol import chat, multicast
from protocol.chat import ChatLost, ChatMessage, ChatSession, Data, Request, Session, SrmConfig
from protocol.errors import ProtocolError

ssrcs = st.integers(0, 2**32 - 1)
texts = st.text(max_size=300).filter(lambda t: len(t.encode()) <= chat.MAX_TEXT_BYTES)
datagrams = st.one_of(
    st.builds(lambda s, q, t: Data(s, s, q, t), ssrcs, ssrcs, texts),
    st.builds(lambda s, o, q, t: Data(s, o, q, t, repair=True), ssrcs, ssrcs, ssrcs, texts),
    st.builds(Request, ssrcs, ssrcs, ssrcs),
    st.builds(
        Session,
        ssrcs,
        st.lists(st.tuples(ssrcs, ssrcs), max_size=chat.MAX_SESSION_ENTRIES).map(tuple),
    ),
)


@given(datagrams)
def test_datagrams_round_trip(datagram: chat.Datagram) -> None:
    assert chat.decode_datagram(chat.encode_datagram(datagram)) == datagram


@given(data=st.binary(max_size=1100))
def test_random_bytes_raise_only_protocol_error(data: bytes, only_protocol_error) -> None:
    only_protocol_error(chat.decode_datagram, data)


@given(datagram=datagrams, data=st.data())
def test_mutated_datagrams_raise_only_protocol_error(
    datagram: chat.Datagram, data: st.DataObject, only_protocol_error, mutations
) -> None:
    for candidate in mutations(chat.encode_datagram(datagram), data):
        only_protocol_error(chat.decode_datagram, candidate)


def test_text_over_the_limit_is_refused_both_ways() -> None:
    session = ChatSession(1, random.Random(0))
    with pytest.raises(ProtocolError, match="limit"):
        session.send_text("é" * 501)
    assert len(session.send_text("é" * 500)[0]) == 8 + 10 + 1000
    header = chat.encode_datagram(Data(1, 1, 0, ""))[:8]
    oversized = header + (1).to_bytes(4, "big") + bytes(4) + (1001).to_bytes(2, "big") + b"a" * 1001
    with pytest.raises(ProtocolError):
        chat.decode_datagram(oversized)


def test_invalid_utf8_is_refused() -> None:
    raw = chat.encode_datagram(Data(7, 7, 0, "ab"))
    with pytest.raises(ProtocolError, match="UTF-8"):
        chat.decode_datagram(raw[:-2] + b"\xff\xfe")


def test_out_of_order_messages_are_delivered_in_order() -> None:
    alice, bob = ChatSession(1, random.Random(1)), ChatSession(2, random.Random(2))
    sent = [alice.send_text(f"m{i}")[0] for i in range(3)]
    assert bob.receive(sent[2], 0.0) == []
    assert bob.receive(sent[0], 0.0) == [ChatMessage(1, 0, "m0")]
    assert bob.receive(sent[1], 0.0) == [ChatMessage(1, 1, "m1"), ChatMessage(1, 2, "m2")]
    assert bob.receive(sent[1], 0.0) == []  # duplicate


def test_a_request_heard_first_suppresses_our_own() -> None:
    config = SrmConfig(spread_by_group=False)
    alice, bob, carol = (ChatSession(i, random.Random(i), config) for i in (1, 2, 3))
    lost, kept = alice.send_text("lost")[0], alice.send_text("kept")[0]
    bob.receive(kept, 0.0)
    carol.receive(kept, 0.0)
    earliest = config.c1 * config.distance
    request = next(d for d in bob.poll(bob.next_deadline()) if isinstance(chat.decode(d), Request))
    assert bob.next_deadline() > earliest
    carol_timer = carol.next_deadline()
    carol.receive(request, earliest)  # before carol's own timer can have fired
    assert not any(isinstance(chat.decode(d), Request) for d in carol.poll(carol_timer))
    assert carol.next_deadline() > carol_timer  # backed off
    alice.receive(request, earliest)
    repair = alice.poll(alice.next_deadline())[0]
    assert chat.decode(repair) == Data(1, 1, 0, "lost", repair=True)
    assert carol.receive(repair, 0.1) == [ChatMessage(1, 0, "lost"), ChatMessage(1, 1, "kept")]
    assert lost != repair


def test_unrepairable_message_is_reported_lost_and_skipped() -> None:
    alice, bob = ChatSession(1, random.Random(1)), ChatSession(2, random.Random(2))
    alice.send_text("never arrives")
    bob.receive(alice.send_text("arrives")[0], 0.0)
    now, events = 0.0, []
    while not events and now < 600:
        now = bob.next_deadline()
        bob.poll(now)
        events = bob.take_events()
    assert events == [ChatLost(1, 0, 0), ChatMessage(1, 1, "arrives")]
    assert bob.receive(alice.send_text("next")[0], now) == [ChatMessage(1, 2, "next")]


# --- simulation --------------------------------------------------------------------------


@dataclass
class LossyGroup:
    """A multicast group with independent per-receiver loss and a fixed one-way delay."""

    members: list[ChatSession]
    loss: float
    delay: float
    rng: random.Random
    now: float = 0.0
    in_flight: list[tuple[float, int, int, bytes]] = field(default_factory=list)
    counter: int = 0
    delivered: dict[int, list[chat.Event]] = field(default_factory=dict)

    def multicast(self, sender: int, datagrams: list[bytes]) -> None:
        for datagram in datagrams:
            for receiver in range(len(self.members)):
                if receiver != sender and self.rng.random() >= self.loss:
                    self.counter += 1
                    heapq.heappush(
                        self.in_flight, (self.now + self.delay, self.counter, receiver, datagram)
                    )

    def run_until(self, end: float) -> None:
        while True:
            deadline = min(member.next_deadline() for member in self.members)
            arrival = self.in_flight[0][0] if self.in_flight else math.inf
            self.now = min(deadline, arrival)
            if self.now > end:
                self.now = end
                return
            if arrival <= deadline:
                _, _, receiver, datagram = heapq.heappop(self.in_flight)
                events = self.members[receiver].receive(datagram, self.now)
                self.delivered.setdefault(receiver, []).extend(events)
            else:
                for index, member in enumerate(self.members):
                    if member.next_deadline() <= self.now:
                        self.multicast(index, member.poll(self.now))
                        self.delivered.setdefault(index, []).extend(member.take_events())


def simulate(
    members: int, per_member: int, loss: float, seed: int
) -> tuple[LossyGroup, list[list[str]]]:
    config = SrmConfig()
    rng = random.Random(seed)
    sessions = [
        ChatSession(1000 + i, random.Random(seed * 100 + i), config) for i in range(members)
    ]
    group = LossyGroup(sessions, loss, config.distance, rng)
    texts = [[f"member {i} message {k}" for k in range(per_member)] for i in range(members)]
    schedule = sorted(
        (rng.uniform(0, 2.0), i, k) for i in range(members) for k in range(per_member)
    )
    for when, i, _ in schedule:
        group.run_until(when)
        group.multicast(i, sessions[i].send_text(texts[i][sessions[i]._own.highest + 1]))
    group.run_until(60.0)
    return group, texts


def repair_bound(members: int, messages: int, loss: float) -> float:
    """Expected repairs if suppression works as SPEC.md derives, with a factor 2 margin.

    A message needs repair when at least one of the other members lost it. Each round of
    repair costs about 1 + (members-1)/sqrt(members) repairs (timers spread over sqrt(G)
    distances, suppression takes one distance), and a round fails when its repair is lost
    again, so rounds are geometric with success 1 - loss. Session messages can start a
    round for a message whose request was itself lost, which the factor 2 covers.
    """
    needing = messages * (1 - (1 - loss) ** (members - 1))
    per_round = 1 + (members - 1) / math.sqrt(members)
    return 2 * needing * per_round / (1 - loss)


@pytest.mark.parametrize(("loss", "seed"), [(0.10, 1), (0.30, 2)])
def test_every_member_gets_every_message_in_order_over_a_lossy_group(
    loss: float, seed: int
) -> None:
    members, per_member = 8, 25
    group, texts = simulate(members, per_member, loss, seed)
    for receiver in range(members):
        events = group.delivered.get(receiver, [])
        assert not [e for e in events if isinstance(e, ChatLost)]
        for source in range(members):
            if source != receiver:
                got = [
                    e.text
                    for e in events
                    if isinstance(e, ChatMessage) and e.source == 1000 + source
                ]
                assert got == texts[source], (receiver, source)
    repairs = sum(session.sent_repairs for session in group.members)
    requests = sum(session.sent_requests for session in group.members)
    bound = repair_bound(members, members * per_member, loss)
    assert repairs <= bound, (repairs, bound)
    assert requests <= bound, (requests, bound)
    # without suppression every holder would answer every request
    assert repairs < requests * (members - 1) / 2


def test_chat_over_loopback_multicast_with_a_drop_filter() -> None:
    """Three members on real sockets; each drops 20% of what arrives, seeded."""
    config = SrmConfig(distance=0.005, session_interval=0.1)
    group = f"239.255.{random.randrange(100, 250)}.{random.randrange(1, 250)}"
    drop = random.Random(3)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("0.0.0.0", 0))
        port = probe.getsockname()[1]
    with multicast.open_sender() as sender:
        receivers = [multicast.open_receiver(port) for _ in range(3)]
        try:
            for sock in receivers:
                multicast.join(sock, group)
            members = [
                ChatSession(7000 + i, random.Random(i), config, time.monotonic()) for i in range(3)
            ]
            delivered: list[list[ChatMessage]] = [[] for _ in members]
            for k in range(10):
                for member in members:
                    for datagram in member.send_text(f"{member.ssrc}:{k}"):
                        sender.sendto(datagram, (group, port))
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and any(len(d) < 20 for d in delivered):
                now = time.monotonic()
                wait = max(0.0, min(m.next_deadline() for m in members) - now)
                ready, _, _ = select.select(receivers, [], [], min(wait, 0.05))
                for sock in ready:
                    index = receivers.index(sock)
                    datagram = sock.recv(65536)
                    if drop.random() >= 0.2:
                        events = members[index].receive(datagram, time.monotonic())
                        delivered[index] += [e for e in events if isinstance(e, ChatMessage)]
                for member in members:
                    if member.next_deadline() <= time.monotonic():
                        for datagram in member.poll(time.monotonic()):
                            sender.sendto(datagram, (group, port))
        finally:
            for sock in receivers:
                sock.close()
    assert sum(member.sent_repairs for member in members) > 0  # the filter did bite
    for index, got in enumerate(delivered):
        for source in members:
            if source is not members[index]:
                texts = [e.text for e in got if e.source == source.ssrc]
                assert texts == [f"{source.ssrc}:{k}" for k in range(10)]


VECTORS = json.loads((Path(chat.__file__).parent / "vectors" / "chat.json").read_text())


def vector_datagram(vector: dict) -> chat.Datagram:
    kind = vector["kind"]
    if kind == "request":
        return Request(vector["sender"], vector["source"], vector["seq"])
    if kind == "session":
        return Session(vector["sender"], tuple(tuple(entry) for entry in vector["highest"]))
    repair = kind == "repair"
    return Data(vector["sender"], vector["source"], vector["seq"], vector["text"], repair)


@pytest.mark.parametrize("vector", VECTORS["valid"], ids=lambda v: v["kind"])
def test_valid_vectors_both_ways(vector: dict) -> None:
    raw = bytes.fromhex(vector["hex"])
    assert chat.decode_datagram(raw) == vector_datagram(vector)
    assert chat.encode_datagram(vector_datagram(vector)) == raw


@pytest.mark.parametrize("vector", VECTORS["invalid"], ids=lambda v: v["why"])
def test_invalid_vectors_are_refused(vector: dict) -> None:
    with pytest.raises(ProtocolError):
        chat.decode_datagram(bytes.fromhex(vector["hex"]))


def test_chat_and_rtp_are_told_apart_on_a_shared_port() -> None:
    rtp_version_2 = bytes([0x80, 97]) + bytes(10)
    assert chat.is_chat(chat.encode_datagram(Request(1, 2, 3)))
    assert not chat.is_chat(rtp_version_2)
    assert not chat.is_chat(rtp_version_2[:1])


def test_a_late_joiner_catches_up_on_the_backlog_only() -> None:
    config = SrmConfig(backlog=3)
    alice, late = ChatSession(1, random.Random(1), config), ChatSession(2, random.Random(2), config)
    for k in range(10):
        alice.send_text(f"m{k}")
    group = LossyGroup([alice, late], loss=0.0, delay=config.distance, rng=random.Random(0))
    group.multicast(0, alice.send_text("m10"))
    group.run_until(5.0)
    got = [e.text for e in group.delivered[1] if isinstance(e, ChatMessage)]
    assert got == ["m8", "m9", "m10"]
