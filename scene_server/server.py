"""The scene server's core, apart from HTTP: hosted worlds, allocations, the journal, signing
and the update group. Handlers in `scene_server.app` stay thin by calling into this."""

from __future__ import annotations

import asyncio
import logging
import shutil
import socket
import sqlite3
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from aiohttp import web
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from protocol import sap, scene
from protocol.edit_batch import decode_batch
from protocol.errors import ProtocolError
from protocol.multicast import open_sender
from protocol.sdp import RoomSession, room_sdp
from scene_server.allocation import AllocationError, Allocator, QuarantineWait, check_capacity
from scene_server.config import ConfigError, ServerConfig
from scene_server.edits import apply_operations
from scene_server.hosting import HostedWorld, WorldState, build_state
from scene_server.library import load_hosted, save_snapshot, single_usdc, world_files
from scene_server.store import Allocation, JournalEntry, StateStore
from scene_server.telemetry import Metrics, log
from scene_server.upload import UploadError, stage_in_child
from worlds.chunks import Chunk
from worlds.errors import WorldError
from worlds.model import World
from worlds.usd_store import load_world
from worlds.validate import has_errors, validate

SIGNING_KEY_SETTING = "ed25519-private-key"
MAX_FINDINGS = 100  # in one 422 body


class EditRejected(Exception):
    """A batch the server will not accept: HTTP status and what the client should read."""

    def __init__(self, status: int, reason: str, findings: tuple[dict, ...] = ()) -> None:
        super().__init__(reason)
        self.status, self.reason, self.findings = status, reason, findings


def reject_invalid(world: World) -> None:
    """Raise EditRejected (422) with the validator's findings if `world` has errors (the
    first MAX_FINDINGS: a broken world of 240,000 walls had as many)."""
    findings = validate(world)
    if has_errors(findings):
        described = tuple(
            {"code": f.code, "severity": f.severity.name.lower(), "message": f.message,
             "walls": list(f.walls), "rooms": list(f.rooms)}
            for f in findings[:MAX_FINDINGS]
        )  # fmt: skip
        shown = (
            f"; the first {MAX_FINDINGS} of {len(findings)} findings"
            if len(findings) > MAX_FINDINGS
            else ""
        )
        raise EditRejected(
            422, f"the batch would make the world invalid; nothing applied{shown}", described
        )


def _edited(world: World, ops: tuple[scene.Op, ...], seq: int) -> World:
    """`world` with `ops` applied as version `seq`; EditRejected (422) if that is invalid."""
    edited = apply_operations(world, ops).with_changes(version=seq)
    reject_invalid(edited)
    return edited


def _make_state_folder(state_path: Path) -> None:
    try:
        state_path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        in_the_way = next((p for p in state_path.parents if p.is_file()), None)
        why = f"{in_the_way} is a file" if in_the_way else error.strerror
        problem = f"state file {state_path}: its folder cannot be made ({why})"
        raise ConfigError(f"{problem}; give --state a path in a folder") from None


def _update_sender(config: ServerConfig) -> socket.socket:
    try:
        return open_sender(config.mcast_interface, config.mcast_ttl)
    except OSError as error:
        raise ConfigError(f"multicast interface {config.mcast_interface}: cannot send from it "
                          f"({error.strerror}); give --mcast-if an address of this machine, "
                          "e.g. 127.0.0.1") from None  # fmt: skip


class SceneServer:
    def __init__(self, config: ServerConfig) -> None:
        self.config = config
        _make_state_folder(config.state_path)
        self.store = StateStore(config.state_path)
        self.allocator = Allocator(
            config.allocation_policy, self.store.allocations(), self.store.freed()
        )
        self.signing_key = self._signing_key()
        self.metrics = Metrics()
        self.worlds: dict[str, HostedWorld] = {}
        self.chunks: dict[str, Chunk] = {}
        self.sender = _update_sender(config)
        self._downloads: dict[tuple[str, int], bytes] = {}
        self._compactions: set[asyncio.Task] = set()
        self.sockets: set[web.WebSocketResponse] = set()
        self._uploading = asyncio.Lock()

    def _signing_key(self) -> Ed25519PrivateKey:
        raw = self.store.setting(SIGNING_KEY_SETTING)
        if raw is None:
            key = Ed25519PrivateKey.generate()
            self.store.save_setting(SIGNING_KEY_SETTING, key.private_bytes_raw())
            return key
        return Ed25519PrivateKey.from_private_bytes(raw)

    @property
    def public_key_hex(self) -> str:
        return scene.public_key_hex(self.signing_key.public_key())

    def close(self) -> None:
        self.sender.close()
        self.store.close()

    # -- hosting --

    def host_directory(self, wait_out: Callable[[QuarantineWait], None] | None = None) -> None:
        """Host every world file in the configured directory. If they need groups still in
        quarantine, `wait_out` waits until they are free (or raises), then the plan is made
        again; without it, QuarantineWait is raised."""
        loaded: dict[str, HostedWorld] = {}
        for path in world_files(self.config.worlds_dir):
            try:
                hosted = load_hosted(path, self.store, self.config.limits)
            except WorldError as error:  # one bad file must not take the good worlds down
                log("world skipped", logging.WARNING, path=str(path), reason=str(error))
                continue
            if hosted.id in loaded:
                log("world skipped", world=hosted.id, path=str(path), reason="duplicate id")
                continue
            loaded[hosted.id] = hosted
        worlds = [(h.id, h.state.world) for h in loaded.values()]
        # Groups of worlds not served now stay theirs, so they count against the range.
        elsewhere = self.allocator.held_apart_from(loaded.keys())
        check_capacity(self.allocator.policy, worlds, elsewhere)
        for world_id, world in worlds:  # as replayed from the journal, so durable
            self._free_unused(world_id, world)
        while True:
            try:
                fresh = self.allocator.plan(worlds)
                break
            except QuarantineWait as waiting:
                if wait_out is None:
                    raise
                wait_out(waiting)
        self._keep_allocations(fresh)
        for hosted in loaded.values():
            self.host(hosted)

    def host(self, hosted: HostedWorld) -> None:
        """Serve `hosted`, whose channels are allocated."""
        self.worlds[hosted.id] = hosted
        self._publish(hosted, hosted.state)

    async def add_world(self, world_id: str, data: bytes) -> HostedWorld:
        """Host an uploaded world file as a new world `world_id`, saved into the worlds
        directory so a restart hosts it too. Raises EditRejected: 400 for a file that is not a
        self-contained world, 409 for an id in use (or used before) or a world the multicast
        range has too few free groups left for, 422 for an invalid world."""
        async with self._uploading:
            directory = self.config.worlds_dir
            if world_id in self.worlds or any(directory.glob(f"{world_id}.*")):
                raise EditRejected(409, f"world {world_id!r} exists; edit it or pick another id")
            self._refuse_leftovers(world_id)
            with tempfile.TemporaryDirectory(prefix="cuvr-upload-") as folder:
                try:
                    staged = await stage_in_child(data, Path(folder), world_id)
                except UploadError as error:
                    raise EditRejected(400, f"upload refused: {error}") from None
                await asyncio.to_thread(lambda: reject_invalid(load_world(staged)))
                limits = self.config.limits
                hosted = await asyncio.to_thread(load_hosted, staged, self.store, limits)
                # From the plan to its commit nothing awaits, so no edit takes its groups.
                world = hosted.state.world
                fresh = self._plan_or_refuse(hosted.id, world, f"{world_id!r} not added")
                # Saved before the file moves in: a failed save leaves no file to refuse a
                # retry as "exists", and a failed move leaves allocations a retry reuses.
                self._keep_allocations(fresh)
                for part in staged.parent.iterdir():
                    shutil.move(part, directory / part.name)
            hosted.source = directory / staged.name
            self.host(hosted)
            self._free_unused(hosted.id, world)  # an earlier world's of this id, file gone
        log("world uploaded", world=world_id, path=str(hosted.source), bytes=len(data))
        return hosted

    def _refuse_leftovers(self, world_id: str) -> None:
        """EditRejected (409) if an earlier world of this id left its journal or a snapshot,
        which a new world would be loaded from: they are the operator's to archive."""
        edits, snapshot = self.store.last_seq(world_id), self.store.snapshot(world_id)
        if not edits and snapshot is None:
            return
        left = [f"its edit journal (to version {edits}) in {self.store.path}"] if edits else []
        if snapshot is not None:
            left.append(f"its snapshot {snapshot[1]}")
        raise EditRejected(
            409,
            f"world id {world_id!r} was used by a world now gone, which left {' and '.join(left)}; "
            "pick another id, or the operator stops the server and runs 'cuvr-scene-server "
            f"--release-groups {world_id}' (with its --config, or --worlds and --state), which "
            "archives them",
        )

    def _plan_or_refuse(self, world_id: str, world: World, undone: str) -> list[Allocation]:
        """The allocations `world` would need as `world_id`, or EditRejected (409) if the range
        cannot hold them: the world is fine, the server's range is what is short."""
        try:
            return self.allocator.plan([(world_id, world)])
        except AllocationError as error:
            log("multicast range full", logging.WARNING, world=world_id, reason=str(error))
            raise EditRejected(
                409,
                f"{error}; {undone} (rooms that share a channel share a group; for more "
                "groups the operator restarts the server with a wider --mcast-range)",
            ) from None

    def _keep_allocations(self, fresh: list[Allocation]) -> None:
        """Persist planned allocations, then make them (they are used once made)."""
        if fresh:
            self.store.save_allocations(fresh)
            self._made(fresh)

    def _made(self, fresh: list[Allocation]) -> None:
        """Make allocations already persisted."""
        self.allocator.commit(fresh)
        for allocation in fresh:
            self._log_allocation(allocation)

    def _free_unused(self, world_id: str, world: World) -> None:
        """Release the allocations `world` no longer uses, their groups free for later ones.
        Called only once `world` is durable (its edit journaled, or its file in place): a
        crash before the delete leaves a row that the next start-up frees, whereas freeing
        first could hand a group that a room still uses to another.

        So a failed delete (a full disk, say) is not the change's failure: it is logged, and
        the groups stay held, in memory as in the file, until the world's next edit or the
        next start-up frees them."""
        unused = self.allocator.unused(world_id, world)
        if not unused:
            return
        at = self.allocator.clock()
        try:
            self.store.free_allocations(unused, at)
        except sqlite3.Error as error:
            log("channel free failed", logging.ERROR, world=world_id, error=str(error),
                groups=[f"{a.group}:{a.port}" for a in unused], state=str(self.store.path),
                action="nothing is lost: the groups stay held, and the world's next edit or "
                "the next start frees them; if this repeats, free space for the state file "
                "or check it with sqlite3 PRAGMA integrity_check")  # fmt: skip
            return
        self.allocator.release(unused, at)
        for allocation in unused:
            log("channel freed", world=allocation.world, key=allocation.key,
                group=allocation.group, port=allocation.port,
                quarantine_s=self.allocator.policy.quarantine)  # fmt: skip

    def _log_allocation(self, allocation: Allocation) -> None:
        old = self.allocator.superseded(allocation)
        if old is None:
            log("channel allocated", world=allocation.world, key=allocation.key,
                group=allocation.group, port=allocation.port)  # fmt: skip
            return
        log("channel moved", logging.WARNING, world=allocation.world, key=allocation.key,
            old_group=old.group, old_port=old.port, group=allocation.group,
            port=allocation.port, range=str(self.allocator.policy.network),
            moved=f"{old.group}:{old.port} -> {allocation.group}:{allocation.port}")  # fmt: skip

    def _publish(self, hosted: HostedWorld, state: WorldState) -> None:
        hosted.state = state
        self.chunks.update(state.packed.chunks)
        self.metrics.world_versions[hosted.id] = state.version

    def chunk(self, chunk_id: str) -> Chunk | None:
        return self.chunks.get(chunk_id)

    async def usdc(self, hosted: HostedWorld) -> bytes:
        """The current version as one .usdc file, built once per version."""
        state = hosted.state
        key = (hosted.id, state.version)
        if key not in self._downloads:
            data = await asyncio.to_thread(single_usdc, state.world)
            self._downloads = {k: v for k, v in self._downloads.items() if k[0] != hosted.id}
            self._downloads[key] = data
        return self._downloads[key]

    def _compact_if_due(self, hosted: HostedWorld) -> None:
        if hosted.edits_since_snapshot < self.config.compact_every:
            return
        hosted.edits_since_snapshot = 0
        task = asyncio.create_task(self._compact(hosted, hosted.state))
        self._compactions.add(task)
        task.add_done_callback(self._compactions.discard)

    async def _compact(self, hosted: HostedWorld, state: WorldState) -> None:
        """Write a USD snapshot; later restarts load it and replay only the edits after it.
        A snapshot that fails loses nothing (the journal holds every edit): it is logged, and
        the next one, `compact_every` edits on, tries again."""
        directory = self.config.snapshot_dir
        try:
            path = await asyncio.to_thread(save_snapshot, state.world, directory, hosted.id)
            self.store.save_snapshot(hosted.id, state.version, path)
        except (OSError, WorldError, sqlite3.Error) as error:
            log("snapshot failed", logging.ERROR, world=hosted.id, version=state.version,
                folder=str(directory), error=str(error),
                action="nothing is lost: the journal holds every edit, and the next snapshot "
                "is tried after compact_every more; until then restarts replay more of the "
                "journal. Free space, or make the folder writable")  # fmt: skip
            return
        log("snapshot written", world=hosted.id, version=state.version, path=str(path))

    async def drain(self) -> None:
        """Let running compactions finish (on shutdown)."""
        if self._compactions:
            await asyncio.gather(*self._compactions, return_exceptions=True)

    # -- edits --

    async def accept_edit(self, hosted: HostedWorld, body: bytes) -> int:
        """Check, journal, apply and broadcast one batch; returns its sequence number.

        The batch is journaled (and on disk) before the new state is swapped in and before
        anyone hears of it, so an acknowledged edit survives a crash. It is journaled with the
        allocations it needs, in one transaction; what fails after that commit (freeing groups
        it stops using) is logged and retried, the edit accepted all the same."""
        try:
            ops = decode_batch(body)
        except ProtocolError as error:
            raise EditRejected(400, str(error)) from None
        async with hosted.lock:
            state = hosted.state
            seq = state.version + 1
            # In a thread, like the state's build: on a big world they take seconds.
            world = await asyncio.to_thread(_edited, state.world, ops, seq)
            update = scene.SceneUpdate(hosted.id, seq, seq, ops)
            try:  # the protocol's cap (fragments every receiver reassembles), not a setting
                signed = scene.encode_update(update, self.signing_key)
            except ValueError as error:
                raise EditRejected(
                    400, f"too big for one signed update: {error}; nothing applied"
                ) from None
            next_state = await asyncio.to_thread(build_state, world, hosted.images, seq)
            # Refused before it is journaled; from the plan to its commit nothing awaits.
            fresh = self._plan_or_refuse(hosted.id, world, "nothing applied")
            entry = JournalEntry(hosted.id, seq, body, signed)
            self.store.append_edit(entry, time.time(), fresh)  # durable from here on
            self._made(fresh)
            self._publish(hosted, next_state)
            self._free_unused(hosted.id, world)
            self.metrics.edits += 1
            hosted.edits_since_snapshot += 1
            self._compact_if_due(hosted)
        self.multicast_update(hosted.id, seq, signed)
        hosted.broadcast(signed)
        log("edit accepted", world=hosted.id, seq=seq, ops=len(ops), bytes=len(body))
        return seq

    def multicast_update(self, world_id: str, seq: int, signed: bytes) -> None:
        """Send a signed update to the world's update group, as scene fragments; a lost one
        is repaired by receivers over HTTP, so a send failure is logged, not fatal."""
        channel = self.allocator.update_channel(world_id)
        for datagram in scene.fragment_update(signed, seq):
            try:
                self.sender.sendto(datagram, (channel.group, channel.port))
            except OSError as error:
                log("update multicast failed", world=world_id, seq=seq, error=str(error))
                return

    # -- room descriptions --

    def room_sdp(self, hosted: HostedWorld, room: int) -> bytes:
        """The SDP of a room's channel in force; its version follows the world's."""
        world = hosted.state.world
        channel = self.allocator.room_channel(hosted.id, world, room)
        session = RoomSession(
            world.room_names[room] or f"room{room}", channel.group, channel.port,
            ttl=self.config.mcast_ttl, origin=self.config.host, session_id=room + 1,
            session_version=hosted.state.version + 1,
        )  # fmt: skip
        return room_sdp(session)

    def _sap_packets(self, delete: bool = False) -> list[tuple[bytes, str]]:
        packets = []
        for hosted in self.worlds.values():
            for room in range(len(hosted.state.world.rooms)):
                sdp = self.room_sdp(hosted, room)
                group = self.allocator.room_channel(hosted.id, hosted.state.world, room).group
                packet = (sap.deletion if delete else sap.announcement)(sdp, self.config.host)
                packets.append((sap.encode(packet), sap.announcement_group(group)))
        return packets

    async def announce_rooms(self) -> None:
        """SAP: announce every room's SDP, every `sap_interval` seconds, until cancelled;
        then withdraw them."""
        try:
            while True:
                self._send_sap(self._sap_packets())
                await asyncio.sleep(self.config.sap_interval)
        finally:
            self._send_sap(self._sap_packets(delete=True))

    def _send_sap(self, packets: list[tuple[bytes, str]]) -> None:
        for data, group in packets:
            try:
                self.sender.sendto(data, (group, sap.SAP_PORT))
            except OSError as error:
                log("SAP announcement failed", group=group, error=str(error))
                return

    def updates_since(self, world_id: str, since: int) -> list[JournalEntry]:
        return self.store.edits_since(world_id, since)
