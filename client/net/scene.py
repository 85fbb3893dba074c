"""The client's side of a scene server: manifest, progressive stream, live updates and repair.

A background thread runs an asyncio loop holding the HTTP session and the WebSocket stream.
Chunks land in `SceneLink.chunks` (content-addressed, so the dict is the cache); the main
loop asks `assemble()` for a world built from whatever has arrived, so it can render rooms as
they come. Updates arrive both on the stream and on the world's update multicast group; each
is verified against the server's key, a gap is repaired from `/updates?since=N`, and the new
geometry is then fetched as the new manifest's chunks (content addressing means only what the
edit changed is new).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from urllib.parse import urlsplit

import aiohttp

from client.net.assembly import (
    Assembled,
    Malformed,
    TextureRefusal,
    Unassembled,
    assemble_partial,
)
from protocol import scene
from protocol.errors import ProtocolError
from protocol.multicast import join, open_receiver
from worlds.chunks import ChunkError

STREAM_FOV = math.radians(90)
CONNECT_TIMEOUT_S = 10.0
RECONNECT_S = (0.25, 2.0)  # first and longest wait between attempts while the server is away

log = logging.getLogger(__name__)


class SceneError(RuntimeError):
    """The scene server could not be reached or sent something unusable."""


UNREACHABLE = (TimeoutError, aiohttp.ClientError, OSError, ProtocolError, SceneError)


@dataclass(frozen=True)
class WorldAddress:
    server: str  # http://host:port
    world: str

    @classmethod
    def parse(cls, url: str) -> WorldAddress:
        """`http://host:port/worlds/ID` (as LINK walls carry) -> address."""
        parts = urlsplit(url)
        path = parts.path.strip("/").split("/")
        if parts.scheme not in ("http", "https") or len(path) < 2 or path[0] != "worlds":
            raise SceneError(f"link {url!r} is not http://HOST:PORT/worlds/ID")
        return cls(f"{parts.scheme}://{parts.netloc}", path[1])


@dataclass
class _Shared:
    """State the network thread writes and the main loop reads (dict/attr writes are atomic)."""

    manifest: scene.Manifest | None = None
    chunks: dict[str, bytes] = field(default_factory=dict)
    version: int = 0
    updates_seen: list[int] = field(default_factory=list)
    repairs: int = 0
    updates_rejected: int = 0  # not signed by our server, or not an update at all
    scene_malformed: int = 0  # stream frames, and geometry chunks assembly left out
    connected: bool = True  # the stream is up (or being set up for the first time)
    error: str | None = None
    serial: int = 0  # bumped whenever something new arrived
    lock: threading.Lock = field(default_factory=threading.Lock)  # for counts both threads bump

    def count_malformed(self) -> None:
        with self.lock:
            self.scene_malformed += 1


class SceneLink:
    def __init__(self, address: WorldAddress, interface: str = "127.0.0.1") -> None:
        self.address = address
        self.interface = interface
        self.shared = _Shared()
        self._pose: scene.PoseUpdate | None = None
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self._pose_changed: asyncio.Event | None = None
        self._refusal_reported: tuple[str, int] | None = None  # world and version
        self._malformed_seen: set[str] = set()  # chunk ids, each counted and logged once
        self._thread = threading.Thread(target=self._run, name="scene-link", daemon=True)
        self._thread.start()

    # main-thread API

    def wait_manifest(self, timeout: float = CONNECT_TIMEOUT_S) -> scene.Manifest:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.shared.manifest is not None:
                return self.shared.manifest
            if self.shared.error:
                break
            time.sleep(0.02)
        raise SceneError(
            f"no manifest from {self.address.server}/worlds/{self.address.world}: "
            f"{self.shared.error or 'timed out; is the scene server running?'}"
        )

    def send_pose(self, x: float, y: float, z: float, yaw: float, room: int) -> None:
        self._pose = scene.PoseUpdate(x, y, z, yaw, STREAM_FOV, max(room, -1))
        self._call(lambda: self._pose_changed.set())

    def _call(self, callback: Callable[[], object]) -> None:
        """Run `callback` on the network thread, unless that thread has ended (as it does when
        the server never answered: the caller is reporting that error, not this one)."""
        if self._ready.is_set():
            with contextlib.suppress(RuntimeError):  # the event loop is closed
                self._loop.call_soon_threadsafe(callback)

    def catch_up(self, version: int) -> None:
        """A peer's pose names world `version`, newer than ours: we missed its updates, so
        repair from the journal and fetch the manifest again."""
        if version > self.shared.version:
            self._call(lambda: self._loop.create_task(self._catch_up()))

    def close(self) -> None:
        self._call(lambda: self._stop.set())
        self._thread.join(timeout=5)

    def assemble(self) -> Assembled | None:
        """The world from the chunks held now; rooms not yet arrived are left empty. None
        while there is nothing to show, also when every room chunk held is malformed (those
        are counted and logged as they arrive all the same)."""
        manifest = self.shared.manifest
        if manifest is None:
            return None
        try:
            assembled = assemble_partial(manifest, self.shared.chunks)
        except ChunkError as error:
            meta = next(c.id for c in manifest.chunks if c.kind == scene.ChunkKind.WORLD)
            self._malformed_once(Malformed(meta, str(error)))
            return None
        if assembled is None:
            return None
        for problem in assembled.malformed:
            self._malformed_once(problem)
        if isinstance(assembled, Unassembled):
            return None
        if assembled.refused is not None:
            self._report_once(assembled.refused, manifest.version)
        return assembled

    def rooms_all_malformed(self) -> bool:
        """Every room of the manifest in force has its geometry chunk here, and assembly left
        each one out: the world has nothing to show until an edit replaces them."""
        manifest = self.shared.manifest
        if manifest is None or not manifest.rooms:
            return False
        return all(self.room_malformed(room) for room in range(len(manifest.rooms)))

    def room_malformed(self, room: int) -> bool:
        """Room `room`'s geometry chunk is here and assembly left it out."""
        manifest = self.shared.manifest
        if manifest is None or not 0 <= room < len(manifest.rooms):
            return False
        ref = manifest.room_geometry(room)
        return ref is not None and ref.id in self._malformed_seen

    def _malformed_once(self, problem: Malformed) -> None:
        """Count and log a chunk left out once, not at every rebuild while chunks arrive."""
        if problem.chunk not in self._malformed_seen:
            self._malformed_seen.add(problem.chunk)
            self.shared.count_malformed()
            log.warning("cuvr-client: world %r: %s; left out", self.address.world, problem.message)

    def _report_once(self, refusal: TextureRefusal, version: int) -> None:
        """One warning per world version, not one per rebuild while chunks arrive."""
        if self._refusal_reported != (refusal.world, version):
            self._refusal_reported = (refusal.world, version)
            log.warning("cuvr-client: %s", refusal.message())

    # network thread

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._main())
        finally:
            self._loop.close()

    async def _main(self) -> None:
        self._stop, self._pose_changed = asyncio.Event(), asyncio.Event()
        self._ready.set()
        timeout = aiohttp.ClientTimeout(total=None, connect=CONNECT_TIMEOUT_S)
        async with aiohttp.ClientSession(timeout=timeout) as http:
            self._http = http
            try:
                await self._refresh()
            except SceneError as error:
                self.shared.error = str(error)
                return
            except ProtocolError as error:  # it answered: something serves HTTP there
                self.shared.error = f"{error}; is that a cuvr scene server (of this version)?"
                return
            except UNREACHABLE as error:
                self.shared.error = f"{type(error).__name__}: {error}; is the scene server running?"
                return
            tasks = [asyncio.create_task(self._stream()), asyncio.create_task(self._listen())]
            await self._stop.wait()
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    def _url(self, path: str) -> str:
        return f"{self.address.server}{path}"

    async def _refresh(self) -> None:
        """Fetch the manifest, then any chunk of it the stream has not brought yet.

        Refreshes run side by side (for an update, the stream, a catch-up), and a slow one may
        finish last: `install` keeps the newest manifest, and a version counts as ours only
        once all its geometry is held, so a failed fetch is retried by the next refresh."""
        async with self._http.get(self._url(f"/worlds/{self.address.world}")) as reply:
            if reply.status != 200:
                # Some other web server's error page: its first words, on one line.
                said = " ".join((await reply.read())[:200].decode(errors="replace").split())
                raise SceneError(f"HTTP {reply.status}: {said}; check the world id (--world) "
                                 "against the server's worlds")  # fmt: skip
            manifest = scene.decode_manifest(await reply.read())
        held = self.shared.manifest
        if held is not None and manifest.version > held.version:
            await self._fetch_missing(manifest)  # an edit: swap in complete geometry at once
        self.install(manifest)

    def install(self, manifest: scene.Manifest) -> None:
        """Make `manifest` the one in force, unless a newer one already is."""
        held = self.shared.manifest
        if held is not None and manifest.version < held.version:
            return
        self.shared.manifest = manifest
        self.shared.version = max(self.shared.version, manifest.version)
        self.shared.serial += 1

    async def _fetch_missing(self, manifest: scene.Manifest) -> None:
        needed = [c for c in manifest.chunks if c.kind != scene.ChunkKind.TEXTURE_MIP]
        for ref in needed:
            if ref.id not in self.shared.chunks:
                async with self._http.get(self._url(f"/chunks/{ref.id}")) as reply:
                    data = await reply.read()
                if reply.status != 200 or scene.chunk_id(data) != ref.id:
                    raise SceneError(f"chunk {ref.id[:12]}: HTTP {reply.status}")
                self.shared.chunks[ref.id] = data

    async def _stream(self) -> None:
        """Keep a stream open: when the server goes away, retry (with back-off) until it is
        back, then catch up from its manifest; media never waits for any of this."""
        wait = RECONNECT_S[0]
        while True:
            with contextlib.suppress(*UNREACHABLE):
                await self._stream_once()
            self.shared.connected = False
            await asyncio.sleep(wait)
            wait = min(wait * 2, RECONNECT_S[1])
            try:
                await self._refresh()
            except UNREACHABLE:
                continue
            self.shared.connected = True
            wait = RECONNECT_S[0]

    async def _stream_once(self) -> None:
        url = self._url(f"/worlds/{self.address.world}/stream")
        async with self._http.ws_connect(url, max_msg_size=scene.MAX_CHUNK_BYTES + 4096) as ws:
            hello = scene.Hello(self.address.world, tuple(self.shared.chunks)[: scene.MAX_HAVE])
            await ws.send_str(scene.encode_text_frame(hello))
            sender = asyncio.create_task(self._send_poses(ws))
            try:
                async for message in ws:
                    await self._on_frame(message.data)
            finally:
                sender.cancel()

    async def _send_poses(self, ws) -> None:
        self._pose_changed.set()  # a new stream (a reconnection too) needs our pose at once
        while True:
            await self._pose_changed.wait()
            self._pose_changed.clear()
            if self._pose is not None:
                await ws.send_str(scene.encode_text_frame(self._pose))
            await asyncio.sleep(0.1)  # at most ten re-prioritisations a second

    async def _on_frame(self, data: str | bytes) -> None:
        try:
            frame = scene.decode_server_frame(data)
        except ProtocolError:
            self.shared.count_malformed()
            return
        if isinstance(frame, scene.Chunk):
            self.shared.chunks[frame.ref.id] = frame.data
            self.shared.serial += 1
        elif isinstance(frame, scene.UpdateFrame):
            await self._on_update(frame.signed)
        elif isinstance(frame, scene.Error):
            self.shared.error = frame.message
            await self._refresh()

    async def _listen(self) -> None:
        """The update multicast group: the path an update takes when the stream is slow."""
        manifest = self.shared.manifest
        group = manifest.update_group
        sock = open_receiver(group.port, self.interface)
        join(sock, group.group, self.interface)
        reassembler = scene.UpdateReassembler()
        try:
            while True:
                data = await self._loop.sock_recv(sock, 65536)
                try:
                    signed = reassembler.add(data)
                except ProtocolError:
                    self.shared.updates_rejected += 1
                    continue
                if signed is not None:
                    with contextlib.suppress(*UNREACHABLE):  # repair waits for the next one
                        await self._on_update(signed)
        finally:
            sock.close()

    async def _on_update(self, signed: bytes) -> None:
        manifest = self.shared.manifest
        try:
            update = scene.decode_update(signed, scene.public_key_from_hex(manifest.server_key))
        except ProtocolError:
            self.shared.updates_rejected += 1  # not signed by our server: ignore it
            return
        if update.version <= self.shared.version:
            return  # seen already (it comes on the stream and the group)
        if update.seq > self.shared.version + 1:
            await self._repair(self.shared.version)
        self.shared.updates_seen.append(update.seq)
        await self._refresh()

    async def _catch_up(self) -> None:
        with contextlib.suppress(*UNREACHABLE):  # the next peer's pose asks again
            await self._repair(self.shared.version)
            await self._refresh()

    async def _repair(self, since: int) -> None:
        """SRM-style repair of missed updates from the server's journal."""
        url = self._url(f"/worlds/{self.address.world}/updates?since={since}")
        async with self._http.get(url) as reply:
            updates = _journal_updates(reply.status, await reply.read())
        key = scene.public_key_from_hex(self.shared.manifest.server_key)
        for hex_update in updates:
            try:
                update = scene.decode_update(bytes.fromhex(hex_update), key)
            except (ProtocolError, ValueError):
                self.shared.updates_rejected += 1  # as on the group: counted, not trusted
                continue
            if update.seq not in self.shared.updates_seen:
                self.shared.updates_seen.append(update.seq)
                self.shared.repairs += 1


def _journal_updates(status: int, body: bytes) -> list[str]:
    """The hex updates of a `GET /worlds/{id}/updates` answer, none for a resync (too far
    behind: the refresh after the repair fetches the manifest); SceneError for anything else,
    so a broken server costs one repair, not the link's task."""
    try:
        answer = json.loads(body) if status == 200 else None
    except ValueError:
        answer = None
    if isinstance(answer, dict) and answer.get("resync") is True:
        return []
    updates = answer.get("updates") if isinstance(answer, dict) else None
    if not isinstance(updates, list) or not all(isinstance(u, str) for u in updates):
        raise SceneError(f"repair: the server's journal answer ({status}) is not a list of updates")
    return updates
