"""`cuvr-world`: create, import, validate, inspect, render, convert and export worlds.

Each subcommand lives in its own module under `tools.world_commands` and exposes
`register(subparsers)`, which adds its parser and sets `run(args) -> int` as the default.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
from pathlib import Path

from tools.arguments import joined_dash_values, plain_negative_numbers
from tools.interrupts import interrupts_unwrapped
from worlds.errors import WorldError
from worlds.staged import check_new_target, check_writable_target
from worlds.usd_store import check_format, rooms_layer_path

# Exit codes, shared by every subcommand.
EXIT_OK, EXIT_INVALID, EXIT_USAGE = 0, 1, 2
EXIT_BROKEN_PIPE = 128 + 13  # what a shell reports for a process SIGPIPE ended
EXIT_INTERRUPTED, EXIT_TERMINATED = 128 + signal.SIGINT, 128 + signal.SIGTERM

COMMAND_MODULES: tuple[str, ...] = (
    "import_doom",
    "validate",
    "new",
    "info",
    "convert",
    "map",
    "export",
    "import_mesh",
    "import_plan",
    "render",
    "flythrough",
)


def add_force_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-f", "--force", action="store_true", help="overwrite an existing file")


def refuse_existing(path: Path, force: bool) -> None:
    """A world output: a USD file name, a place it can be written, and (since someone may
    have edited the old one by hand) replaced only when they say so."""
    check_format(path)
    check_writable_target(path)
    check_new_target(path, force)
    rooms = rooms_layer_path(path)
    if rooms.exists() and not force:  # another world's, which our rooms layer would replace
        raise WorldError(str(rooms), f"already exists, and {path.name}'s rooms layer would "
                         "replace it", "choose another name, or pass --force")  # fmt: skip


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C raises KeyboardInterrupt, so it cleans up the same way:
    staged outputs vanish, files written whole stay."""


def _terminate(signum: int, frame: object) -> None:
    raise Terminated


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cuvr-world", description="Author and inspect cuvr worlds (2.5D rooms and walls)."
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"tools.world_commands.{name}").register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    joined = joined_dash_values(parser, sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(plain_negative_numbers(joined))
    previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        return _run(args)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _run(args: argparse.Namespace) -> int:
    try:
        with interrupts_unwrapped():
            return int(args.run(args))
    except WorldError as error:
        print(f"cuvr-world {args.command}: {error}", file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError:  # the reader (head, less) had enough: end as SIGPIPE would, quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_BROKEN_PIPE
    except OSError as error:
        print(f"cuvr-world {args.command}: {_os_problem(error, args)}", file=sys.stderr)
        return EXIT_USAGE
    except Terminated:
        print(f"cuvr-world {args.command}: terminated", file=sys.stderr)
        return EXIT_TERMINATED
    except KeyboardInterrupt:
        print(f"cuvr-world {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def _os_problem(error: OSError, args: argparse.Namespace) -> str:
    """One line for an OSError: the file it names (or, for a full disk, which names none,
    the command's output) and what is wrong there."""
    where = error.filename or getattr(args, "output", None)
    if isinstance(error, FileExistsError | NotADirectoryError):  # a file where a folder goes
        return f"{where}: is a file, but a folder is needed there (move it away)"
    return f"{where}: {error.strerror or error}" if where else str(error.strerror or error)


if __name__ == "__main__":
    sys.exit(main())
