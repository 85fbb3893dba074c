"""Room chat that reaches every member even on a lossy multicast group, sans-IO.

Reliability follows SRM (Floyd et al. 1997, the MBone whiteboard wb): every member keeps the
messages it has seen, a receiver that notices a gap multicasts a repair request after a random
delay, and any member holding the message multicasts a repair after another random delay. A
member that hears someone else's request or repair first suppresses its own, so one lost
message costs about one request and one repair however large the room. Periodic session
messages announce each sender's highest sequence number, which exposes a lost *last* message.

`ChatSession` is the state machine: datagrams and the clock go in, datagrams and events come
out. The byte layout is in SPEC.md, section "Chat".
"""

from __future__ import annotations

import math
import random
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field

from protocol.errors import ProtocolError, check_size

MAGIC = b"CH"
VERSION = 1
MAX_TEXT_BYTES = 1000
MAX_SESSION_ENTRIES = 100
MAX_DATAGRAM_BYTES = 8 + 10 + MAX_TEXT_BYTES

DATA, REPAIR, REQUEST, SESSION = 1, 2, 3, 4

_HEADER = struct.Struct("!2sBBI")  # magic, version, type, sender ssrc
_ITEM = struct.Struct("!IIH")  # source ssrc, seq, text length
_REQUEST = struct.Struct("!II")  # source ssrc, seq
_ENTRY = struct.Struct("!II")  # source ssrc, highest seq
_COUNT = struct.Struct("!H")


# --- datagrams ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Data:
    """A message, sent by its author (`sender == source`) or re-sent as a repair."""

    sender: int
    source: int
    seq: int
    text: str
    repair: bool = False


@dataclass(frozen=True)
class Request:
    """A repair request (NACK) for message `seq` of `source`."""

    sender: int
    source: int
    seq: int


@dataclass(frozen=True)
class Session:
    """A heartbeat: the highest sequence number `sender` knows of for each source."""

    sender: int
    highest: tuple[tuple[int, int], ...]


Datagram = Data | Request | Session


def is_chat(datagram: bytes) -> bool:
    """Tell chat from RTP/RTCP on a shared port: RTP version 2 puts 0b10 in the top bits of
    byte 0, chat's magic "C" (0x43) puts 0b01 there."""
    return datagram[:2] == MAGIC


def encode_text(text: str) -> bytes:
    """UTF-8 bytes of a chat text, refusing texts longer than `MAX_TEXT_BYTES`."""
    raw = text.encode("utf-8")
    if len(raw) > MAX_TEXT_BYTES:
        raise ProtocolError("chat.text", f"{len(raw)} bytes, the limit is {MAX_TEXT_BYTES}")
    return raw


def encode_datagram(datagram: Datagram) -> bytes:
    match datagram:
        case Data(sender, source, seq, text, repair):
            raw = encode_text(text)
            kind = REPAIR if repair else DATA
            return (
                _HEADER.pack(MAGIC, VERSION, kind, sender) + _ITEM.pack(source, seq, len(raw)) + raw
            )
        case Request(sender, source, seq):
            return _HEADER.pack(MAGIC, VERSION, REQUEST, sender) + _REQUEST.pack(source, seq)
        case Session(sender, highest):
            if len(highest) > MAX_SESSION_ENTRIES:
                raise ProtocolError(
                    "chat.session", f"{len(highest)} entries, at most {MAX_SESSION_ENTRIES}"
                )
            entries = b"".join(_ENTRY.pack(source, seq) for source, seq in highest)
            return (
                _HEADER.pack(MAGIC, VERSION, SESSION, sender) + _COUNT.pack(len(highest)) + entries
            )
    raise TypeError(f"not a chat datagram: {datagram!r}")


def decode_datagram(data: bytes) -> Datagram:
    """Parse one chat datagram; anything malformed raises ProtocolError."""
    check_size("chat.header", data, _HEADER.size, MAX_DATAGRAM_BYTES)
    magic, version, kind, sender = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise ProtocolError("chat.header", f"magic {magic!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise ProtocolError("chat.header", f"version {version}, only {VERSION} is understood")
    body = data[_HEADER.size :]
    if kind in (DATA, REPAIR):
        return _decode_data(sender, body, repair=kind == REPAIR)
    if kind == REQUEST:
        _exact_length("chat.request", body, _REQUEST.size)
        return Request(sender, *_REQUEST.unpack(body))
    if kind == SESSION:
        return _decode_session(sender, body)
    raise ProtocolError("chat.header", f"unknown datagram type {kind}")


decode = decode_datagram


def _exact_length(where: str, body: bytes, size: int) -> None:
    if len(body) != size:
        raise ProtocolError(where, f"body is {len(body)} bytes, expected {size}")


def _decode_data(sender: int, body: bytes, repair: bool) -> Data:
    if len(body) < _ITEM.size:
        raise ProtocolError("chat.data", f"body is {len(body)} bytes, need {_ITEM.size}")
    source, seq, length = _ITEM.unpack_from(body)
    _exact_length("chat.data", body, _ITEM.size + length)
    if length > MAX_TEXT_BYTES:
        raise ProtocolError("chat.data", f"text of {length} bytes, the limit is {MAX_TEXT_BYTES}")
    if not repair and source != sender:
        raise ProtocolError("chat.data", "an original message must come from its source")
    try:
        text = body[_ITEM.size :].decode("utf-8")
    except UnicodeDecodeError as error:
        raise ProtocolError("chat.data", f"text is not UTF-8: {error.reason}") from None
    return Data(sender, source, seq, text, repair)


def _decode_session(sender: int, body: bytes) -> Session:
    if len(body) < _COUNT.size:
        raise ProtocolError("chat.session", "missing entry count")
    (count,) = _COUNT.unpack_from(body)
    if count > MAX_SESSION_ENTRIES:
        raise ProtocolError("chat.session", f"{count} entries, at most {MAX_SESSION_ENTRIES}")
    _exact_length("chat.session", body, _COUNT.size + count * _ENTRY.size)
    entries = tuple(_ENTRY.iter_unpack(body[_COUNT.size :]))
    return Session(sender, entries)


# --- events ------------------------------------------------------------------------------


@dataclass(frozen=True)
class ChatMessage:
    """A message delivered to the application, in each source's sending order."""

    source: int
    seq: int
    text: str


@dataclass(frozen=True)
class ChatLost:
    """Messages first..last of `source` could not be repaired and are skipped."""

    source: int
    first: int
    last: int


Event = ChatMessage | ChatLost


# --- the state machine -------------------------------------------------------------------


@dataclass(frozen=True)
class SrmConfig:
    """SRM timer constants; all delays are multiples of `distance` seconds.

    Floyd et al. use C1=2, C2=2, D1=1, D2=1 for a chain. In a room every member is about
    equally far from every other, so timers spread over only one distance would all fire
    before the first request or repair arrives; `spread_by_group` multiplies C2 and D2 by
    sqrt(group size), so about 1 + sqrt(G) members answer each round (see SPEC.md).
    """

    distance: float = 0.010  # one-way delay estimate: a LAN
    c1: float = 2.0
    c2: float = 2.0
    d1: float = 1.0
    d2: float = 1.0
    spread_by_group: bool = True
    session_interval: float = 1.0
    max_requests: int = 8  # requests per message before it is declared lost
    window: int = 256  # messages per source requested or buffered ahead of delivery
    history: int = 4096  # messages per source kept to answer repair requests
    backlog: int = 64  # a source first heard at seq s is delivered from s - backlog + 1 on
    hold_down: float = 3.0  # distances during which a repaired message is not repaired again
    max_backoff: int = 6  # request intervals grow by 2**backoff up to this exponent
    max_sources: int = 1024  # further SSRCs are ignored, so a flood cannot exhaust memory


@dataclass
class _RequestTimer:
    deadline: float
    backoff: int = 0
    sent: int = 0
    ignore_until: float = 0.0


@dataclass
class _Source:
    next_seq: int = 0  # next sequence number to deliver
    highest: int = -1  # highest sequence number known to exist
    waiting: dict[int, str | None] = field(default_factory=dict)  # out of order; None = lost
    requests: dict[int, _RequestTimer] = field(default_factory=dict)
    history: dict[int, str] = field(default_factory=dict)


class ChatSession:
    """One member's chat state for one room.

    `send_text` and `poll` return datagrams to multicast; `receive` returns events. Timer
    work (requests, repairs, session messages) happens in `poll`; call it at `next_deadline()`.
    Messages given up as lost surface as `ChatLost` events from the next `receive` or from
    `take_events`.
    """

    def __init__(
        self, ssrc: int, rng: random.Random, config: SrmConfig | None = None, now: float = 0.0
    ) -> None:
        self.ssrc = ssrc
        self.config = config or SrmConfig()
        self._rng = rng
        self._sources: dict[int, _Source] = {}
        self._own = _Source()
        self._repairs: dict[tuple[int, int], float] = {}  # (source, seq) -> deadline
        self._hold_down: dict[tuple[int, int], float] = {}  # (source, seq) -> until
        self._next_session = now + self.config.session_interval * rng.uniform(0.5, 1.0)
        self._session_offset = 0
        self._events: list[Event] = []
        self.sent_requests = 0
        self.sent_repairs = 0

    # public API

    def send_text(self, text: str) -> list[bytes]:
        seq = self._own.highest + 1
        datagram = encode_datagram(Data(self.ssrc, self.ssrc, seq, text))
        self._own.highest = seq
        self._remember(self._own, seq, text)
        return [datagram]

    def receive(self, datagram: bytes, now: float) -> list[Event]:
        """Handle one datagram; raises ProtocolError if it is malformed."""
        message = decode_datagram(datagram)
        if message.sender != self.ssrc:
            match message:
                case Data():
                    self._on_data(message, now)
                case Request():
                    self._on_request(message, now)
                case Session():
                    self._on_session(message, now)
        return self.take_events()

    def poll(self, now: float) -> list[bytes]:
        out = self._fire_requests(now)
        out += self._fire_repairs(now)
        if now >= self._next_session:
            out.append(self._session_datagram())
            self._next_session = now + self.config.session_interval * self._rng.uniform(0.75, 1.25)
        self._hold_down = {key: t for key, t in self._hold_down.items() if t > now}
        return out

    def next_deadline(self) -> float:
        deadlines = [self._next_session, *self._repairs.values()]
        deadlines += [timer.deadline for _, timer in self._all_requests()]
        return min(deadlines)

    def take_events(self) -> list[Event]:
        events, self._events = self._events, []
        return events

    @property
    def group_size(self) -> int:
        return len(self._sources) + 1

    # receiving

    def _source(self, ssrc: int) -> _Source | None:
        if ssrc == self.ssrc:
            return None
        state = self._sources.get(ssrc)
        if state is None and len(self._sources) < self.config.max_sources:
            state = self._sources[ssrc] = _Source()
        return state

    def _holding(self, source: int, seq: int) -> str | None:
        state = self._own if source == self.ssrc else self._sources.get(source)
        return None if state is None else state.history.get(seq)

    def _on_data(self, message: Data, now: float) -> None:
        key = (message.source, message.seq)
        if message.repair:
            self._repairs.pop(key, None)  # someone answered first: suppress ours
            self._hold_down[key] = now + self.config.hold_down * self.config.distance
        state = self._source(message.source)
        if state is None:
            return
        self._learn_highest(state, message.seq)
        if state.next_seq <= message.seq < state.next_seq + self.config.window:
            state.requests.pop(message.seq, None)
            if state.waiting.get(message.seq) is None:  # new, or a late repair of a given-up one
                state.waiting[message.seq] = message.text
            self._deliver(message.source, state)
        self._schedule_requests(state, now)

    def _on_request(self, message: Request, now: float) -> None:
        key = (message.source, message.seq)
        if self._holding(*key) is not None:
            if key not in self._repairs and self._hold_down.get(key, 0.0) <= now:
                self._repairs[key] = now + self._delay(self.config.d1, self.config.d2)
            return
        state = self._source(message.source)
        if state is None:
            return
        self._learn_highest(state, message.seq)
        self._schedule_requests(state, now)
        timer = state.requests.get(message.seq)
        if timer is not None and now >= timer.ignore_until:
            self._back_off(timer, now)  # someone else asked: suppress ours, SRM-style

    def _on_session(self, message: Session, now: float) -> None:
        self._source(message.sender)
        for source, highest in message.highest:
            state = self._source(source)
            if state is not None:
                self._learn_highest(state, highest)
                self._schedule_requests(state, now)

    def _learn_highest(self, state: _Source, seq: int) -> None:
        if state.highest < 0:  # joined late: catch up on recent messages, not all history
            state.next_seq = max(0, seq - self.config.backlog + 1)
        state.highest = max(state.highest, seq)

    def _deliver(self, source: int, state: _Source) -> None:
        while state.next_seq in state.waiting:
            seq = state.next_seq
            text = state.waiting.pop(seq)
            if text is None:
                self._events.append(ChatLost(source, seq, seq))
            else:
                self._remember(state, seq, text)
                self._events.append(ChatMessage(source, seq, text))
            state.next_seq += 1

    def _remember(self, state: _Source, seq: int, text: str) -> None:
        state.history[seq] = text
        state.history.pop(seq - self.config.history, None)

    # timers

    def _delay(self, low: float, width: float) -> float:
        if self.config.spread_by_group:
            width *= max(1.0, math.sqrt(self.group_size))
        distance = self.config.distance
        return self._rng.uniform(low * distance, (low + width) * distance)

    def _schedule_requests(self, state: _Source, now: float) -> None:
        last = min(state.highest, state.next_seq + self.config.window - 1)
        for seq in range(state.next_seq, last + 1):
            if seq not in state.waiting and seq not in state.requests:
                delay = self._delay(self.config.c1, self.config.c2)
                state.requests[seq] = _RequestTimer(now + delay)

    def _back_off(self, timer: _RequestTimer, now: float) -> None:
        timer.backoff = min(timer.backoff + 1, self.config.max_backoff)
        interval = 2**timer.backoff * self._delay(self.config.c1, self.config.c2)
        timer.deadline = now + interval
        timer.ignore_until = now + interval / 2

    def _all_requests(self) -> Iterator[tuple[tuple[int, int], _RequestTimer]]:
        for source, state in self._sources.items():
            for seq, timer in state.requests.items():
                yield (source, seq), timer

    def _fire_requests(self, now: float) -> list[bytes]:
        due = [(key, timer) for key, timer in self._all_requests() if timer.deadline <= now]
        out = []
        for (source, seq), timer in due:
            state = self._sources[source]
            if timer.sent >= self.config.max_requests:
                del state.requests[seq]
                state.waiting[seq] = None
                self._deliver(source, state)
                self._schedule_requests(state, now)
                continue
            out.append(encode_datagram(Request(self.ssrc, source, seq)))
            timer.sent += 1
            self.sent_requests += 1
            self._back_off(timer, now)
        return out

    def _fire_repairs(self, now: float) -> list[bytes]:
        due = [key for key, deadline in self._repairs.items() if deadline <= now]
        out = []
        for key in due:
            del self._repairs[key]
            text = self._holding(*key)
            if text is not None:
                out.append(encode_datagram(Data(self.ssrc, *key, text, repair=True)))
                self.sent_repairs += 1
                self._hold_down[key] = now + self.config.hold_down * self.config.distance
        return out

    def _session_datagram(self) -> bytes:
        known = [(self.ssrc, self._own.highest)] if self._own.highest >= 0 else []
        known += [
            (ssrc, state.highest) for ssrc, state in self._sources.items() if state.highest >= 0
        ]
        if len(known) > MAX_SESSION_ENTRIES:  # rotate so every source is announced in turn
            start = self._session_offset % len(known)
            known = (known[start:] + known[:start])[:MAX_SESSION_ENTRIES]
            self._session_offset += MAX_SESSION_ENTRIES
        return encode_datagram(Session(self.ssrc, tuple(known)))
