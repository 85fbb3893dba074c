"""`cuvr-scene-server`: serve every world in a directory.

    cuvr-scene-server --worlds DIR --state state.sqlite --listen 127.0.0.1:8700 \\
        --mcast-if 127.0.0.1

or `cuvr-scene-server --config server.toml`, whose keys are the ServerConfig fields
(worlds_dir, state_path, listen, mcast_interface, network, tokens = [{token, role, worlds}],
[limits], ...). Flags given on the command line override the file. SIGTERM or Ctrl-C shut it
down gracefully: streams are closed, running snapshots finish, the database is closed.

    cuvr-scene-server --config server.toml --list-groups
    cuvr-scene-server --config server.toml --release-groups WORLD

list the multicast groups the state file holds per world (and those in quarantine), or release
those of a world whose file is gone for good (archiving its journal and snapshots), instead
of serving (see scene_server.groups).
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sqlite3
import sys
import time
from dataclasses import replace
from pathlib import Path

from aiohttp import web

from scene_server.allocation import AllocationError, QuarantineWait, utc
from scene_server.app import create_app
from scene_server.config import (
    ConfigError,
    ServerConfig,
    TokenGrant,
    config_from_mapping,
    load_toml,
    parse_listen,
    parse_network,
)
from scene_server.groups import GroupTable, ReleaseRefused, group_table, release_world
from scene_server.server import SceneServer
from scene_server.telemetry import log, setup_logging
from worlds.errors import WorldError

EXIT_OK, EXIT_CONFIG, EXIT_INTERRUPTED = 0, 2, 130
STOP_SIGNALS = {signal.SIGINT, signal.SIGTERM}
# A start-up that needs groups in quarantine waits for them, up to this long (the default
# quarantine is 60 s); a longer wait is refused as a configuration error.
MAX_QUARANTINE_WAIT_S = 600.0
PROGRESS_EVERY_S = 10.0


class StopRequested(Exception):
    """A stop signal arrived while the start-up waited."""

    def __init__(self, signo: int) -> None:
        super().__init__(signal.Signals(signo).name)
        self.signo = signo


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cuvr-scene-server",
        description="Serve cuvr worlds: manifests, chunks, progressive streams, ordered edits.",
    )
    parser.add_argument("--config", type=Path, help="TOML file standing in for the flags")
    parser.add_argument("--worlds", type=Path, help="directory of world files (.usda/.usdc)")
    parser.add_argument("--state", type=Path, help="SQLite state file (default state.sqlite)")
    parser.add_argument("--listen", help="HOST:PORT to serve HTTP on (default 127.0.0.1:8700)")
    parser.add_argument("--mcast-if", help="interface address for multicast (default 127.0.0.1)")
    parser.add_argument("--mcast-range", help="admin-scoped range to allocate from")
    parser.add_argument("--mcast-quarantine", type=float, metavar="SECONDS",
                        help="keep a freed group from reuse this long (default 60)")  # fmt: skip
    parser.add_argument("--token", action="append", default=[], metavar="TOKEN:ROLE",
                        help="a bearer token and its role on every world (repeatable)")  # fmt: skip
    parser.add_argument("--sap", action="store_true", help="announce rooms with SAP")
    parser.add_argument("--throttle", type=float, help="pace streams to this many bytes/s")
    operator = parser.add_mutually_exclusive_group()
    operator.add_argument(
        "--list-groups",
        action="store_true",
        help="print the groups the state file holds per world, and exit",
    )
    operator.add_argument(
        "--release-groups",
        metavar="WORLD",
        help="release the groups of WORLD, whose file is gone, archive its journal, and exit",
    )
    return parser


def configure(args: argparse.Namespace) -> ServerConfig:
    if args.config is not None:
        config = config_from_mapping(load_toml(args.config), args.config.parent)
    elif args.worlds is not None:
        config = ServerConfig(worlds_dir=args.worlds.resolve())
    else:
        raise ConfigError("give --worlds DIR or --config FILE")
    changes: dict[str, object] = {}
    if args.worlds is not None:
        changes["worlds_dir"] = args.worlds.resolve()
    if args.state is not None:
        changes["state_path"] = args.state.resolve()
    if args.listen is not None:
        changes["host"], changes["port"] = parse_listen(args.listen)
    if args.mcast_if is not None:
        changes["mcast_interface"] = args.mcast_if
    if args.mcast_range is not None:
        changes["network"] = parse_network(args.mcast_range)
    if args.mcast_quarantine is not None:
        changes["mcast_quarantine"] = args.mcast_quarantine
    if args.token:
        changes["tokens"] = config.tokens + tuple(_token(t) for t in args.token)
    if args.sap:
        changes["sap"] = True
    if args.throttle is not None:
        changes["throttle_bytes_per_second"] = args.throttle
    config = replace(config, **changes)
    if not config.worlds_dir.is_dir():
        raise ConfigError(f"worlds directory {config.worlds_dir} does not exist")
    return config


def _token(text: str) -> TokenGrant:
    token, _, role = text.rpartition(":")
    if not token:
        raise ConfigError(f"--token {text!r} is not TOKEN:ROLE")
    return TokenGrant(token, role)


def main(argv: list[str] | None = None) -> int:
    setup_logging()
    args = build_parser().parse_args(argv)
    if args.list_groups or args.release_groups is not None:
        return groups_command(args)
    try:
        config = configure(args)
        server = SceneServer(config)
        server.host_directory(wait_out_quarantine)
        # Until aiohttp's handlers are in place a stop signal would land in the middle of
        # the event loop's start: hold it, and let it through once they are (_serving).
        signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    except (ConfigError, AllocationError, WorldError, OSError) as error:
        print(f"cuvr-scene-server: {error}", file=sys.stderr)
        return EXIT_CONFIG
    except sqlite3.Error as error:
        return state_error(config, error)
    except KeyboardInterrupt:  # before serving there is nothing to shut down but the process
        print("cuvr-scene-server: interrupted while loading the worlds", file=sys.stderr)
        return EXIT_INTERRUPTED
    except StopRequested as stop:
        server.close()
        log("stopped", signal=str(stop), during="the wait for groups in quarantine")
        return EXIT_INTERRUPTED if stop.signo == signal.SIGINT else EXIT_OK

    def listening(_banner: str) -> None:  # aiohttp calls this once the socket is bound
        log("listening", host=config.host, port=config.port, worlds=sorted(server.worlds))

    app = create_app(server)
    app.on_startup.append(_serving)
    try:
        web.run_app(app, host=config.host, port=config.port, print=listening,
                    handle_signals=True, shutdown_timeout=config.shutdown_seconds)  # fmt: skip
    except OSError as error:  # the address is taken or not this machine's
        print(f"cuvr-scene-server: cannot listen on {config.host}:{config.port}: "
              f"{error.strerror} (choose another --listen)", file=sys.stderr)  # fmt: skip
        return EXIT_CONFIG
    log("stopped")
    return EXIT_OK


def wait_out_quarantine(waiting: QuarantineWait) -> None:
    """Wait until the groups a start-up needs are out of quarantine: one line saying which and
    how long, then one every PROGRESS_EVERY_S seconds. A stop signal ends the wait
    (StopRequested); a wait over MAX_QUARANTINE_WAIT_S is refused (AllocationError)."""
    wait = math.ceil(waiting.until - time.time())
    free_at, groups = utc(waiting.until), ", ".join(waiting.groups)
    if wait > MAX_QUARANTINE_WAIT_S:
        raise AllocationError(
            f"{waiting}; the groups needed ({groups}) are free at {free_at}, in {wait} s, longer "
            f"than a start waits ({MAX_QUARANTINE_WAIT_S:g} s): start it again then, or give "
            "a wider --mcast-range or a shorter --mcast-quarantine"
        )
    message = (
        f"the worlds need {len(waiting.groups)} groups in quarantine ({groups}); serving "
        f"in {wait} s, at {free_at} (SIGTERM or Ctrl-C stops the wait)"
    )
    log("waiting for groups in quarantine", logging.WARNING, groups=list(waiting.groups),
        wait_s=wait, until=free_at, message=message)  # fmt: skip
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        while (left := waiting.until - time.time()) > 0:
            received = signal.sigtimedwait(STOP_SIGNALS, min(left, PROGRESS_EVERY_S))
            if received is not None:
                raise StopRequested(received.si_signo)
            if (left := waiting.until - time.time()) > 0:
                log("still waiting for groups in quarantine", left_s=math.ceil(left),
                    until=free_at)  # fmt: skip
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def state_error(config: ServerConfig, error: sqlite3.Error) -> int:
    hint = "give --state a new or cuvr state file in a writable folder"
    if "locked" in str(error):
        hint = "another process, a running server perhaps, holds it: try again, or stop it"
    print(f"cuvr-scene-server: state file {config.state_path}: {error} ({hint})", file=sys.stderr)
    return EXIT_CONFIG


def groups_command(args: argparse.Namespace) -> int:
    """--list-groups or --release-groups: read or change the state file, serve nothing."""
    try:
        config = configure(args)
    except ConfigError as error:
        print(f"cuvr-scene-server: {error}", file=sys.stderr)
        return EXIT_CONFIG
    try:
        if args.list_groups:
            print(describe(group_table(config)), end="")
            return EXIT_OK
        released = release_world(config, args.release_groups)
    except (ConfigError, ReleaseRefused, OSError) as error:
        print(f"cuvr-scene-server: {error}", file=sys.stderr)
        return EXIT_CONFIG
    except sqlite3.Error as error:
        return state_error(config, error)
    world = args.release_groups
    for allocation in released.allocations:
        print(f"released {allocation.group}:{allocation.port} {allocation.key}")
    print(f"released {len(released.allocations)} groups of world {world!r}; they are in "
          f"quarantine for {config.mcast_quarantine:g} s")  # fmt: skip
    if released.archive is not None:
        files = len(released.snapshots)
        print(f"archived its journal ({released.edits} edits) and {files} snapshot files "
              f"into {released.archive}; a new world may use the id {world!r}")  # fmt: skip
    return EXIT_OK


def describe(table: GroupTable) -> str:
    """The group table as the operator reads it: one line per world, then one per group."""
    lines = []
    for world in table.worlds:
        status = "served: its file is in the worlds directory" if world.served else "not served"
        lines.append(f"world {world.world} ({status}): {len(world.allocations)} groups")
        lines += [f"  {a.group}:{a.port} {a.key}" for a in world.allocations]
    lines.append(f"quarantine: {len(table.quarantined)} groups")
    lines += [f"  {group} free again at {utc(until)}" for group, until in table.quarantined]
    return "".join(f"{line}\n" for line in lines)


async def _serving(_app: web.Application) -> None:
    """aiohttp starts the app after installing its SIGINT/SIGTERM handlers: a signal held
    since the worlds loaded now stops the server gracefully."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)


if __name__ == "__main__":
    sys.exit(main())
