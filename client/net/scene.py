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
import cv2
import numpy as np

from protocol import scene
from protocol.errors import ProtocolError
from protocol.multicast import join, open_receiver
from worlds.chunks import (
    TABLE_DTYPES,
    ChunkError,
    assemble_world,
    decode_container,
    decode_texture,
    png_size,
)
from worlds.compiled import MAX_TEXTURE_SIZE, PLACEHOLDER_SIZE
from worlds.model import NO_INDEX, ROOM_DTYPE, SIDE_TEXTURES, ThingKind, WallFlag, World
from worlds.validate import SAFE_COORDINATE

STREAM_FOV = math.radians(90)
CONNECT_TIMEOUT_S = 10.0
RECONNECT_S = (0.25, 2.0)  # first and longest wait between attempts while the server is away
# Full-size texture images a client holds for one world, placeholders included (the atlas
# copies each again, with its mips): a manifest may name one tiny chunk under thousands of
# textures at a high mip level. Freedoom2 MAP12, the largest world we serve, takes 4.7 MiB.
TEXTURE_BUDGET_BYTES = 128 * 2**20
# Texture names a world may have; later ones are dropped and the surfaces naming them drawn
# untextured. MAP12 has 200; every name costs a placeholder in the atlas.
MAX_WORLD_TEXTURES = 4096
PLACEHOLDER_BYTES = PLACEHOLDER_SIZE * PLACEHOLDER_SIZE * 3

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


@dataclass(frozen=True)
class TextureRefusal:
    """What one assembly of a world left out to stay within the texture budget."""

    world: str
    textures: int  # images refused: they keep their placeholder
    nbytes: int  # what those images would have taken at full size
    names_dropped: int = 0  # texture names past MAX_WORLD_TEXTURES

    def message(self) -> str:
        parts = []
        if self.textures:
            mib = self.nbytes / 2**20
            budget = TEXTURE_BUDGET_BYTES >> 20
            parts.append(f"{self.textures} texture images ({mib:.1f} MiB) refused by the "
                         f"{budget} MiB texture budget")  # fmt: skip
        if self.names_dropped:
            parts.append(f"{self.names_dropped} texture names past the {MAX_WORLD_TEXTURES} "
                         "a world may have dropped")  # fmt: skip
        return f"world {self.world!r}: {' and '.join(parts)}; drawn with placeholders instead"


@dataclass(frozen=True)
class Assembled:
    world: World
    version: int
    textures: dict[str, np.ndarray]
    rooms_present: frozenset[int]
    refused: TextureRefusal | None = None
    malformed: tuple[Malformed, ...] = ()  # room and exhibit chunks left out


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
        """The world from the chunks held now; rooms not yet arrived are left empty."""
        manifest = self.shared.manifest
        if manifest is None:
            return None
        try:
            assembled = assemble_partial(manifest, self.shared.chunks)
        except ChunkError as error:
            meta = next(c.id for c in manifest.chunks if c.kind == scene.ChunkKind.WORLD)
            self._malformed_once(Malformed(meta, str(error)))
            return None
        if assembled is not None:
            for problem in assembled.malformed:
                self._malformed_once(problem)
            if assembled.refused is not None:
                self._report_once(assembled.refused, manifest.version)
        return assembled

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
                raise SceneError(f"HTTP {reply.status}: {(await reply.text())[:200]}; check the "
                                 "world id (--world) against the server's worlds")  # fmt: skip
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


def _best_textures(
    manifest: scene.Manifest, chunks: dict[str, bytes], world: World, names_dropped: int = 0
) -> tuple[dict[str, np.ndarray], TextureRefusal | None]:
    """Per texture the world names, the finest mip level that has arrived, at the texture's
    full size, while the budget lasts; a texture past it keeps its placeholder. Textures on
    the world's surfaces are served first, and every texture showing the same level of the
    same chunk shares one array."""
    entries = {t.name: t for t in manifest.textures}
    names = _shown_first(world)
    spent = len(names) * PLACEHOLDER_BYTES  # each name costs a placeholder until its image comes
    shared: dict[tuple[str, int], np.ndarray | None] = {}
    images: dict[str, np.ndarray] = {}
    refused = refused_bytes = 0
    for name in names:
        best = _finest_held(manifest, entries.get(name), chunks)
        if best is None:
            continue
        try:
            width, height = png_size(chunks[best.id])
        except ChunkError:
            continue
        full_h, full_w = full_shape(width, height, best.level)
        cost = full_h * full_w * 3 - PLACEHOLDER_BYTES
        if spent + cost > TEXTURE_BUDGET_BYTES:
            refused, refused_bytes = refused + 1, refused_bytes + cost + PLACEHOLDER_BYTES
            continue
        key = (best.id, best.level)
        if key not in shared:
            shared[key] = _decoded_full_size(chunks[best.id], best.level)
        if shared[key] is not None:
            images[name] = shared[key]
            spent += cost
    if not (refused or names_dropped):
        return images, None
    return images, TextureRefusal(manifest.world, refused, refused_bytes, names_dropped)


def _finest_held(
    manifest: scene.Manifest, entry: scene.TextureEntry | None, chunks: dict[str, bytes]
) -> scene.ChunkRef | None:
    if entry is None:
        return None
    held = [manifest.chunks[c] for c in entry.levels if manifest.chunks[c].id in chunks]
    return min(held, key=lambda ref: ref.level, default=None)


def _decoded_full_size(data: bytes, level: int) -> np.ndarray | None:
    try:
        return full_size(decode_texture(data), level)
    except ChunkError:
        return None


def _shown_first(world: World) -> list[str]:
    """The world's texture names (each once), those its walls, flats and exhibits show first:
    under the budget, what is on screen wins over what is merely declared."""
    names = list(dict.fromkeys(world.texture_names))
    columns = [world.walls[side] for side in SIDE_TEXTURES]
    indices = np.concatenate([*columns, world.rooms["floor_tex"], world.rooms["ceiling_tex"]])
    shown = {world.texture_names[i] for i in np.unique(indices[indices >= 0]).tolist()}
    refs = world.things["ref"][world.things["kind"] == ThingKind.EXHIBIT]
    shown.update(world.sources[r] for r in refs.tolist() if 0 <= r < len(world.sources))
    return sorted(names, key=lambda name: name not in shown)


def _factor(width: int, height: int, level: int) -> int:
    """How many times each texel of a `level` image is repeated: 2**level, capped at the
    largest texture size, whatever level a server claims."""
    factor = 1 << max(level, 0)
    while factor > 1 and max(width, height) * factor > MAX_TEXTURE_SIZE:
        factor //= 2
    return factor


def full_shape(width: int, height: int, level: int) -> tuple[int, int]:
    """(height, width) of `full_size`'s image for a `width` x `height` level `level`, known
    from a PNG's header before anything is decoded."""
    factor = _factor(width, height, level)
    return min(height * factor, MAX_TEXTURE_SIZE), min(width * factor, MAX_TEXTURE_SIZE)


def full_size(image: np.ndarray, level: int) -> np.ndarray:
    """A mip level blown up to level 0's size, each texel repeated: the renderer measures
    textures in full-size texels per metre, and this image's own 2x2 reductions give back
    that level and every coarser one exactly, so what the view samples there is the real thing.
    A level 0 over the largest texture size (no honest server sends one: its mips are built
    at most that size) is shrunk to it here rather than held at up to 4096x4096."""
    height, width = image.shape[:2]
    factor = _factor(width, height, level)
    if max(height, width) > MAX_TEXTURE_SIZE:
        size = (min(width, MAX_TEXTURE_SIZE), min(height, MAX_TEXTURE_SIZE))
        return cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return np.repeat(np.repeat(image, factor, axis=0), factor, axis=1)


def assemble_partial(manifest: scene.Manifest, chunks: dict[str, bytes]) -> Assembled | None:
    """A World from the meta chunk and the room chunks present; absent rooms have no walls.

    A server's chunks are as untrusted as its manifest. A room or exhibit chunk that is
    malformed, or whose indices or numbers are not the world's, is left out (the room stays
    empty) and listed in `Assembled.malformed`; a malformed meta chunk is a ChunkError."""
    meta = next((c.id for c in manifest.chunks if c.kind == scene.ChunkKind.WORLD), None)
    if meta is None or meta not in chunks:
        return None
    base = _meta_world(chunks[meta])
    room_chunks, exhibit_chunks = _candidates(manifest, chunks)
    rooms, bad_rooms = _screened(room_chunks, chunks, base)
    if not rooms:
        return None
    exhibits, bad_exhibits = _screened(exhibit_chunks, chunks, base)
    world = assemble_world(
        chunks[meta], [chunks[c.chunk] for c, _ in rooms], [chunks[c.chunk] for c, _ in exhibits]
    )
    received = [t["wall_index"] for _, t in rooms if "walls" in t]
    world = _without_missing_walls(world, np.concatenate([np.empty(0, np.int32), *received]))
    world, dropped = _textures_in_range(world)
    images, refused = _best_textures(manifest, chunks, world, dropped)
    present = frozenset(c.room for c, _ in rooms)
    malformed = tuple(bad_rooms + bad_exhibits)
    return Assembled(world, manifest.version, images, present, refused, malformed)


def _textures_in_range(world: World) -> tuple[World, int]:
    """At most MAX_WORLD_TEXTURES texture names, and every surface naming one past the end
    drawn untextured: the renderer's kernels index the atlas without a bounds check, and a
    room chunk's texture columns are the server's word. Also says how many names went."""
    textures = world.textures[:MAX_WORLD_TEXTURES]
    count = len(textures)
    walls, rooms = world.walls, world.rooms
    wall_bad = [walls[side] >= count for side in SIDE_TEXTURES]
    room_bad = [rooms[flat] >= count for flat in ("floor_tex", "ceiling_tex")]
    if count == len(world.textures) and not any(bad.any() for bad in (*wall_bad, *room_bad)):
        return world, 0
    walls, rooms = walls.copy(), rooms.copy()
    for side, bad in zip(SIDE_TEXTURES, wall_bad, strict=True):
        walls[side][bad] = NO_INDEX
    for flat, bad in zip(("floor_tex", "ceiling_tex"), room_bad, strict=True):
        rooms[flat][bad] = NO_INDEX
    dropped = len(world.textures) - count
    return world.with_changes(walls=walls, rooms=rooms, textures=textures), dropped


def _without_missing_walls(world: World, received: np.ndarray) -> World:
    """Walls of rooms not yet arrived are zero rows; make them inert, impassable points."""
    missing = np.ones(len(world.walls), bool)
    missing[received] = False
    if not missing.any():
        return world
    walls = world.walls.copy()
    walls["v0"][missing] = walls["v1"][missing] = 0
    walls["front"][missing] = walls["back"][missing] = NO_INDEX
    walls["flags"][missing] = WallFlag.IMPASSABLE
    for side in (*SIDE_TEXTURES, "link", "source"):
        walls[side][missing] = NO_INDEX
    return world.with_changes(walls=walls)


# -- untrusted geometry chunks -----------------------------------------------------------------
# assemble_world checks that a chunk decodes and scatters inside the world's tables; the rows'
# own indices and numbers reach numpy indexing in compile_world and the render kernels (which
# do not bounds-check), so they are checked here, against the meta chunk's tables, to the
# limits the server's validator holds its worlds to (an honest chunk always passes). The rows
# of all chunks are checked together: MAP12 has 1,661 rooms, and per-chunk numpy calls would
# double the cost of an assembly.

# Rows per table a meta chunk may declare: 100k-wall worlds are the largest we design for.
MAX_TABLE_ROWS = 1 << 20
MAX_CYLINDER_FACETS = 1024  # one facet per pose-less participant; the builder's default is 8
INDEX_COLUMNS = {"vertices": "vertex_index", "walls": "wall_index", "things": "thing_index"}
TABLE_OR_ROOM = {**TABLE_DTYPES, "room": ROOM_DTYPE}
ROW_NAMES = {"vertices": "vertex", "walls": "wall", "things": "thing", "room": "room"}
FINITE_COLUMNS = {
    "walls": ("front_xoff", "front_yoff", "back_xoff", "back_yoff"),
    "room": ("floor", "ceiling", "light", "absorption"),
    "things": ("z", "angle", "width", "height", "radius", "speed"),
}


@dataclass(frozen=True)
class Malformed:
    """A chunk assembly left out, and why (one line naming the chunk and the offending row)."""

    chunk: str  # its id
    message: str


@dataclass(frozen=True)
class _Candidate:
    chunk: str  # id
    where: str
    room: int = NO_INDEX  # the room a geometry chunk is of


@dataclass(frozen=True, eq=False)
class _Rows:
    """One table's rows from several chunks: the world row each fills and whose they are."""

    name: str
    rows: np.ndarray
    index: np.ndarray  # world row (a room row: its room)
    owner: np.ndarray  # position of the chunk in the batch
    room: np.ndarray  # the room of that chunk, NO_INDEX for none

    def note(self, faults: dict[int, str], ok: np.ndarray, problem: Callable[[int], str]) -> None:
        """Give each chunk with a row not `ok` its first problem, `problem(row)`."""
        bad = np.flatnonzero(~ok)
        if bad.size:
            owners, first = np.unique(self.owner[bad], return_index=True)
            for owner, row in zip(owners.tolist(), bad[first].tolist(), strict=True):
                faults.setdefault(owner, problem(row))

    def label(self, row: int) -> str:
        return f"{ROW_NAMES[self.name]} {self.index[row]}"


def _candidates(
    manifest: scene.Manifest, chunks: dict[str, bytes]
) -> tuple[list[_Candidate], list[_Candidate]]:
    """The room geometry and exhibit chunks held."""
    rooms = []
    for room in range(len(manifest.rooms)):
        geometry = manifest.room_geometry(room)
        if geometry is not None and geometry.id in chunks:
            rooms.append(_Candidate(geometry.id, f"room chunk of room {room}", room))
    exhibit = scene.ChunkKind.EXHIBIT
    held = [c for c in manifest.chunks if c.kind == exhibit and c.id in chunks]
    return rooms, [_Candidate(c.id, "exhibit chunk") for c in held]


def _meta_world(data: bytes) -> World:
    """The world the meta chunk declares: every table at its size, loose rows scattered."""
    header, tables = decode_container(data, "meta chunk")
    counts = header.get("counts")
    sizes = [counts.get(name) for name in TABLE_DTYPES] if isinstance(counts, dict) else [None]
    if not all(type(n) is int and 0 <= n <= MAX_TABLE_ROWS for n in sizes):
        raise ChunkError("meta chunk", f"table sizes {counts!r} are not counts up to "
                         f"{MAX_TABLE_ROWS}")  # fmt: skip
    if counts["walls"] and not counts["vertices"]:  # walls not yet arrived point at vertex 0
        raise ChunkError("meta chunk", f"table sizes {counts!r} give walls but no vertices")
    _check_layout(tables, "meta chunk")
    base = assemble_world(data, ())
    faults = _row_faults([tables], [NO_INDEX], base)
    if faults:
        raise ChunkError("meta chunk", faults[0])
    return base


def _screened(
    candidates: list[_Candidate], chunks: dict[str, bytes], base: World
) -> tuple[list[tuple[_Candidate, dict[str, np.ndarray]]], list[Malformed]]:
    """The candidates whose chunks are sound, with their tables; the rest, and why."""
    decoded, malformed = [], []
    for candidate in candidates:
        try:
            header, tables = decode_container(chunks[candidate.chunk], candidate.where)
            _check_layout(tables, candidate.where)
            if candidate.room != NO_INDEX:
                _check_room_header(header, tables, candidate, base)
        except ChunkError as error:
            malformed.append(Malformed(candidate.chunk, str(error)))
            continue
        decoded.append((candidate, tables))
    faults = _row_faults([t for _, t in decoded], [c.room for c, _ in decoded], base)
    for i, problem in sorted(faults.items()):
        candidate = decoded[i][0]
        malformed.append(Malformed(candidate.chunk, f"{candidate.where}: {problem}"))
    return [d for i, d in enumerate(decoded) if i not in faults], malformed


def _check_layout(tables: dict[str, np.ndarray], where: str) -> None:
    """Each table in its own dtype beside an int32 index of as many rows (the container
    lets any array name any of its dtypes)."""
    for name, index_name in INDEX_COLUMNS.items():
        if name not in tables:
            continue
        index = tables.get(index_name)
        if tables[name].dtype != TABLE_DTYPES[name] or index is None or index.dtype != np.int32:
            raise ChunkError(where, f"{name} are not {name} rows with an int32 {index_name}")
        if len(index) != len(tables[name]):
            raise ChunkError(where, f"{name} come without a matching index")


def _check_room_header(
    header: dict, tables: dict[str, np.ndarray], candidate: _Candidate, base: World
) -> None:
    room = header.get("room")
    if type(room) is not int or room != candidate.room or room >= len(base.rooms):
        raise ChunkError(candidate.where, f"names room {room!r} (the world has "
                         f"{len(base.rooms)})")  # fmt: skip
    rows = tables.get("room")
    if rows is None or rows.dtype != ROOM_DTYPE or len(rows) != 1:
        raise ChunkError(candidate.where, "does not hold exactly one room row")


def _row_faults(
    tables: list[dict[str, np.ndarray]], rooms: list[int], base: World
) -> dict[int, str]:
    """Per chunk (position in `tables`) with a row whose indices do not point into `base`'s
    tables, or whose numbers are not finite, its first problem; `rooms[i]`'s walls must all
    bound it."""
    faults: dict[int, str] = {}
    for name in ("vertices", "walls", "things", "room"):
        batch = _gathered(tables, rooms, name)
        if batch is None:
            continue
        if name != "room":
            _require_index(batch, faults, batch.index, len(getattr(base, name)))
        for column in FINITE_COLUMNS.get(name, ()):
            _require_finite(batch, faults, column)
        _CHECKS[name](batch, faults, base)
    return faults


def _gathered(tables: list[dict[str, np.ndarray]], rooms: list[int], name: str) -> _Rows | None:
    # A room row counts only in a room chunk (checked to hold exactly one): assembly ignores
    # a `room` array anywhere else, whatever its dtype or length.
    held = [
        (i, t)
        for i, t in enumerate(tables)
        if name in t and len(t[name]) and (name != "room" or rooms[i] != NO_INDEX)
    ]
    if not held:
        return None
    index_name = INDEX_COLUMNS.get(name)
    sizes = [len(t[name]) for _, t in held]
    index = [t[index_name] if index_name else np.full(1, rooms[i]) for i, t in held]
    # As bytes: concatenating structured arrays resolves their dtypes field by field, per array.
    rows = np.concatenate([t[name].view(np.uint8) for _, t in held]).view(TABLE_OR_ROOM[name])
    return _Rows(
        name,
        rows,
        np.concatenate(index),
        np.repeat([i for i, _ in held], sizes),
        np.repeat([rooms[i] for i, _ in held], sizes),
    )


def _require_index(
    batch: _Rows, faults: dict[int, str], values: np.ndarray, count: int, column: str = "",
    none_ok: bool = False,
) -> None:  # fmt: skip
    """`values` (the batch's world rows, or one of its columns) index a table of `count`."""
    low = NO_INDEX if none_ok else 0
    span = f"{low}..{count - 1}" if count > low else "nothing"
    row = f"a {ROW_NAMES[batch.name]} row"  # the chunk's index says which world row it fills
    what = (lambda r: f"{batch.label(r)}'s {column}") if column else (lambda r: row)
    batch.note(faults, (values >= low) & (values < count),
               lambda r: f"{what(r)} is {values[r]}, not in {span}")  # fmt: skip


def _require_finite(batch: _Rows, faults: dict[int, str], column: str) -> None:
    values = batch.rows[column]
    batch.note(faults, np.isfinite(values), lambda r: f"{batch.label(r)}'s {column} is {values[r]}")


def _check_positions(batch: _Rows, faults: dict[int, str], base: World) -> None:
    x, y = batch.rows["x"], batch.rows["y"]
    ok = np.isfinite(x) & np.isfinite(y) & (np.abs(x) <= SAFE_COORDINATE)
    batch.note(faults, ok & (np.abs(y) <= SAFE_COORDINATE),
               lambda r: f"{batch.label(r)} at ({x[r]:g}, {y[r]:g}) is beyond |x|, |y| <= "
               f"{SAFE_COORDINATE:g} m")  # fmt: skip


def _check_walls(batch: _Rows, faults: dict[int, str], base: World) -> None:
    walls, rooms = batch.rows, len(base.rooms)
    for column, count, none_ok in (
        ("v0", len(base.vertices), False), ("v1", len(base.vertices), False),
        ("front", rooms, False), ("back", rooms, True),
        ("link", len(base.links), True), ("source", len(base.sources), True),
    ):  # fmt: skip
        _require_index(batch, faults, walls[column], count, column, none_ok)
    bounds = (
        (batch.room == NO_INDEX) | (walls["front"] == batch.room) | (walls["back"] == batch.room)
    )
    batch.note(faults, bounds, lambda r: f"{batch.label(r)} does not bound room {batch.room[r]}")


def _check_things(batch: _Rows, faults: dict[int, str], base: World) -> None:
    _check_positions(batch, faults, base)
    things = batch.rows
    _require_index(batch, faults, things["ref"], len(base.sources), "ref", none_ok=True)
    facets, radius = things["facets"], things["radius"]
    sound = (facets >= 3) & (facets <= MAX_CYLINDER_FACETS) & (radius > 0)
    batch.note(faults, (things["kind"] != ThingKind.CYLINDER) | sound,
               lambda r: f"cylinder {batch.index[r]} has {facets[r]} facets and radius "
               f"{radius[r]:g} (needs 3..{MAX_CYLINDER_FACETS} and a positive radius)")  # fmt: skip


def _check_room(batch: _Rows, faults: dict[int, str], base: World) -> None:
    _require_index(batch, faults, batch.rows["channel"], len(base.channels), "channel", True)


_CHECKS = {
    "vertices": _check_positions,
    "walls": _check_walls,
    "things": _check_things,
    "room": _check_room,
}
