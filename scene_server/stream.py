"""The progressive stream: one WebSocket per client, chunks pushed in visibility order.

The client sends `Hello` (which world, the chunk ids it holds) and `PoseUpdate`s whenever it
moves. Whenever the pose changes the server asks the scheduler again and carries on down the
new order, so turning round re-prioritises at once. When everything is sent it says `Done`, and
the socket then carries live signed scene updates (`UpdateFrame`); a world edit restarts the
scheduler for whatever chunks the edit created.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from dataclasses import dataclass, field

from aiohttp import WSMsgType, web

from protocol import scene
from protocol.errors import ProtocolError
from scene_server.hosting import HostedWorld, WorldState
from scene_server.manifest import chunk_ref
from scene_server.schedule import ViewPose, schedule
from scene_server.telemetry import Metrics, log

UPDATE_QUEUE_DEPTH = 256
POSE_STEP = 0.25
YAW_STEPS = 64
FAR_AWAY = 1e9  # metres: beyond any world's coordinates (worlds.validate's safe range)
ORDERS_PER_STATE = 4096  # distinct quantised poses whose chunk order a version keeps
RESYNC = "resync: you fell behind the world's updates; fetch the manifest again"


@dataclass
class Throttle:
    """A token bucket pacing sends to `rate` bytes per second (0: unlimited)."""

    rate: float
    _available: float = 0.0
    _last: float = field(default_factory=time.monotonic)

    async def spend(self, size: int) -> None:
        if self.rate <= 0:
            return
        now = time.monotonic()
        self._available = min(self._available + (now - self._last) * self.rate, self.rate / 10)
        self._last = now
        self._available -= size
        if self._available < 0:
            await asyncio.sleep(-self._available / self.rate)


@dataclass
class RateBucket:
    """A token bucket admitting `rate` events per second, `burst` at once."""

    rate: float
    burst: float
    tokens: float = math.inf
    last: float = field(default_factory=time.monotonic)

    def take(self) -> bool:
        now = time.monotonic()
        self.tokens = min(self.burst, self.tokens + (now - self.last) * self.rate)
        self.last = now
        if self.tokens < 1:
            return False
        self.tokens -= 1
        return True

    def refilled(self, now: float) -> bool:
        return self.tokens + (now - self.last) * self.rate >= self.burst


def view_pose(pose: scene.PoseUpdate) -> ViewPose:
    """The scheduler's pose, quantised (POSE_STEP metres, YAW_STEPS per turn) so viewers
    standing close together share one cached order. Any finite pose is one: a yaw of many
    turns is its remainder, and a position far beyond every world is held at FAR_AWAY."""
    turns = math.remainder(pose.yaw, 2 * math.pi) / (2 * math.pi)
    yaw = round(turns * YAW_STEPS) * 2 * math.pi / YAW_STEPS
    x, y = (
        round(max(-FAR_AWAY, min(v, FAR_AWAY)) / POSE_STEP) * POSE_STEP for v in (pose.x, pose.y)
    )
    return ViewPose(x, y, math.cos(yaw), math.sin(yaw), pose.fov / 2)


async def full_order(state: WorldState, pose: ViewPose) -> tuple[str, ...]:
    """Every chunk of `state` in the order `pose` wants them; a client's own order is this
    less what it holds (the scheduler's contract), so thousands of clients share the work.
    It is worked out once per pose, in a thread, so streams keep sending meanwhile. Shielded:
    a client that goes away while it is worked out must not cancel it for the others (and
    for every later client at that pose)."""
    pending = state.orders.get(pose)
    if pending is None:
        if len(state.orders) >= ORDERS_PER_STATE:
            del state.orders[next(iter(state.orders))]  # the oldest pose
        work = asyncio.to_thread(lambda: tuple(schedule(pose, state.compiled, state.packed)))
        pending = state.orders[pose] = asyncio.ensure_future(work)
    return await asyncio.shield(pending)


def chunk_frame(state: WorldState, chunk_id: str) -> bytes:
    """The binary stream frame carrying a chunk, encoded once per version however many
    clients it goes to."""
    frame = state.frames.get(chunk_id)
    if frame is None:
        chunk = state.packed.chunks[chunk_id]
        message = scene.Chunk(chunk_ref(state.world, chunk), chunk.data)
        frame = state.frames[chunk_id] = scene.encode_binary_frame(message)
    return frame


class StreamSession:
    def __init__(
        self, ws: web.WebSocketResponse, hosted: HostedWorld, metrics: Metrics, rate: float,
        frames: RateBucket, first_frame_seconds: float,
    ) -> None:  # fmt: skip
        self.ws, self.hosted, self.metrics = ws, hosted, metrics
        self.throttle = Throttle(rate)
        self.first_frame_seconds = first_frame_seconds
        self.frames = frames  # every pose makes the server reschedule: a hostile flood is cut
        self.pose: ViewPose | None = None
        self.have: set[str] = set()
        self.moved = asyncio.Event()
        self.updates: asyncio.Queue = asyncio.Queue(UPDATE_QUEUE_DEPTH)

    async def run(self) -> None:
        self.hosted.listeners.add(self.updates)
        reader = asyncio.create_task(self._read())
        try:
            await self._send_loop(reader)
        finally:
            self.hosted.listeners.discard(self.updates)
            reader.cancel()
        if not reader.cancelled() and (error := reader.exception()) is not None:
            log("stream failed", logging.ERROR, error, error=repr(error), world=self.hosted.id)
            await self.ws.close(code=1011, message=b"internal error; see the server log")

    async def _read(self) -> None:
        deadline: float | None = self.first_frame_seconds
        while True:
            try:
                message = await self.ws.receive(timeout=deadline)
            except TimeoutError:  # a socket that never says what it wants only holds a slot
                await self._refuse(f"no Hello or pose within {deadline:g} s of connecting")
                return
            if message.type in (WSMsgType.CLOSE, WSMsgType.CLOSING, WSMsgType.CLOSED):
                return
            deadline = None
            if message.type != WSMsgType.TEXT:
                await self._refuse("clients send text frames only")
                return
            if not self.frames.take():
                await self._refuse("rate limit exceeded: too many frames; send poses as you move")
                return
            try:
                frame = scene.decode_client_frame(message.data)
            except ProtocolError as error:
                await self._refuse(str(error))
                return
            if isinstance(frame, scene.Hello):  # ids of no chunk here are no use: not kept
                self.have.update(self.hosted.state.packed.chunks.keys() & frame.have)
            else:
                self.pose = view_pose(frame)
            self.moved.set()

    async def _refuse(self, problem: str) -> None:
        await self.ws.send_str(scene.encode_text_frame(scene.Error(problem[:4000])))
        await self.ws.close(code=1008)

    async def _send_loop(self, reader: asyncio.Task) -> None:
        complete_version = None
        while not reader.done():
            await self._flush_updates()
            if self.pose is None or complete_version == self.hosted.state.version:
                await self._wait(reader)
                continue
            self.moved.clear()
            await asyncio.sleep(0)  # let every other stream send its pending update first
            state = self.hosted.state
            for chunk_id in await full_order(state, self.pose):
                if chunk_id in self.have:
                    continue
                await self._send_chunk(state, chunk_id)
                await self._flush_updates()
                if self.moved.is_set() or reader.done():
                    break
            else:
                complete_version = state.version
                await self.ws.send_str(scene.encode_text_frame(scene.Done(state.version)))

    async def _wait(self, reader: asyncio.Task) -> None:
        waits = [asyncio.create_task(self.moved.wait()), asyncio.create_task(self.updates.get())]
        done, pending = await asyncio.wait([*waits, reader], return_when=asyncio.FIRST_COMPLETED)
        for task in pending:
            if task is not reader:
                task.cancel()
        if waits[1] in done:
            await self._send_update(waits[1].result())
        self.moved.clear()

    async def _flush_updates(self) -> None:
        while not self.updates.empty():
            await self._send_update(self.updates.get_nowait())

    async def _send_update(self, update: bytes | None) -> None:
        if update is None:  # we fell behind: the client must fetch a fresh manifest
            await self.ws.send_str(scene.encode_text_frame(scene.Error(RESYNC)))
            self.hosted.listeners.add(self.updates)
            return
        await self._send(scene.encode_binary_frame(scene.UpdateFrame(update)))

    async def _send_chunk(self, state: WorldState, chunk_id: str) -> None:
        await self._send(chunk_frame(state, chunk_id))
        self.have.add(chunk_id)
        self.metrics.chunks_served += 1

    async def _send(self, frame: bytes) -> None:
        await self.throttle.spend(len(frame))
        await self.ws.send_bytes(frame)
        self.metrics.bytes_sent += len(frame)
