"""The session: one loop shared by the window and headless modes.

`Session.step(now)` does one round: read the network, follow the world's chunks and edits,
walk, hop room groups, send our pose, video, audio and chat, and mix what is heard; `render`
draws the 3D view. Frames are drawn by the caller as often as it likes; audio runs on its own
20 ms clock inside `step`, so the spatial mix never depends on the frame rate.
"""

from __future__ import annotations

import hashlib
import logging
import math
import random
import time
from collections.abc import Callable
from dataclasses import MISSING, asdict, dataclass, field, fields

import numpy as np

from client import movement
from client.audio.mixer import Sources, SpatialMixer
from client.audio.reverb import Reverb, RoomAcoustics
from client.audio.spatial import Listener
from client.mapview import MapMarker, draw_map
from client.net.assembly import Assembled
from client.net.budget import Candidates, choose_decoded
from client.net.groups import Reach, wanted_rooms
from client.net.media import AUDIO, POSE, VIDEO, MediaNet
from client.net.scene import SceneError, SceneLink, WorldAddress
from client.outgoing import VIDEO_FPS, LocalVideo, MicVoice, Outgoing, WavVoice
from client.participants import (
    FirstFrame,
    Joined,
    Left,
    Participant,
    ParticipantTable,
    Renamed,
    VideoBroken,
    VideoWhole,
)
from client.render.renderer import Camera, Renderer
from client.render.sprites import Sprite, cylinder_sprites, exhibit_sprites
from protocol import chat, mulaw, pose, scene
from protocol.errors import ProtocolError
from worlds.chunks import thing_rooms
from worlds.compiled import CompiledWorld, compile_world
from worlds.model import NO_INDEX, Channel, ThingKind, World

log = logging.getLogger(__name__)

BLOCK_S = mulaw.PACKET_MS / 1000
PLANE_WIDTH = 1.2  # metres: a head-and-shoulders video plane
PLANE_HEIGHT = 0.9
PLANE_BELOW_EYE = 0.55
REBUILD_INTERVAL_S = 0.5  # progressive loading: re-assemble at most this often
WORLD_WAIT_S = 15.0
STATS_INTERVAL_S = 1.0
CATCH_UP_INTERVAL_S = 2.0  # a peer claiming a newer world is believed at most this often


@dataclass(frozen=True)
class SessionConfig:
    server: str
    world: str
    name: str
    width: int = 640
    height: int = 480
    reach: Reach = field(default_factory=Reach)
    decode_budget: int | None = 32
    interface: str = "127.0.0.1"
    ttl: int = 1
    spawn: int = 0
    walk_speed: float = 2.0  # metres per second
    turn_speed: float = math.radians(90)
    reverb: bool = False  # a room tail on the mix, from the listener's room size and absorption


@dataclass(frozen=True)
class Stats:
    """Running totals since the start (and a few figures of the moment), logged every
    STATS_INTERVAL_S so trials and benchmarks can see what a client took in and threw away."""

    datagrams: int  # received on the room groups
    bytes: int
    malformed: int  # room datagrams that did not parse, or carried a payload type not ours
    spoofed: int  # packets claiming a participant's SSRC from another address
    unvalidated: int  # packets of would-be sources not (yet) believed (RFC 3550 probation)
    frames: int  # video frames decoded
    decoding: int  # participants whose video is decoded now
    heard: int  # participants heard now
    concealed: int  # audio frames concealed, over the participants heard now
    updates_rejected: int  # scene updates that failed the server's signature, or did not parse
    scene_malformed: int  # scene stream frames that did not decode, geometry chunks left out
    repairs: int  # scene updates missed on the group and fetched from the server's journal
    version: int
    digest: str  # world_digest of the world as assembled now
    connected: bool  # the scene stream is up
    cpu: float  # process CPU seconds


@dataclass(frozen=True)
class Event:
    """One line of the events log: what happened, when, and the details."""

    time: float
    kind: str  # joined-group, left-group, entered-room, participant-seen, participant-left,
    # participant-named, first-frame, video-whole, video-broken, chat, chat-sent, world-updated,
    # world-behind, hopped, scene-lost, scene-reconnected, stats
    room: int = NO_INDEX
    group: str = ""
    ssrc: int = 0
    name: str = ""
    text: str = ""
    version: int = 0
    stats: Stats | None = None

    def to_json(self) -> dict:
        """The fields that say something: those not at their defaults."""
        defaults = {f.name: f.default for f in fields(self)}
        return {k: v for k, v in asdict(self).items() if defaults[k] is MISSING or v != defaults[k]}


@dataclass
class Motion:
    """What the user is asking for this instant: -1..1 on each axis."""

    forward: float = 0.0
    strafe: float = 0.0  # positive to the right
    turn: float = 0.0  # positive counter-clockwise (left)


@dataclass
class AudioControl:
    mic_volume: float = 1.0
    speaker_volume: float = 1.0
    muted: bool = False
    mic_level: float = 0.0
    speaker_level: float = 0.0


class Session:
    def __init__(
        self,
        config: SessionConfig,
        video: LocalVideo | None = None,
        voice: WavVoice | MicVoice | None = None,
        audio_sink: Callable[[np.ndarray], None] | None = None,
    ) -> None:
        self.config = config
        self.video, self.voice, self.audio_sink = video, voice, audio_sink
        self.outgoing = Outgoing(config.name)
        self.table = ParticipantTable(self.outgoing.ssrc)
        self.chat = chat.ChatSession(self.outgoing.ssrc, random.Random(self.outgoing.ssrc))
        self.net = MediaNet(config.interface, config.ttl)
        self.renderer = Renderer(config.width, config.height)
        self.mixer = SpatialMixer()
        self._reverb: tuple[tuple[int, int], Reverb] | None = None  # per room and world
        self.events: list[Event] = []
        self.chat_log: list[tuple[str, str]] = []
        self.motion = Motion()
        self.audio = AudioControl()
        self.address = WorldAddress(config.server.rstrip("/"), config.world)
        self.link: SceneLink | None = None
        self.compiled: CompiledWorld | None = None
        self.assembled: Assembled | None = None
        self.x = self.y = self.z = self.yaw = 0.0
        self.room = NO_INDEX
        self.rooms_in_reach: frozenset[int] = frozenset()
        self.moving = False
        self._seen_serial = -1
        self._rebuilt_at = -math.inf
        self._audio_clock: float | None = None
        self._video_due = 0.0
        self._last_step: float | None = None
        self._exhibits: list[Sprite] = []
        self._stats_due = 0.0
        self._catch_up_due = 0.0
        self._connected = True
        self.world_digest = ""

    # -- arrival and federation --------------------------------------------------------

    def connect(self, now_fn: Callable[[], float], address: WorldAddress | None = None) -> None:
        """Fetch the manifest, open the stream and wait for the spawn room to arrive."""
        self.address = address or self.address
        self.link = SceneLink(self.address, self.config.interface)
        manifest = self.link.wait_manifest()
        if not manifest.rooms:
            raise SceneError(
                f"{self.address.server}: the server's world {self.address.world!r} has no rooms; "
                "there is nowhere to arrive"
            )
        spawns = manifest.spawns
        spawn = spawns[self.config.spawn % len(spawns)] if spawns else None
        self.x, self.y = (spawn.x, spawn.y) if spawn else _bbox_centre(manifest.rooms[0].bbox)
        self.yaw = spawn.yaw if spawn else 0.0
        start_room = spawn.room if spawn else 0
        self.link.send_pose(self.x, self.y, 1.6, self.yaw, start_room)
        deadline = now_fn() + WORLD_WAIT_S
        while now_fn() < deadline:
            self._follow_world(now_fn(), force=True)
            if self.assembled and start_room in self.assembled.rooms_present:
                break
            if self.assembled and self.link.room_malformed(start_room):
                start_room = self._arrive_instead_of(start_room, manifest)
                break
            if self.compiled is None and self.link.rooms_all_malformed():
                raise SceneError(
                    f"{self.address.server}: every room of the world {self.address.world!r} "
                    f"came malformed ({len(manifest.rooms)} room chunks left out, each logged "
                    "above); there is nothing to arrive in: check the scene server's world"
                )
            time.sleep(0.02)
        if self.compiled is None:
            raise RuntimeError(
                f"{self.address.server}: the world {self.address.world!r} did not arrive within "
                f"{WORLD_WAIT_S:.0f} s; check the scene server's log"
            )
        self.room = self.compiled.room_at(self.x, self.y)
        if self.room == NO_INDEX:  # a spawn (or a room's box centre) outside every room
            self.x, self.y = _standing_point(self.compiled, start_room, (self.x, self.y))
            self.room = self.compiled.room_at(self.x, self.y)
        self.z = movement.eye_z(self.compiled, self.room)

    def _arrive_instead_of(self, broken: int, manifest: scene.Manifest) -> int:
        """Room `broken`'s geometry came malformed and will not come whole: stand in a room
        that did come instead, at its first spawn point, else just off one of its walls."""
        present = self.assembled.rooms_present
        spawn = next((s for s in manifest.spawns if s.room in present), None)
        room = spawn.room if spawn else min(present)
        if spawn:
            self.x, self.y, self.yaw = spawn.x, spawn.y, spawn.yaw
        else:
            centre = _bbox_centre(manifest.rooms[room].bbox)
            self.x, self.y = _standing_point(self.compiled, room, centre)
        log.warning(
            "cuvr-client: world %r: the spawn room %r came malformed; arriving in %r instead",
            self.address.world, manifest.rooms[broken].name, manifest.rooms[room].name,
        )  # fmt: skip
        return room

    def hop(self, url: str, now: float, now_fn: Callable[[], float]) -> None:
        """Walked through a LINK wall: leave everything here, arrive in the other world."""
        address = WorldAddress.parse(url)
        self._leave_all(now)
        self.link.close()
        self.compiled = self.assembled = None
        self._seen_serial = -1
        self.connect(now_fn, address)
        self._log(now, "hopped", text=url)

    def close(self, now: float) -> None:
        self._leave_all(now)
        if self.link is not None:
            self.link.close()
        self.net.close()

    def _leave_all(self, now: float) -> None:
        channel = self._current_channel()
        if channel is not None:
            self.net.send(channel, AUDIO + 1, self.outgoing.goodbye())
        self._set_rooms(frozenset(), now)

    # -- the loop ----------------------------------------------------------------------

    def step(self, now: float, now_fn: Callable[[], float] | None = None) -> None:
        dt = 0.0 if self._last_step is None else min(now - self._last_step, 0.25)
        self._last_step = now
        self._receive(now)
        self._catch_up(now)
        self._follow_world(now)
        link = self._walk(dt, now)
        if link is not None and now_fn is not None:
            self.hop(link, now, now_fn)
            return
        self._update_groups(now)
        self._send_pose(now)
        self._send_video(now)
        self._run_audio(now)
        self._send_chat_timers(now)
        self._send_rtcp(now)
        self.table.expire(now)
        self._table_events(now)
        self._choose_decoded(now)
        self._watch_link(now)

    def _send_rtcp(self, now: float) -> None:
        channel = self._current_channel()
        if channel is None:
            return
        packets = self.outgoing.rtcp_packets(now, lambda s: self.table.report_blocks(s, now))
        for offset, packet in packets:
            self.net.send(channel, offset, packet)

    def say(self, text: str, now: float) -> None:
        channel = self._current_channel()
        datagrams = self.chat.send_text(text)
        if channel is not None:
            for datagram in datagrams:
                self.net.send(channel, POSE, datagram)
        self.chat_log.append((self.config.name, text))
        self._log(now, "chat-sent", name=self.config.name, text=text)

    # -- world -------------------------------------------------------------------------

    def _follow_world(self, now: float, force: bool = False) -> None:
        shared = self.link.shared
        if shared.serial == self._seen_serial:
            return
        version_changed = self.assembled is None or shared.version != self.assembled.version
        if not (force or version_changed) and now - self._rebuilt_at < REBUILD_INTERVAL_S:
            return
        self._seen_serial = shared.serial
        self._rebuilt_at = now
        assembled = self.link.assemble()
        if assembled is None:
            return
        if self.assembled is not None and assembled.version != self.assembled.version:
            self._log(now, "world-updated", version=assembled.version)
        self.assembled = assembled
        self.world_digest = world_digest(assembled.world)
        self.compiled = compile_world(assembled.world, assembled.textures)
        if self.room == NO_INDEX:  # stood (teleported) where no room had arrived yet
            self.room = self.compiled.room_at(self.x, self.y)
            self.z = movement.eye_z(self.compiled, self.room)
        self.mixer.set_world(self.compiled)
        self._exhibits = self._exhibit_sprites()

    def _catch_up(self, now: float) -> None:
        """Poses carry their sender's world version: one newer than ours means we are behind."""
        if self.assembled is None or now < self._catch_up_due:
            return
        people = self.table.participants.values()
        newest = max((p.remote_pose.pose.world_version for p in people if p.remote_pose), default=0)
        if newest > self.assembled.version:
            self._catch_up_due = now + CATCH_UP_INTERVAL_S
            self._log(now, "world-behind", version=newest)
            self.link.catch_up(newest)

    def _exhibit_sprites(self) -> list[Sprite]:
        compiled = self.compiled
        rooms = thing_rooms(compiled)
        floors = np.where(rooms >= 0, compiled.world.rooms["floor"][np.maximum(rooms, 0)], 0.0)
        return exhibit_sprites(compiled.world, floors)

    def _walk(self, dt: float, now: float) -> str | None:
        motion, config = self.motion, self.config
        self.yaw = (self.yaw + motion.turn * config.turn_speed * dt) % (2 * math.pi)
        fx, fy = math.cos(self.yaw), math.sin(self.yaw)
        distance = config.walk_speed * dt
        dx = (motion.forward * fx + motion.strafe * fy) * distance
        dy = (motion.forward * fy - motion.strafe * fx) * distance
        self.moving = bool(dx or dy or motion.turn)
        if not (dx or dy):
            return None
        step = movement.walk(self.compiled, self.x, self.y, dx, dy)
        if step.link is not None:
            return step.link
        self.x, self.y = step.x, step.y
        if step.room != self.room:
            name = self.compiled.world.room_names[step.room]
            self._log(now, "entered-room", room=step.room, name=name)
        self.room = step.room
        self.z = movement.eye_z(self.compiled, self.room)
        return None

    def teleport(self, x: float, y: float, yaw: float | None = None) -> None:
        self.x, self.y = x, y
        self.yaw = self.yaw if yaw is None else yaw
        self.room = self.compiled.room_at(x, y)
        self.z = movement.eye_z(self.compiled, self.room)

    # -- groups ------------------------------------------------------------------------

    def room_channel(self, room: int) -> Channel | None:
        """The channel in force for `room` (the server's allocation, from the manifest)."""
        manifest = self.link.shared.manifest
        if manifest is None or not 0 <= room < len(manifest.rooms):
            return None
        ref = manifest.rooms[room].channel
        return Channel(ref.group, ref.port)

    def _current_channel(self) -> Channel | None:
        return self.room_channel(self.room) if self.link is not None else None

    def _update_groups(self, now: float) -> None:
        if self.compiled is None or self.room == NO_INDEX:
            return
        rooms = wanted_rooms(self.compiled, self.x, self.y, self.rooms_in_reach, self.config.reach)
        if self.room not in rooms:
            rooms = rooms | {self.room}
        self._set_rooms(rooms, now)

    def _set_rooms(self, rooms: frozenset[int], now: float) -> None:
        before = self.rooms_in_reach
        self.rooms_in_reach = rooms
        channels = frozenset(c for c in map(self.room_channel, rooms) if c is not None)
        left = self.net.joined - channels
        self.net.set_channels(channels)
        for room in sorted(rooms - before):
            self._log(now, "joined-group", room=room, group=_group(self.room_channel(room)))
        for room in sorted(before - rooms):
            self._log(now, "left-group", room=room, group=_group(self.room_channel(room)))
        self.table.forget_groups({c.group for c in left} - {c.group for c in channels})

    # -- sending -----------------------------------------------------------------------

    def own_flags(self) -> int:
        if self.video is None:
            return pose.FLAG_LURKER
        flags = pose.FLAG_HAS_VIDEO
        return flags | pose.FLAG_SEGMENTED if self.video.segmented else flags

    def own_pose(self) -> pose.Pose:
        fx, fy = math.cos(self.yaw), math.sin(self.yaw)
        m = self.motion
        speed = self.config.walk_speed if self.moving else 0.0
        vx = (m.forward * fx + m.strafe * fy) * speed
        vy = (m.forward * fy - m.strafe * fx) * speed
        version = self.assembled.version if self.assembled else 0
        return pose.Pose((self.x, self.y, self.z), (fx, fy, 0.0), (vx, vy, 0.0),
                         max(self.room, 0), version, self.own_flags())  # fmt: skip

    def _send_pose(self, now: float) -> None:
        channel = self._current_channel()
        if channel is None:
            return
        packet = self.outgoing.pose_packet(self.own_pose(), now)
        if packet is not None:
            self.net.send(channel, POSE, packet)
            self.link.send_pose(self.x, self.y, self.z, self.yaw, self.room)

    def _send_video(self, now: float) -> None:
        channel = self._current_channel()
        if self.video is None or channel is None or now < self._video_due:
            return
        self._video_due = max(self._video_due + 1 / VIDEO_FPS, now)
        for packet in self.outgoing.video_packets(self.video.next_payloads(), now):
            self.net.send(channel, VIDEO, packet)

    def _run_audio(self, now: float) -> None:
        """Every 20 ms block due since the last step: capture and send, mix and play."""
        if self._audio_clock is None:
            self._audio_clock = now
        channel = self._current_channel()
        while self._audio_clock + BLOCK_S <= now:
            self._audio_clock += BLOCK_S
            if self.voice is not None and channel is not None:
                samples = self.voice.block() * self.audio.mic_volume
                self.audio.mic_level = float(np.max(np.abs(samples), initial=0.0))
                packet = self.outgoing.audio_packet(samples, self.audio.muted)
                if packet is not None:
                    self.net.send(channel, AUDIO, packet)
            block = self.mix_block(self._audio_clock) * self.audio.speaker_volume
            self.audio.speaker_level = float(np.max(np.abs(block), initial=0.0))
            if self.audio_sink is not None:
                self.audio_sink(block)

    def mix_block(self, now: float) -> np.ndarray:
        """One stereo 20 ms block of everyone heard, placed where they stand (and, if asked,
        with the listener's room's reverb: its tail goes on after they stop)."""
        block = self._mix_people(now)
        if not self.config.reverb or self.compiled is None or self.room == NO_INDEX:
            return block
        where = (self.room, id(self.compiled))  # a new room, or the same one edited
        if self._reverb is None or self._reverb[0] != where:
            self._reverb = (where, Reverb(RoomAcoustics.of(self.compiled, self.room)))
        return self._reverb[1].process(block)

    def _mix_people(self, now: float) -> np.ndarray:
        people = [p for p in self.table.participants.values() if p.heard_audio >= 0]
        if not people:
            return np.zeros((mulaw.SAMPLES_PER_PACKET, 2), np.float32)
        frames = np.stack([p.jitter.pop(now) for p in people])
        places = [self._audio_place(p, now) for p in people]
        sources = Sources(
            np.array([p.slot for p in people]),
            np.array([q[0] for q in places]), np.array([q[1] for q in places]),
            np.array([q[2] for q in places]), np.array([q[3] for q in places]),
        )  # fmt: skip
        return self.mixer.mix(Listener(self.x, self.y, self.yaw), sources, frames)

    def _audio_place(self, who: Participant, now: float) -> tuple[float, float, float, float]:
        if who.remote_pose is not None:
            x, y, _ = who.position(now)
            nx, ny, _ = who.remote_pose.pose.facing
            return x, y, nx, ny
        anchor = self._cylinder_for(who)
        if anchor is None:
            return self.x, self.y, -math.cos(self.yaw), -math.sin(self.yaw)
        thing = self.compiled.world.things[anchor]
        return float(thing["x"]), float(thing["y"]), 0.0, 0.0

    def _send_chat_timers(self, now: float) -> None:
        channel = self._current_channel()
        if channel is None:
            return
        if now >= self.chat.next_deadline():
            for datagram in self.chat.poll(now):
                self.net.send(channel, POSE, datagram)

    # -- receiving ---------------------------------------------------------------------

    def _receive(self, now: float) -> None:
        for datagram in self.net.receive():
            chat_bytes = self.table.handle(datagram, now)
            if chat_bytes is None:
                continue
            try:
                events = self.chat.receive(chat_bytes, now)
            except ProtocolError:
                self.table.malformed += 1
                continue
            for event in events:
                if isinstance(event, chat.ChatMessage):
                    who = self.table.participants.get(event.source)
                    name = who.label if who else f"{event.source:08x}"
                    self.chat_log.append((name, event.text))
                    self._log(now, "chat", ssrc=event.source, name=name, text=event.text)

    def _table_events(self, now: float) -> None:
        for event in self.table.take_events():
            who = self.table.participants.get(event.ssrc)
            room = self._room_of(who, now) if who else NO_INDEX
            if isinstance(event, Joined):
                self._log(now, "participant-seen", room=room, ssrc=event.ssrc,
                          group=who.group if who else "")  # fmt: skip
            elif isinstance(event, Renamed):
                self._log(now, "participant-named", room=room, ssrc=event.ssrc, name=event.name)
                self._name_chat(event)
            elif isinstance(event, FirstFrame):
                self._log(now, "first-frame", room=room, ssrc=event.ssrc)
            elif isinstance(event, VideoWhole):
                self._log(now, "video-whole", room=room, ssrc=event.ssrc)
            elif isinstance(event, VideoBroken):
                self._log(now, "video-broken", room=room, ssrc=event.ssrc)
            elif isinstance(event, Left):
                self.mixer.forget(event.slot)
                self._log(now, "participant-left", ssrc=event.ssrc, name=event.name,
                          text=event.reason)  # fmt: skip

    def _name_chat(self, renamed: Renamed) -> None:
        """Lines heard before the sender's RTCP NAME carry its SSRC: now they carry the name."""
        unnamed = f"{renamed.ssrc:08x}"
        self.chat_log = [(renamed.name if n == unnamed else n, t) for n, t in self.chat_log]

    def _room_of(self, who: Participant, now: float) -> int:
        if who.remote_pose is not None and self.compiled is not None:
            x, y, _ = who.position(now)
            return self.compiled.room_at(x, y)
        return self._room_of_group(who.group)

    def _room_of_group(self, group: str) -> int:
        for room in sorted(self.rooms_in_reach):
            channel = self.room_channel(room)
            if channel is not None and channel.group == group:
                return room
        return NO_INDEX

    def _choose_decoded(self, now: float) -> None:
        people = self.table.participants.values()
        # Lurkers send no video: the budget is spent only on those who do.
        posed = [p for p in people if p.remote_pose is not None and p.remote_pose.pose.has_video]
        chosen: set[int] = {p.ssrc for p in people if not p.has_pose}
        if posed:
            xy = np.array([p.position(now)[:2] for p in posed])
            facing = np.array([p.remote_pose.pose.facing[:2] for p in posed])
            candidates = Candidates(
                np.array([p.ssrc for p in posed]), xy[:, 0], xy[:, 1], facing[:, 0],
                facing[:, 1], np.array([p.first_heard for p in posed]),
                np.full(len(posed), PLANE_WIDTH / 2),
            )  # fmt: skip
            radius = self.config.reach.outer
            chosen |= set(choose_decoded(candidates, self.x, self.y, radius,
                                         self.config.decode_budget).tolist())  # fmt: skip
        self.table.decode_video = chosen

    def _watch_link(self, now: float) -> None:
        """Log the scene stream going and coming back, and the running totals."""
        shared = self.link.shared
        if shared.connected != self._connected:
            self._connected = shared.connected
            self._log(now, "scene-reconnected" if shared.connected else "scene-lost")
        if now >= self._stats_due:
            self._stats_due = now + STATS_INTERVAL_S
            self._log(now, "stats", stats=self.stats())

    def stats(self) -> Stats:
        table, people = self.table, self.table.participants.values()
        shared = self.link.shared
        return Stats(
            self.net.received_packets, self.net.received_bytes, table.malformed, table.spoofed,
            table.unvalidated, table.frames_decoded, len(table.decode_video or ()), len(people),
            sum(p.jitter.stats().concealed for p in people), shared.updates_rejected,
            shared.scene_malformed, shared.repairs,
            self.assembled.version if self.assembled else 0, self.world_digest,
            shared.connected, round(time.process_time(), 3),
        )  # fmt: skip

    # -- drawing -----------------------------------------------------------------------

    def camera(self) -> Camera:
        return Camera(self.x, self.y, self.z, self.yaw)

    def sprites(self, now: float) -> list[Sprite]:
        out = list(self._exhibits)
        decoded = self.table.decode_video
        riders: dict[int, list[Participant]] = {}
        for who in self.table.participants.values():
            if who.remote_pose is None:
                anchor = self._cylinder_for(who)
                if anchor is not None and who.frame is not None:
                    riders.setdefault(anchor, []).append(who)
                continue
            has_video = who.remote_pose.pose.has_video
            if has_video and decoded is not None and who.ssrc not in decoded:
                continue
            x, y, z = who.position(now)
            if not has_video and math.hypot(x - self.x, y - self.y) > self.config.reach.outer:
                continue  # a lurker out of sight, as pruned video would be
            nx, ny, _ = who.remote_pose.pose.facing
            frame = who.frame if has_video else None
            out.append(Sprite(x, y, z - PLANE_BELOW_EYE, PLANE_WIDTH, PLANE_HEIGHT,
                              math.atan2(ny, nx), frame, who.segmented))  # fmt: skip
        for anchor, people in riders.items():
            floor = self._floor_under(anchor)
            frames = [p.frame for p in sorted(people, key=lambda p: p.first_heard)]
            out += cylinder_sprites(self.compiled.world, anchor, now, frames, floor)
        return out

    def _cylinder_for(self, who: Participant) -> int | None:
        """The cylinder of the room a pose-less stream is heard in (else the nearest one)."""
        if self.compiled is None:
            return None
        things = self.compiled.world.things
        cylinders = np.flatnonzero(things["kind"] == ThingKind.CYLINDER)
        if not len(cylinders):
            return None
        room = self._room_of_group(who.group)
        for thing in cylinders.tolist():
            if self.compiled.room_at(float(things["x"][thing]), float(things["y"][thing])) == room:
                return thing
        distance = np.hypot(things["x"][cylinders] - self.x, things["y"][cylinders] - self.y)
        return int(cylinders[int(np.argmin(distance))])

    def _floor_under(self, thing: int) -> float:
        things = self.compiled.world.things
        room = self.compiled.room_at(float(things["x"][thing]), float(things["y"][thing]))
        return float(self.compiled.world.rooms["floor"][room]) if room != NO_INDEX else 0.0

    def draw_map(self, image: np.ndarray, now: float) -> None:
        others = []
        for who in self.table.participants.values():
            if who.remote_pose is not None:
                x, y, _ = who.position(now)
                nx, ny, _ = who.remote_pose.pose.facing
                others.append(MapMarker(x, y, math.atan2(ny, nx), who.label))
        viewer = MapMarker(self.x, self.y, self.yaw, self.config.name)
        draw_map(image, self.compiled, viewer, others, self.rooms_in_reach, self.config.reach.inner)

    def render(self, out: np.ndarray, now: float, interlace_phase: int = -1) -> np.ndarray:
        return self.renderer.render(self.compiled, self.camera(), self.sprites(now), out=out,
                                    interlace_phase=interlace_phase)  # fmt: skip

    # -- events ------------------------------------------------------------------------

    def _log(self, now: float, kind: str, **details) -> None:
        self.events.append(Event(round(now, 3), kind, **details))


def world_digest(world: World) -> str:
    """SHA-256 of what a world is (tables, names, channels, textures), not of how it was
    encoded: two clients that applied the same edits have the same digest."""
    digest = hashlib.sha256()
    for table in (world.vertices, world.walls, world.rooms, world.things):
        digest.update(np.ascontiguousarray(table).tobytes())
    described = (world.room_names, world.textures, world.channels, world.links, world.sources)
    digest.update(repr(described).encode())
    return digest.hexdigest()


def _group(channel: Channel | None) -> str:
    return channel.group if channel else ""


def _bbox_centre(bbox: tuple[float, float, float, float]) -> tuple[float, float]:
    return (bbox[0] + bbox[2]) / 2, (bbox[1] + bbox[3]) / 2


STANDING_PROBES = 4096  # walls tried for a point inside a room: bounded on a hostile world
STANDING_OFFSET = 0.01  # metres off a wall's middle, on the side of the room sought


def _standing_point(
    compiled: CompiledWorld, room: int, fallback: tuple[float, float]
) -> tuple[float, float]:
    """A point just off the middle of one of `room`'s walls, on `room`'s side (a wall's front
    room lies on its right, its back room on its left: a room may be only ever the back of
    its walls), else in front of any room's wall; `fallback` when no probe lands in the room
    it was meant for."""
    front, back = compiled.front, compiled.back
    behind = (back == room) & (front != room)  # room is this wall's back, on its left
    side = np.where(behind, -STANDING_OFFSET, STANDING_OFFSET)
    aimed = np.where(behind, room, front)  # the room each probe is meant to land in
    length = np.maximum(compiled.length, 1e-9)
    px = (compiled.x0 + compiled.x1) / 2 + side * (compiled.y1 - compiled.y0) / length
    py = (compiled.y0 + compiled.y1) / 2 - side * (compiled.x1 - compiled.x0) / length
    own_first = np.argsort(aimed != room, kind="stable")[:STANDING_PROBES]
    for wall in own_first[compiled.length[own_first] > 2 * STANDING_OFFSET]:
        x, y = float(px[wall]), float(py[wall])
        if compiled.room_at(x, y) == aimed[wall]:
            return x, y
    return fallback
