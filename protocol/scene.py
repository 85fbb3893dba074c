"""Scene messages between scene server and client: manifest, stream frames, signed updates.

- The *manifest* (JSON over HTTP) lists a world's rooms, channels, spawn points and the
  content-addressed chunks (id = lowercase hex SHA-256 of the bytes) that hold its data.
- The *stream* (WebSocket) carries JSON text frames (client: Hello, PoseUpdate; server:
  Progress, Done, Error) and binary frames (server: Chunk, UpdateFrame).
- A *scene update* is a sequenced list of edit operations in a canonical binary encoding,
  signed with Ed25519 by the scene server; on the world's update group it travels as
  fragments of at most `FRAGMENT_PAYLOAD` bytes.

Decoders: `decode_manifest`, `decode_client_frame`, `decode_server_frame`, `decode_update`,
`decode_fragment`; `decode` (bytes) is `decode_server_frame` for binary frames. Every one raises
only ProtocolError (`SignatureError` for a bad signature). Byte layouts in SPEC.md.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import ipaddress
import json
import math
import re
import struct
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from protocol.errors import ProtocolError, check_size

MAX_MANIFEST_BYTES = 16 * 1024 * 1024
MAX_FRAME_JSON_BYTES = 8 * 1024 * 1024  # a Hello listing ~100k cached chunk ids
MAX_CHUNK_BYTES = 16 * 1024 * 1024
MAX_HAVE = 100_000
MAX_UPDATE_BYTES = 64 * 1024
MAX_OPS = 1024
MAX_STRING_BYTES = 255
MAX_URL_BYTES = 2048
FRAGMENT_PAYLOAD = 1200
MAX_FRAGMENTS = math.ceil(MAX_UPDATE_BYTES / FRAGMENT_PAYLOAD)
SIGNATURE_BYTES = 64
MANIFEST_FORMAT = 2
MAX_LEVELS = 16  # mip levels 0..15

_CHUNK_ID = re.compile(r"[0-9a-f]{64}")
_WORLD_ID = re.compile(r"[a-z0-9][a-z0-9._-]{0,63}")
_KEY_HEX = re.compile(r"[0-9a-f]{64}")


class SignatureError(ProtocolError):
    """The bytes parse, but the scene server's signature over them does not verify."""


# --- identifiers -------------------------------------------------------------------------


def chunk_id(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def check_chunk_id(text: object, where: str = "scene.chunk_id") -> str:
    """Exactly 64 lowercase hex digits, so an id is safe as a file or URL path segment."""
    if not isinstance(text, str) or not _CHUNK_ID.fullmatch(text):
        raise ProtocolError(where, f"{str(text)[:80]!r} is not 64 lowercase hex digits")
    return text


def check_world_id(text: object, where: str = "scene.world") -> str:
    if not isinstance(text, str) or not _WORLD_ID.fullmatch(text):
        raise ProtocolError(
            where, f"{str(text)[:80]!r} is not a world id ([a-z0-9][a-z0-9._-]{{0,63}})"
        )
    return text


def public_key_hex(key: Ed25519PublicKey) -> str:
    return key.public_bytes_raw().hex()


def public_key_from_hex(text: str) -> Ed25519PublicKey:
    if not _KEY_HEX.fullmatch(text):
        raise ProtocolError("scene.server_key", "an Ed25519 public key is 64 lowercase hex digits")
    try:
        return Ed25519PublicKey.from_public_bytes(bytes.fromhex(text))
    except ValueError as error:
        raise ProtocolError("scene.server_key", str(error)) from None


def _check_range(where: str, value: object, low: int, high: int) -> int:
    if type(value) is not int or not low <= value <= high:
        raise ProtocolError(where, f"{value!r} is not an integer in {low}..{high}")
    return value


def _check_finite(where: str, value: object) -> float:
    if type(value) not in (int, float) or not math.isfinite(value):
        raise ProtocolError(where, f"{value!r} is not a finite number")
    return float(value)


def _check_string(where: str, value: object, limit: int = MAX_STRING_BYTES) -> str:
    if not isinstance(value, str) or not value.isprintable():  # also refuses lone surrogates
        raise ProtocolError(where, "expected printable text")
    if len(value.encode()) > limit:
        raise ProtocolError(where, f"text of {len(value.encode())} UTF-8 bytes, at most {limit}")
    return value


# --- manifest ----------------------------------------------------------------------------


class ChunkKind(enum.IntEnum):
    """What a chunk holds; the value is its code in binary frames, the name its JSON form."""

    ROOM = 1  # one room's geometry (walls, vertices, things)
    TEXTURE_MIP = 2  # one mip level of one texture
    EXHIBIT = 3  # an exhibit's image
    WORLD = 4  # world-wide tables: texture names, channels, links

    @property
    def json_name(self) -> str:
        return self.name.lower().replace("_", "-")

    @classmethod
    def from_json(cls, name: object) -> ChunkKind:
        for kind in cls:
            if kind.json_name == name:
                return kind
        raise ProtocolError("scene.chunk.kind", f"unknown chunk kind {str(name)[:40]!r}")


@dataclass(frozen=True)
class ChunkRef:
    id: str
    size: int
    kind: ChunkKind
    name: str = ""  # what it is of: room or texture name
    level: int = 0  # mip level, 0 = full size

    def __post_init__(self) -> None:
        check_chunk_id(self.id)
        _check_range("scene.chunk.size", self.size, 0, MAX_CHUNK_BYTES)
        _check_range("scene.chunk.level", self.level, 0, MAX_LEVELS - 1)
        _check_string("scene.chunk.name", self.name)
        if not isinstance(self.kind, ChunkKind):
            raise ProtocolError("scene.chunk.kind", f"{self.kind!r} is not a ChunkKind")


def _is_multicast_group(text: str) -> bool:
    """An IPv4 multicast group in canonical dotted form?"""
    try:
        address = ipaddress.IPv4Address(text)
    except ValueError:
        return False
    return address.is_multicast and str(address) == text


@dataclass(frozen=True)
class ChannelRef:
    group: str
    port: int  # even; RTP sessions on port, port+2, port+4, RTCP one above each

    def __post_init__(self) -> None:
        if not _is_multicast_group(self.group):
            raise ProtocolError(
                "scene.channel.group", f"{self.group!r} is not an IPv4 multicast group"
            )
        _check_range("scene.channel.port", self.port, 1024, 65530)
        if self.port % 2:
            raise ProtocolError("scene.channel.port", f"{self.port} is odd; RTP ports are even")


@dataclass(frozen=True)
class RoomEntry:
    name: str
    bbox: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax in metres
    portals: tuple[int, ...]  # indices of the rooms this one opens into
    channel: ChannelRef
    # Indices, not ids: a room names its chunks by place in Manifest.chunks and its textures by
    # place in Manifest.textures, so a big world's manifest does not repeat 64-digit ids
    # (Freedoom MAP12's 1,661 rooms name 44k chunks: 3.2 MB of ids, 0.54 MB gzipped).
    chunks: tuple[int, ...]  # its geometry and exhibits
    textures: tuple[int, ...] = ()  # the textures its surfaces show

    def __post_init__(self) -> None:
        _check_string("scene.room.name", self.name)
        xmin, ymin, xmax, ymax = (_check_finite("scene.room.bbox", v) for v in self.bbox)
        if xmin > xmax or ymin > ymax:
            raise ProtocolError("scene.room.bbox", f"{self.bbox} has min above max")


@dataclass(frozen=True)
class TextureEntry:
    name: str
    levels: tuple[int, ...]  # indices into Manifest.chunks of its mip levels, coarse to fine

    def __post_init__(self) -> None:
        _check_string("scene.texture.name", self.name)
        if len(self.levels) > MAX_LEVELS:
            raise ProtocolError("scene.texture.levels", f"more than {MAX_LEVELS} mip levels")


@dataclass(frozen=True)
class SpawnPoint:
    x: float
    y: float
    z: float
    yaw: float
    room: int

    def __post_init__(self) -> None:
        for name in ("x", "y", "z", "yaw"):
            _check_finite(f"scene.spawn.{name}", getattr(self, name))


@dataclass(frozen=True)
class FederationLink:
    """A LINK wall of `room`: walking through it leads to the room at `url`, a room of a world
    on another scene server."""

    wall: int
    room: int
    url: str

    def __post_init__(self) -> None:
        _check_range("scene.link.wall", self.wall, 0, 2**31 - 1)
        _check_range("scene.link.room", self.room, 0, 2**31 - 1)
        _check_string("scene.link.url", self.url, MAX_URL_BYTES)


@dataclass(frozen=True)
class Manifest:
    world: str
    version: int
    rooms: tuple[RoomEntry, ...]
    spawns: tuple[SpawnPoint, ...]
    chunks: tuple[ChunkRef, ...]
    server_key: str  # Ed25519 public key, raw 32 bytes as hex
    update_group: ChannelRef
    links: tuple[FederationLink, ...] = ()
    textures: tuple[TextureEntry, ...] = ()

    def __post_init__(self) -> None:
        check_world_id(self.world)
        _check_range("scene.manifest.version", self.version, 0, 2**63 - 1)
        public_key_from_hex(self.server_key)
        if len({chunk.id for chunk in self.chunks}) != len(self.chunks):
            raise ProtocolError("scene.manifest.chunks", "a chunk id is listed twice")
        last_chunk, last_room = len(self.chunks) - 1, len(self.rooms) - 1
        for index, room in enumerate(self.rooms):
            where = f"scene.manifest.rooms[{index}]"
            for chunk in room.chunks:
                _check_range(f"{where}.chunks", chunk, 0, last_chunk)
            for texture in room.textures:
                _check_range(f"{where}.textures", texture, 0, len(self.textures) - 1)
            for portal in room.portals:
                _check_range(f"{where}.portals", portal, 0, last_room)
        for index, texture in enumerate(self.textures):
            for chunk in texture.levels:
                _check_range(f"scene.manifest.textures[{index}].levels", chunk, 0, last_chunk)
                if self.chunks[chunk].kind != ChunkKind.TEXTURE_MIP:
                    raise ProtocolError(
                        f"scene.manifest.textures[{index}]", "names a chunk that is no mip level"
                    )
        for spawn in self.spawns:
            _check_range("scene.manifest.spawns.room", spawn.room, 0, last_room)
        for link in self.links:
            _check_range("scene.manifest.links.room", link.room, 0, last_room)

    def room_chunks(self, room: int) -> tuple[ChunkRef, ...]:
        """Everything that shows `room`: its geometry and exhibits, then every mip level of
        every texture it shows, coarse to fine."""
        entry = self.rooms[room]
        levels = (c for t in entry.textures for c in self.textures[t].levels)
        return tuple(self.chunks[c] for c in (*entry.chunks, *levels))

    def room_geometry(self, room: int) -> ChunkRef | None:
        kinds = (self.chunks[c] for c in self.rooms[room].chunks)
        return next((c for c in kinds if c.kind == ChunkKind.ROOM), None)


def _channel_json(channel: ChannelRef) -> dict[str, Any]:
    return {"group": channel.group, "port": channel.port}


def _chunk_json(chunk: ChunkRef) -> dict[str, Any]:
    return {
        "id": chunk.id, "size": chunk.size, "kind": chunk.kind.json_name,
        "name": chunk.name, "level": chunk.level,
    }  # fmt: skip


def manifest_json(manifest: Manifest) -> dict[str, Any]:
    return {
        "format": MANIFEST_FORMAT,
        "world": manifest.world,
        "version": manifest.version,
        "rooms": [
            {
                "name": room.name,
                "bbox": list(room.bbox),
                "portals": list(room.portals),
                "channel": _channel_json(room.channel),
                "chunks": list(room.chunks),
                "textures": list(room.textures),
            }
            for room in manifest.rooms
        ],
        "textures": [{"name": t.name, "levels": list(t.levels)} for t in manifest.textures],
        "spawns": [dataclasses.asdict(spawn) for spawn in manifest.spawns],
        "chunks": [_chunk_json(chunk) for chunk in manifest.chunks],
        "server_key": manifest.server_key,
        "update_group": _channel_json(manifest.update_group),
        "links": [dataclasses.asdict(link) for link in manifest.links],
    }


def _dump(value: dict[str, Any]) -> str:
    return json.dumps(value, separators=(",", ":"), sort_keys=True, allow_nan=False)


def encode_manifest(manifest: Manifest) -> bytes:
    return _dump(manifest_json(manifest)).encode()


# strict JSON reading: exact key sets, exact types


def _reject_constant(name: str) -> None:
    raise ProtocolError("scene.json", f"{name} is not JSON")


def _load_json(data: bytes | str, where: str, limit: int) -> dict[str, Any]:
    check_size(where, data, 2, limit)
    try:
        value = json.loads(data, parse_constant=_reject_constant)
    except ProtocolError:
        raise
    except (ValueError, RecursionError) as error:  # JSONDecodeError, bad UTF-8, huge ints
        raise ProtocolError(where, f"not JSON: {str(error)[:120]}") from None
    return _object(where, value)


def _object(where: str, value: object, keys: tuple[str, ...] | None = None) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ProtocolError(where, "expected a JSON object")
    if keys is not None and set(value) != set(keys):
        missing, extra = set(keys) - set(value), set(value) - set(keys)
        raise ProtocolError(
            where, f"missing keys {sorted(missing)}, unknown keys {sorted(extra)[:5]}"
        )
    return value


def _array(where: str, value: object, limit: int) -> list[Any]:
    if not isinstance(value, list) or len(value) > limit:
        raise ProtocolError(where, f"expected a JSON array of at most {limit} items")
    return value


def _built(where: str, build: Callable[[], Any]) -> Any:
    """Run a constructor on decoded values; its type errors become ProtocolError."""
    try:
        return build()
    except ProtocolError:
        raise
    except (TypeError, ValueError) as error:
        raise ProtocolError(where, str(error)[:200]) from None


def _channel_from(where: str, value: object) -> ChannelRef:
    channel = _object(where, value, ("group", "port"))
    if not isinstance(channel["group"], str):
        raise ProtocolError(where, "group must be a string")
    return ChannelRef(channel["group"], _check_range(where, channel["port"], 0, 65535))


def _room_from(value: object) -> RoomEntry:
    where = "scene.manifest.rooms"
    room = _object(where, value, ("name", "bbox", "portals", "channel", "chunks", "textures"))
    bbox = tuple(_array(f"{where}.bbox", room["bbox"], 4))
    if len(bbox) != 4:
        raise ProtocolError(f"{where}.bbox", "expected [xmin, ymin, xmax, ymax]")
    return RoomEntry(
        room["name"],
        bbox,
        tuple(_array(f"{where}.portals", room["portals"], 65536)),
        _channel_from(f"{where}.channel", room["channel"]),
        tuple(_array(f"{where}.chunks", room["chunks"], MAX_HAVE)),
        tuple(_array(f"{where}.textures", room["textures"], 65536)),
    )


def _texture_from(value: object) -> TextureEntry:
    where = "scene.manifest.textures"
    texture = _object(where, value, ("name", "levels"))
    levels = tuple(_array(f"{where}.levels", texture["levels"], MAX_LEVELS))
    return _built(where, lambda: TextureEntry(texture["name"], levels))


def _spawn_from(value: object) -> SpawnPoint:
    return SpawnPoint(**_object("scene.manifest.spawns", value, ("x", "y", "z", "yaw", "room")))


def _chunk_from(value: object) -> ChunkRef:
    where = "scene.chunk"
    chunk = _object(where, value, ("id", "size", "kind", "name", "level"))
    kind = ChunkKind.from_json(chunk["kind"])
    return ChunkRef(chunk["id"], chunk["size"], kind, chunk["name"], chunk["level"])


def _link_from(value: object) -> FederationLink:
    where = "scene.manifest.links"
    link = _object(where, value, ("wall", "room", "url"))
    return _built(where, lambda: FederationLink(link["wall"], link["room"], link["url"]))


def decode_manifest(data: bytes) -> Manifest:
    where = "scene.manifest"
    keys = ("format", "world", "version", "rooms", "spawns", "chunks", "server_key",
            "update_group", "links", "textures")  # fmt: skip
    manifest = _object(where, _load_json(data, where, MAX_MANIFEST_BYTES), keys)
    _check_range(f"{where}.format", manifest["format"], MANIFEST_FORMAT, MANIFEST_FORMAT)
    if not isinstance(manifest["server_key"], str):
        raise ProtocolError(f"{where}.server_key", "expected a hex string")
    return Manifest(
        check_world_id(manifest["world"]),
        _check_range(f"{where}.version", manifest["version"], 0, 2**63 - 1),
        tuple(_room_from(r) for r in _array(f"{where}.rooms", manifest["rooms"], 65536)),
        tuple(_spawn_from(s) for s in _array(f"{where}.spawns", manifest["spawns"], 65536)),
        tuple(_chunk_from(c) for c in _array(f"{where}.chunks", manifest["chunks"], 1_000_000)),
        manifest["server_key"],
        _channel_from(f"{where}.update_group", manifest["update_group"]),
        tuple(_link_from(k) for k in _array(f"{where}.links", manifest["links"], 65536)),
        tuple(_texture_from(t) for t in _array(f"{where}.textures", manifest["textures"], 65536)),
    )


# --- stream frames -----------------------------------------------------------------------


@dataclass(frozen=True)
class Hello:
    """Client, first frame: which world, and the chunks it already has cached."""

    world: str
    have: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        check_world_id(self.world)
        if len(self.have) > MAX_HAVE:
            raise ProtocolError("scene.hello.have", f"{len(self.have)} ids, at most {MAX_HAVE}")
        for chunk in self.have:
            check_chunk_id(chunk, "scene.hello.have")


@dataclass(frozen=True)
class PoseUpdate:
    """Client: where it stands and looks, so the server can send what is in view first."""

    x: float
    y: float
    z: float
    yaw: float  # radians, 0 = +x, counter-clockwise
    fov: float  # horizontal field of view, radians
    room: int = -1  # room index, -1 if unknown

    def __post_init__(self) -> None:
        for name in ("x", "y", "z", "yaw", "fov"):
            _check_finite(f"scene.pose.{name}", getattr(self, name))
        if not 0 < self.fov < 2 * math.pi:
            raise ProtocolError("scene.pose.fov", f"{self.fov} is not in (0, 2*pi)")
        _check_range("scene.pose.room", self.room, -1, 2**31)


@dataclass(frozen=True)
class Progress:
    chunks_sent: int
    chunks_total: int
    bytes_sent: int
    bytes_total: int

    def __post_init__(self) -> None:
        _check_range("scene.progress.chunks_total", self.chunks_total, 0, 2**63)
        _check_range("scene.progress.bytes_total", self.bytes_total, 0, 2**63)
        _check_range("scene.progress.chunks_sent", self.chunks_sent, 0, self.chunks_total)
        _check_range("scene.progress.bytes_sent", self.bytes_sent, 0, self.bytes_total)


@dataclass(frozen=True)
class Done:
    """Server: every chunk of world version `version` has been sent; updates follow."""

    version: int

    def __post_init__(self) -> None:
        _check_range("scene.done.version", self.version, 0, 2**63 - 1)


@dataclass(frozen=True)
class Error:
    message: str

    def __post_init__(self) -> None:
        _check_string("scene.error.message", self.message, 4096)


@dataclass(frozen=True)
class Chunk:
    ref: ChunkRef
    data: bytes

    def __post_init__(self) -> None:
        if len(self.data) != self.ref.size or chunk_id(self.data) != self.ref.id:
            raise ProtocolError("scene.chunk", f"bytes do not match chunk {self.ref.id[:12]}...")


@dataclass(frozen=True)
class UpdateFrame:
    """Server: a signed scene update (verify with `decode_update` and the manifest's key)."""

    signed: bytes


ClientMessage = Hello | PoseUpdate
ServerMessage = Progress | Done | Error | Chunk | UpdateFrame

_TEXT_TYPES: dict[str, type] = {
    "hello": Hello, "pose": PoseUpdate, "progress": Progress, "done": Done, "error": Error,
}  # fmt: skip
_FRAME_CHUNK, _FRAME_UPDATE = 1, 2
_CHUNK_HEADER = struct.Struct("!BBBB32sI")  # frame type, kind, level, name length, sha256, size


def encode_text_frame(message: Hello | PoseUpdate | Progress | Done | Error) -> str:
    name = next(key for key, cls in _TEXT_TYPES.items() if isinstance(message, cls))
    body = dataclasses.asdict(message)
    if isinstance(message, Hello):
        body["have"] = list(message.have)
    return _dump({"type": name, **body})


def encode_binary_frame(message: Chunk | UpdateFrame) -> bytes:
    if isinstance(message, UpdateFrame):
        return bytes([_FRAME_UPDATE]) + message.signed
    ref = message.ref
    name = ref.name.encode()
    header = _CHUNK_HEADER.pack(
        _FRAME_CHUNK, ref.kind, ref.level, len(name), bytes.fromhex(ref.id), ref.size
    )
    return header + name + message.data


def _decode_text_frame(text: str, allowed: tuple[type, ...]) -> Any:
    where = "scene.frame"
    frame = _load_json(text, where, MAX_FRAME_JSON_BYTES)
    kind = frame.get("type")
    cls = _TEXT_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None or cls not in allowed:
        raise ProtocolError(where, f"unexpected message type {str(frame.get('type'))[:40]!r}")
    names = tuple(f.name for f in dataclasses.fields(cls))
    body = _object(
        f"{where}.{frame['type']}", {k: v for k, v in frame.items() if k != "type"}, names
    )
    if cls is Hello:
        have = _array("scene.hello.have", body["have"], MAX_HAVE)
        body["have"] = tuple(check_chunk_id(c, "scene.hello.have") for c in have)
    return _built(where, lambda: cls(**body))


def decode_client_frame(frame: str | bytes) -> ClientMessage:
    """A WebSocket frame from a client: text only."""
    if not isinstance(frame, str):
        raise ProtocolError("scene.frame", "clients send text frames only")
    return _decode_text_frame(frame, (Hello, PoseUpdate))


def decode_server_frame(frame: str | bytes) -> ServerMessage:
    """A WebSocket frame from the server: str for a text frame, bytes for a binary one."""
    if isinstance(frame, str):
        return _decode_text_frame(frame, (Progress, Done, Error))
    check_size("scene.frame", frame, 1, _CHUNK_HEADER.size + MAX_STRING_BYTES + MAX_CHUNK_BYTES)
    if frame[0] == _FRAME_UPDATE:
        return UpdateFrame(frame[1:])
    if frame[0] != _FRAME_CHUNK:
        raise ProtocolError("scene.frame", f"unknown binary frame type {frame[0]}")
    check_size("scene.frame.chunk", frame, _CHUNK_HEADER.size, len(frame))
    _, kind, level, name_length, digest, size = _CHUNK_HEADER.unpack_from(frame)
    name_end = _CHUNK_HEADER.size + name_length
    if len(frame) < name_end:
        raise ProtocolError("scene.frame.chunk", "truncated in the chunk name")
    try:
        name = frame[_CHUNK_HEADER.size : name_end].decode("utf-8")
        chunk_kind = ChunkKind(kind)
    except ValueError as error:  # UnicodeDecodeError too
        raise ProtocolError("scene.frame.chunk", f"bad kind or name: {error}") from None
    ref = ChunkRef(digest.hex(), size, chunk_kind, name, level)
    return Chunk(ref, frame[name_end:])


decode = decode_server_frame


# --- edit operations ---------------------------------------------------------------------

# Field codecs: u32 index, i32 index or -1, u16, u8, f64, short string, IPv4 group.
_CODECS: dict[str, struct.Struct] = {
    "I": struct.Struct("!I"), "i": struct.Struct("!i"), "H": struct.Struct("!H"),
    "B": struct.Struct("!B"), "d": struct.Struct("!d"), "g": struct.Struct("!4s"),
}  # fmt: skip
_INT_RANGES = {"I": (0, 2**32 - 1), "i": (-1, 2**31 - 1), "H": (0, 65535), "B": (0, 1)}


@dataclass(frozen=True)
class Op:
    """An edit; `layout` gives each field's codec, in field order (see `_CODECS`, s = text)."""

    opcode: ClassVar[int]
    layout: ClassVar[str]

    def __post_init__(self) -> None:
        where = f"scene.op.{type(self).__name__}"
        for spec, item in zip(self.layout, dataclasses.fields(self), strict=True):
            value = getattr(self, item.name)
            if spec == "d":
                _check_finite(f"{where}.{item.name}", value)
            elif spec == "s":
                _check_string(f"{where}.{item.name}", value)
            elif spec == "g":
                ChannelRef(value, 1024)
            else:
                _check_range(f"{where}.{item.name}", value, *_INT_RANGES[spec])


@dataclass(frozen=True)
class AddWall(Op):
    opcode, layout = 1, "IddddiHs"
    room: int
    x0: float
    y0: float
    x1: float
    y1: float
    back: int  # room behind (a portal), -1 for a solid wall
    flags: int  # worlds.model.WallFlag bits
    texture: str  # middle texture of the front side


@dataclass(frozen=True)
class MoveWall(Op):
    opcode, layout = 2, "Idddd"
    wall: int
    x0: float
    y0: float
    x1: float
    y1: float


@dataclass(frozen=True)
class DeleteWall(Op):
    opcode, layout = 3, "I"
    wall: int


@dataclass(frozen=True)
class SetWallTextures(Op):
    opcode, layout = 4, "IBsss"
    wall: int
    side: int  # 0 front, 1 back
    upper: str
    middle: str
    lower: str


@dataclass(frozen=True)
class SetFlatTextures(Op):
    opcode, layout = 5, "Iss"
    room: int
    floor: str
    ceiling: str


@dataclass(frozen=True)
class AddRoom(Op):
    opcode, layout = 6, "sddssd"
    name: str
    floor: float
    ceiling: float
    floor_texture: str
    ceiling_texture: str
    light: float


@dataclass(frozen=True)
class RemoveRoom(Op):
    opcode, layout = 7, "I"
    room: int


@dataclass(frozen=True)
class SetHeights(Op):
    opcode, layout = 8, "Idd"
    room: int
    floor: float
    ceiling: float


@dataclass(frozen=True)
class AddExhibit(Op):
    opcode, layout = 9, "dddddds"
    x: float
    y: float
    z: float
    angle: float
    width: float
    height: float
    source: str  # image texture name or video source


@dataclass(frozen=True)
class MoveExhibit(Op):
    opcode, layout = 10, "Idddd"
    thing: int
    x: float
    y: float
    z: float
    angle: float


@dataclass(frozen=True)
class RemoveExhibit(Op):
    opcode, layout = 11, "I"
    thing: int


@dataclass(frozen=True)
class SetChannel(Op):
    opcode, layout = 12, "IgH"
    room: int
    group: str
    port: int

    def __post_init__(self) -> None:
        super().__post_init__()
        ChannelRef(self.group, self.port)


OPS: dict[int, type[Op]] = {
    cls.opcode: cls
    for cls in (
        AddWall, MoveWall, DeleteWall, SetWallTextures, SetFlatTextures, AddRoom, RemoveRoom,
        SetHeights, AddExhibit, MoveExhibit, RemoveExhibit, SetChannel,
    )
}  # fmt: skip


def _encode_op(op: Op) -> bytes:
    parts = [bytes([op.opcode])]
    for spec, item in zip(op.layout, dataclasses.fields(op), strict=True):
        value = getattr(op, item.name)
        if spec == "s":
            raw = value.encode()
            parts += [bytes([len(raw)]), raw]
        elif spec == "g":
            parts.append(ipaddress.IPv4Address(value).packed)
        else:
            parts.append(_CODECS[spec].pack(value))
    return b"".join(parts)


@dataclass
class _Reader:
    data: bytes
    where: str
    offset: int = 0

    def take(self, count: int) -> bytes:
        if self.offset + count > len(self.data):
            raise ProtocolError(self.where, f"truncated at byte {self.offset}, need {count} more")
        chunk = self.data[self.offset : self.offset + count]
        self.offset += count
        return chunk

    def value(self, codec: struct.Struct) -> Any:
        return codec.unpack(self.take(codec.size))[0]

    def text(self) -> str:
        raw = self.take(self.take(1)[0])
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise ProtocolError(
                self.where, f"text at byte {self.offset - len(raw)} is not UTF-8"
            ) from None


def _decode_op(reader: _Reader) -> Op:
    opcode = reader.take(1)[0]
    cls = OPS.get(opcode)
    if cls is None:
        raise ProtocolError(reader.where, f"unknown opcode {opcode}")
    values: list[Any] = []
    for spec in cls.layout:
        if spec == "s":
            values.append(reader.text())
        elif spec == "g":
            values.append(str(ipaddress.IPv4Address(reader.take(4))))
        else:
            values.append(reader.value(_CODECS[spec]))
    return cls(*values)


# --- signed updates ----------------------------------------------------------------------

UPDATE_MAGIC = b"CUSU"
UPDATE_VERSION = 1
_UPDATE_HEAD = struct.Struct("!4sB")  # magic, format version
_UPDATE_SEQUENCE = struct.Struct("!QQH")  # seq, world version, op count


@dataclass(frozen=True)
class SceneUpdate:
    world: str
    seq: int  # per world, from 1, no gaps: receivers repair gaps from the server
    version: int  # the world version this update produces
    ops: tuple[Op, ...]

    def __post_init__(self) -> None:
        check_world_id(self.world)
        _check_range("scene.update.seq", self.seq, 0, 2**64 - 1)
        _check_range("scene.update.version", self.version, 0, 2**64 - 1)
        if len(self.ops) > MAX_OPS:
            raise ProtocolError("scene.update.ops", f"{len(self.ops)} ops, at most {MAX_OPS}")


def canonical_update_bytes(update: SceneUpdate) -> bytes:
    """The exact bytes the signature covers."""
    world = update.world.encode()
    head = _UPDATE_HEAD.pack(UPDATE_MAGIC, UPDATE_VERSION) + bytes([len(world)]) + world
    counts = _UPDATE_SEQUENCE.pack(update.seq, update.version, len(update.ops))
    return head + counts + b"".join(_encode_op(op) for op in update.ops)


def encode_update(update: SceneUpdate, key: Ed25519PrivateKey) -> bytes:
    body = canonical_update_bytes(update)
    if len(body) + SIGNATURE_BYTES > MAX_UPDATE_BYTES:
        raise ValueError(f"update of {len(body)} bytes; split it, at most {MAX_UPDATE_BYTES}")
    return body + key.sign(body)


def decode_update(data: bytes, key: Ed25519PublicKey) -> SceneUpdate:
    """Verify the server's signature, then parse; raises SignatureError or ProtocolError."""
    where = "scene.update"
    check_size(where, data, _UPDATE_HEAD.size + 2 + _UPDATE_SEQUENCE.size + SIGNATURE_BYTES,
               MAX_UPDATE_BYTES)  # fmt: skip
    body, signature = data[:-SIGNATURE_BYTES], data[-SIGNATURE_BYTES:]
    try:
        key.verify(signature, body)
    except InvalidSignature:
        raise SignatureError(where, "signature does not verify with the server key") from None
    reader = _Reader(body, where)
    magic, version = _UPDATE_HEAD.unpack(reader.take(_UPDATE_HEAD.size))
    if magic != UPDATE_MAGIC or version != UPDATE_VERSION:
        raise ProtocolError(
            where, f"magic {magic!r} version {version}, expected {UPDATE_MAGIC!r} 1"
        )
    world = check_world_id(reader.text())
    seq, world_version, count = _UPDATE_SEQUENCE.unpack(reader.take(_UPDATE_SEQUENCE.size))
    if count > MAX_OPS:
        raise ProtocolError(where, f"{count} ops, at most {MAX_OPS}")
    ops = tuple(_decode_op(reader) for _ in range(count))
    if reader.offset != len(body):
        raise ProtocolError(where, f"{len(body) - reader.offset} bytes after the last op")
    return SceneUpdate(world, seq, world_version, ops)


# --- multicast fragments -----------------------------------------------------------------

FRAGMENT_MAGIC = b"CUSF"
_FRAGMENT_HEADER = struct.Struct("!4sBBQHH")  # magic, version, reserved, seq, index, count


@dataclass(frozen=True)
class Fragment:
    seq: int
    index: int
    count: int
    payload: bytes


def fragment_update(signed: bytes, seq: int) -> list[bytes]:
    """Datagrams for the update group: every fragment but the last is FRAGMENT_PAYLOAD bytes."""
    pieces = [signed[i : i + FRAGMENT_PAYLOAD] for i in range(0, len(signed), FRAGMENT_PAYLOAD)]
    return [
        _FRAGMENT_HEADER.pack(FRAGMENT_MAGIC, 1, 0, seq, index, len(pieces)) + piece
        for index, piece in enumerate(pieces)
    ]


def decode_fragment(data: bytes) -> Fragment:
    where = "scene.fragment"
    check_size(where, data, _FRAGMENT_HEADER.size + 1, _FRAGMENT_HEADER.size + FRAGMENT_PAYLOAD)
    magic, version, reserved, seq, index, count = _FRAGMENT_HEADER.unpack_from(data)
    if magic != FRAGMENT_MAGIC or version != 1 or reserved != 0:
        raise ProtocolError(
            where, f"magic {magic!r} version {version}, expected {FRAGMENT_MAGIC!r} 1"
        )
    if not 0 <= index < count <= MAX_FRAGMENTS:
        raise ProtocolError(
            where, f"fragment {index} of {count}, at most {MAX_FRAGMENTS} fragments"
        )
    payload = data[_FRAGMENT_HEADER.size :]
    if index < count - 1 and len(payload) != FRAGMENT_PAYLOAD:
        raise ProtocolError(
            where, f"fragment {index} of {count} holds {len(payload)} bytes, not full"
        )
    return Fragment(seq, index, count, payload)


class UpdateReassembler:
    """Joins fragments into signed updates, holding at most `max_pending` partial ones."""

    def __init__(self, max_pending: int = 8) -> None:
        self.max_pending = max_pending
        self._pending: OrderedDict[int, dict[int, Fragment]] = OrderedDict()

    def add(self, datagram: bytes) -> bytes | None:
        """The whole signed update once its last fragment arrives, else None."""
        fragment = decode_fragment(datagram)
        pieces = self._pending.setdefault(fragment.seq, {})
        if pieces and next(iter(pieces.values())).count != fragment.count:
            del self._pending[fragment.seq]
            raise ProtocolError(
                "scene.fragment", f"update {fragment.seq}: fragment counts disagree"
            )
        pieces[fragment.index] = fragment
        if len(pieces) == fragment.count:
            del self._pending[fragment.seq]
            return b"".join(pieces[i].payload for i in range(fragment.count))
        while len(self._pending) > self.max_pending:
            self._pending.popitem(last=False)
        return None
