"""The pose payload (position, facing, velocity, room, flags) and DIS-style dead reckoning.

Wire format (big-endian, 48 bytes): version u8 = 1, flags u8, reserved u16 = 0, room id u32,
world version u32, then float32 x y z, nx ny nz, vx vy vz. Time is always passed in (seconds,
any epoch); nothing here reads a clock.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, replace

from protocol.errors import ProtocolError

PAYLOAD_TYPE = 97
"""Dynamic RTP payload type for pose."""
RTP_CLOCK_RATE = 1000
"""Pose RTP timestamps count milliseconds."""
POSE_VERSION = 1
FLAG_SEGMENTED = 0x01
FLAG_LURKER = 0x02
FLAG_HAS_VIDEO = 0x04
_KNOWN_FLAGS = FLAG_SEGMENTED | FLAG_LURKER | FLAG_HAS_VIDEO

POSITION_THRESHOLD_M = 0.1
FACING_THRESHOLD_DEG = 3.0
HEARTBEAT_S = 5.0
TIMEOUT_HEARTBEATS = 2.4

_LAYOUT = struct.Struct(">BBHII9f")
POSE_BYTES = _LAYOUT.size

Vector = tuple[float, float, float]


@dataclass(frozen=True)
class Pose:
    position: Vector
    facing: Vector
    """Unit normal of the participant's video plane, pointing where they look."""
    velocity: Vector = (0.0, 0.0, 0.0)
    room_id: int = 0
    world_version: int = 0
    flags: int = 0

    @property
    def segmented(self) -> bool:
        return bool(self.flags & FLAG_SEGMENTED)

    @property
    def lurker(self) -> bool:
        return bool(self.flags & FLAG_LURKER)

    @property
    def has_video(self) -> bool:
        return bool(self.flags & FLAG_HAS_VIDEO)

    def encode(self) -> bytes:
        if self.flags & ~_KNOWN_FLAGS:
            raise ValueError(f"pose.flags: unknown bits {self.flags & ~_KNOWN_FLAGS:#x}")
        return _LAYOUT.pack(
            POSE_VERSION,
            self.flags,
            0,
            self.room_id,
            self.world_version,
            *self.position,
            *self.facing,
            *self.velocity,
        )


def decode_pose(payload: bytes) -> Pose:
    """Parse a pose payload; ProtocolError on a wrong size, version, flag or non-finite number."""
    if len(payload) != POSE_BYTES:
        raise ProtocolError("pose.length", f"{len(payload)} bytes, expected {POSE_BYTES}")
    version, flags, reserved, room_id, world_version, *numbers = _LAYOUT.unpack(payload)
    if version != POSE_VERSION:
        raise ProtocolError("pose.version", f"version {version}, expected {POSE_VERSION}")
    if flags & ~_KNOWN_FLAGS or reserved:
        raise ProtocolError("pose.flags", f"unknown flag bits {flags:#x}/{reserved:#x}")
    if not all(math.isfinite(n) for n in numbers):
        raise ProtocolError("pose.numbers", "position, facing or velocity is not finite")
    facing = tuple(numbers[3:6])
    if math.hypot(*facing) == 0.0:
        raise ProtocolError("pose.facing", "facing normal is the zero vector")
    return Pose(tuple(numbers[:3]), facing, tuple(numbers[6:]), room_id, world_version, flags)


def extrapolate(pose: Pose, elapsed: float) -> Vector:
    """Dead-reckoned position `elapsed` seconds after `pose` (constant velocity)."""
    return tuple(p + v * elapsed for p, v in zip(pose.position, pose.velocity, strict=True))


def facing_angle_deg(a: Vector, b: Vector) -> float:
    """Angle between two (not necessarily unit) facing vectors, in degrees."""
    norms = math.hypot(*a) * math.hypot(*b)
    if norms == 0.0:
        return 180.0
    cosine = sum(x * y for x, y in zip(a, b, strict=True)) / norms
    return math.degrees(math.acos(max(-1.0, min(1.0, cosine))))


@dataclass(frozen=True)
class SendPolicy:
    """When a sender must send its pose: what receivers dead-reckon has drifted, or heartbeat."""

    position_threshold: float = POSITION_THRESHOLD_M
    facing_threshold_deg: float = FACING_THRESHOLD_DEG
    heartbeat: float = HEARTBEAT_S

    def should_send(
        self, last_sent: Pose | None, sent_at: float, current: Pose, now: float
    ) -> bool:
        if last_sent is None or now - sent_at >= self.heartbeat:
            return True
        if (last_sent.room_id, last_sent.world_version, last_sent.flags) != (
            current.room_id,
            current.world_version,
            current.flags,
        ):
            return True
        predicted = extrapolate(last_sent, now - sent_at)
        error = math.dist(predicted, current.position)
        turned = facing_angle_deg(last_sent.facing, current.facing)
        return error > self.position_threshold or turned > self.facing_threshold_deg


@dataclass(frozen=True)
class RemotePose:
    """A receiver's view of one sender: the last pose heard and when."""

    pose: Pose
    heard_at: float
    heartbeat: float = HEARTBEAT_S

    def position_at(self, now: float) -> Vector:
        return extrapolate(self.pose, now - self.heard_at)

    def timed_out(self, now: float) -> bool:
        """Silent for more than ~2.4 heartbeats: the sender has left or lost connectivity."""
        return now - self.heard_at > TIMEOUT_HEARTBEATS * self.heartbeat

    def heard(self, pose: Pose, now: float) -> RemotePose:
        return replace(self, pose=pose, heard_at=now)
