"""Server configuration: command-line flags, or a TOML file standing in for them.

Embedded defaults serve the worlds in a directory from an SQLite file with loopback multicast,
so `cuvr-scene-server --worlds DIR` is a complete working server.
"""

from __future__ import annotations

import ipaddress
import math
import tomllib
import typing
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from scene_server.allocation import (
    DEFAULT_NETWORK,
    DEFAULT_ROOM_PORT,
    DEFAULT_UPDATE_PORT,
    AllocationPolicy,
)

ROLES = ("visitor", "editor", "owner")
# What a setting of each type must be, in the words of the message that refuses it.
KIND_OF = {int: "a whole number", float: "a number", bool: "true or false", str: "a string"}


class ConfigError(Exception):
    """A configuration value is missing or wrong; the message says which and how to fix it."""


@dataclass(frozen=True)
class TokenGrant:
    """A bearer token's role on the worlds it names ("*" for all)."""

    token: str
    role: str
    worlds: tuple[str, ...] = ("*",)

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ConfigError(f"token role {self.role!r} is not one of {ROLES}")

    def role_for(self, world_id: str) -> str | None:
        return self.role if "*" in self.worlds or world_id in self.worlds else None


@dataclass(frozen=True)
class Limits:
    max_body_bytes: int = 256 * 1024
    max_upload_bytes: int = 64 * 1024 * 1024  # a world file sent to PUT /worlds/{id}
    max_texture_side: int = 4096
    max_texture_pixels: int = 4096 * 4096
    max_connections: int = 2048
    max_connections_per_peer: int = 256  # one address cannot take every slot
    requests_per_second: float = 200.0
    request_burst: float = 400.0
    max_repair_gap: int = 1000  # a client further behind is sent a fresh manifest
    first_frame_seconds: float = 10.0  # a stream's wait for its Hello or first pose

    def __post_init__(self) -> None:
        check_types(self, "[limits] ")
        for setting in fields(self):
            value = getattr(self, setting.name)
            if setting.name == "max_repair_gap" and value < 0:  # 0: always a fresh manifest
                raise ConfigError(f"[limits] max_repair_gap = {value} must be 0 or more")
            if setting.name != "max_repair_gap" and not 0 < value < math.inf:
                raise ConfigError(f"[limits] {setting.name} = {value!r} must be above 0")


@dataclass(frozen=True)
class ServerConfig:
    worlds_dir: Path
    state_path: Path = Path("state.sqlite")
    host: str = "127.0.0.1"
    port: int = 8700
    mcast_interface: str = "127.0.0.1"
    mcast_ttl: int = 1
    network: ipaddress.IPv4Network = DEFAULT_NETWORK
    room_port: int = DEFAULT_ROOM_PORT
    update_port: int = DEFAULT_UPDATE_PORT
    # Seconds a freed group waits before it is given out again: long enough for clients still
    # on it to hear that their room moved (by multicast, or repair on their next request).
    mcast_quarantine: float = 60.0
    throttle_bytes_per_second: float = 0.0  # pace every stream and download (benchmarks)
    compact_every: int = 200  # edits between USD snapshots
    sap: bool = False
    sap_interval: float = 30.0  # seconds between announcements of every room
    shutdown_seconds: float = 5.0  # how long SIGTERM waits for requests in flight
    tokens: tuple[TokenGrant, ...] = ()
    limits: Limits = field(default_factory=Limits)

    def __post_init__(self) -> None:
        check_types(self, "")
        for name, top in (("port", 65535), ("room_port", 65535), ("update_port", 65535),
                          ("mcast_ttl", 255)):  # fmt: skip
            if not 0 <= getattr(self, name) <= top:
                raise ConfigError(f"{name} = {getattr(self, name)} is outside 0..{top}")
        if self.compact_every < 1:
            raise ConfigError(f"compact_every = {self.compact_every} must be 1 or more")
        for name in ("sap_interval", "shutdown_seconds"):
            if not 0 < getattr(self, name) < math.inf:
                raise ConfigError(f"{name} = {getattr(self, name)} must be above 0 seconds")
        throttle = self.throttle_bytes_per_second
        if not _non_negative(throttle):
            raise ConfigError(f"throttle {throttle!r} is not 0 (off) or a number of bytes/s")
        if not _non_negative(self.mcast_quarantine):
            raise ConfigError(f"multicast quarantine {self.mcast_quarantine!r} is not 0 (off) "
                              "or a number of seconds")  # fmt: skip
        try:
            ipaddress.IPv4Address(self.mcast_interface)
        except ValueError:
            address = self.mcast_interface
            raise ConfigError(f"multicast interface {address!r} is not an IPv4 address "
                              "(give this machine's, e.g. 127.0.0.1)") from None  # fmt: skip

    @property
    def allocation_policy(self) -> AllocationPolicy:
        return AllocationPolicy(
            self.network, self.room_port, self.update_port, float(self.mcast_quarantine)
        )

    @property
    def snapshot_dir(self) -> Path:
        return self.state_path.parent / f"{self.state_path.stem}-snapshots"

    def role(self, token: str, world_id: str) -> str | None:
        for grant in self.tokens:
            if grant.token == token:
                return grant.role_for(world_id)
        return None


def check_types(settings: object, where: str) -> None:
    """ConfigError naming the first of a dataclass's plain settings (whole numbers, numbers,
    flags, strings) whose value is not of its type: TOML gives "big" or 1.5 as they are
    written, and they would fail much later, on every request or at the bind."""
    hints = typing.get_type_hints(type(settings))
    for setting in fields(settings):
        kind, value = hints[setting.name], getattr(settings, setting.name)
        if kind not in KIND_OF:
            continue
        allowed = (int, float) if kind is float else kind
        if isinstance(value, bool) != (kind is bool) or not isinstance(value, allowed):
            raise ConfigError(f"{where}{setting.name} = {value!r} is not {KIND_OF[kind]}")


def _non_negative(value: object) -> bool:
    """A finite number from 0 up (not a bool, which is an int too)."""
    return isinstance(value, int | float) and not isinstance(value, bool) and 0 <= value < math.inf


def parse_listen(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    try:
        number = int(port)
    except ValueError:
        raise ConfigError(f"--listen {text!r} is not HOST:PORT (e.g. 127.0.0.1:8700)") from None
    if not 0 <= number <= 65535:
        raise ConfigError(f"--listen {text!r}: port {number} is not 0..65535")
    return host or "127.0.0.1", number


def load_toml(path: Path) -> dict:
    try:
        with path.open("rb") as handle:
            return tomllib.load(handle)
    except (OSError, ValueError) as error:  # TOMLDecodeError and UnicodeDecodeError are
        raise ConfigError(f"{path}: cannot read the configuration ({error})") from None


def config_from_mapping(values: dict, base: Path) -> ServerConfig:
    """A ServerConfig from a TOML table; relative paths are relative to `base`."""
    known = {f.name for f in fields(ServerConfig)} | {"listen"}
    unknown = set(values) - known
    if unknown:
        raise ConfigError(f"unknown configuration keys {sorted(unknown)}; known: {sorted(known)}")
    if "worlds_dir" not in values:
        raise ConfigError("worlds_dir is required (the directory of world files to serve)")
    settings = dict(values)
    if "listen" in settings:
        settings["host"], settings["port"] = parse_listen(str(settings.pop("listen")))
    for name in ("worlds_dir", "state_path"):
        if name in settings:
            settings[name] = (base / str(settings[name])).resolve()
    if "network" in settings:
        settings["network"] = parse_network(str(settings["network"]))
    settings["tokens"] = tuple(_grant(t) for t in _tables(settings, "tokens", []))
    settings["limits"] = _limits(_tables(settings, "limits", {}))
    try:
        return ServerConfig(**settings)
    except TypeError as error:
        raise ConfigError(f"bad configuration: {error}") from None


def parse_network(text: str) -> ipaddress.IPv4Network:
    try:
        network = ipaddress.IPv4Network(text)
    except ValueError as error:
        raise ConfigError(f"multicast range {text!r} is not an IPv4 network ({error})") from None
    if not network.is_multicast:
        raise ConfigError(f"multicast range {text} is not inside 224.0.0.0/4")
    return network


def _tables(settings: dict, key: str, empty: list | dict) -> list | dict:
    """settings[key], which must be a TOML table ({}) or array of tables ([])."""
    value = settings.get(key, empty)
    shape = "a list of {token, role} tables" if isinstance(empty, list) else "a [limits] table"
    if type(value) is not type(empty) or (
        isinstance(value, list) and not all(isinstance(t, dict) for t in value)
    ):
        raise ConfigError(f"{key} = {value!r} is not {shape} (see the README's example)")
    return value


def _grant(table: dict) -> TokenGrant:
    try:
        worlds = table.get("worlds", "*")
        worlds = (worlds,) if isinstance(worlds, str) else tuple(str(w) for w in worlds)
        return TokenGrant(str(table["token"]), str(table["role"]), worlds)
    except (KeyError, TypeError):
        raise ConfigError(f"token entry {table!r} needs token, role and maybe worlds") from None


def _limits(table: dict) -> Limits:
    try:
        return replace(Limits(), **table)
    except TypeError as error:
        raise ConfigError(f"[limits]: {error}") from None
