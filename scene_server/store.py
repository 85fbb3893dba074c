"""The server's durable state in one SQLite file: the edit journal, channel allocations,
compacted snapshots, the groups freed lately (kept out of use for a while, see
`scene_server.allocation`) and the signing key.

Durability comes from SQLite itself: WAL mode with synchronous=FULL, so a journaled batch is on
disk before the client hears it was accepted.
"""

from __future__ import annotations

import contextlib
import sqlite3
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

SCHEMA = """
CREATE TABLE IF NOT EXISTS edits (
    world TEXT NOT NULL,
    seq INTEGER NOT NULL,
    batch BLOB NOT NULL,
    update_bytes BLOB NOT NULL,
    received REAL NOT NULL,
    PRIMARY KEY (world, seq)
);
CREATE TABLE IF NOT EXISTS allocations (
    world TEXT NOT NULL,
    key TEXT NOT NULL,
    grp TEXT NOT NULL,
    port INTEGER NOT NULL,
    PRIMARY KEY (world, key),
    UNIQUE (grp, port)
);
CREATE TABLE IF NOT EXISTS freed (
    grp TEXT PRIMARY KEY,
    at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS snapshots (
    world TEXT PRIMARY KEY,
    seq INTEGER NOT NULL,
    path TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS settings (
    name TEXT PRIMARY KEY,
    value BLOB NOT NULL
);
"""


@dataclass(frozen=True)
class JournalEntry:
    world: str
    seq: int
    batch: bytes  # the accepted batch as the client sent it (JSON)
    update: bytes  # the signed scene update broadcast for it


@dataclass(frozen=True)
class Allocation:
    world: str
    key: str
    group: str
    port: int


class StateStore:
    """A thin typed layer over the state database; every write commits before returning."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self._db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(SCHEMA)

    def close(self) -> None:
        self._db.close()

    @contextlib.contextmanager
    def _transaction(self) -> Iterator[None]:
        """Several statements, all or none. The connection autocommits each statement, and
        `with connection:` only commits a transaction already begun, so this one begins its
        own (IMMEDIATE: it waits for another writer up front, not halfway)."""
        self._db.execute("BEGIN IMMEDIATE")
        try:
            yield
            self._db.execute("COMMIT")
        except BaseException:
            if self._db.in_transaction:  # some errors roll back by themselves
                self._db.execute("ROLLBACK")
            raise

    # -- journal --

    def append_edit(
        self, entry: JournalEntry, received: float, allocations: Sequence[Allocation] = ()
    ) -> None:
        """Journal an accepted batch with the allocations it needs (as `save_allocations`),
        all or none: an edit on disk always has its groups. Raises sqlite3.IntegrityError if
        `seq` is taken."""
        with self._transaction():
            self._db.execute(
                "INSERT INTO edits (world, seq, batch, update_bytes, received) VALUES (?,?,?,?,?)",
                (entry.world, entry.seq, entry.batch, entry.update, received),
            )
            self._save(allocations)

    def edits_since(self, world: str, since: int, limit: int = 10_000) -> list[JournalEntry]:
        rows = self._db.execute(
            "SELECT world, seq, batch, update_bytes FROM edits WHERE world=? AND seq>? "
            "ORDER BY seq LIMIT ?",
            (world, since, limit),
        )
        return [JournalEntry(*row) for row in rows]

    def last_seq(self, world: str) -> int:
        (seq,) = self._db.execute(
            "SELECT COALESCE(MAX(seq), 0) FROM edits WHERE world=?", (world,)
        ).fetchone()
        return int(seq)

    # -- allocations --

    def allocations(self) -> list[Allocation]:
        rows = self._db.execute("SELECT world, key, grp, port FROM allocations ORDER BY rowid")
        return [Allocation(*row) for row in rows]

    def save_allocations(self, allocations: list[Allocation]) -> None:
        """Add allocations, replacing any row of the same world and key, all or none. Their
        groups are held again, so no longer freed."""
        with self._transaction():
            self._save(allocations)

    def _save(self, allocations: Sequence[Allocation]) -> None:
        self._db.executemany(
            "INSERT INTO allocations (world, key, grp, port) VALUES (?,?,?,?) "
            "ON CONFLICT (world, key) DO UPDATE SET grp=excluded.grp, port=excluded.port",
            [(a.world, a.key, a.group, a.port) for a in allocations],
        )
        self._db.executemany("DELETE FROM freed WHERE grp=?", [(a.group,) for a in allocations])

    def free_allocations(self, allocations: list[Allocation], at: float | None = None) -> None:
        """Delete exactly these rows (a row since replaced stays), all or none, and note each
        group no row holds any more as freed `at` (now by default), in the same transaction:
        a crash never leaves a group deleted but not known to be freed."""
        with self._transaction():
            self._free(allocations, time.time() if at is None else at)

    def _free(self, allocations: Sequence[Allocation], at: float) -> None:
        for a in allocations:
            deleted = self._db.execute(
                "DELETE FROM allocations WHERE world=? AND key=? AND grp=? AND port=?",
                (a.world, a.key, a.group, a.port),
            ).rowcount
            if deleted:
                self._db.execute(
                    "INSERT OR REPLACE INTO freed (grp, at) SELECT ?, ? "
                    "WHERE NOT EXISTS (SELECT 1 FROM allocations WHERE grp=?)",
                    (a.group, at, a.group),
                )

    def freed(self) -> dict[str, float]:
        """The groups freed and not allocated since, with when they were freed (Unix time)."""
        return {str(g): float(at) for g, at in self._db.execute("SELECT grp, at FROM freed")}

    # -- a world gone for good --

    def copy_world(self, world: str, archive: Path) -> int:
        """Copy `world`'s journal, snapshot row and allocations into `archive`, a new state
        file of their own, committed before returning; returns how many edits it holds."""
        if archive.exists():
            raise FileExistsError(f"{archive} exists already")
        copy = sqlite3.connect(archive, isolation_level=None)
        try:
            copy.execute("PRAGMA synchronous=FULL")
            copy.executescript(SCHEMA)
            copy.execute("BEGIN IMMEDIATE")
            for table in ("edits", "snapshots", "allocations"):
                rows = self._db.execute(f"SELECT * FROM {table} WHERE world=?", (world,))
                for row in rows:
                    marks = ",".join("?" * len(row))
                    copy.execute(f"INSERT INTO {table} VALUES ({marks})", row)
            copy.execute("COMMIT")
            (count,) = copy.execute("SELECT COUNT(*) FROM edits").fetchone()
        finally:
            copy.close()
        return int(count)

    def forget_world(self, world: str, allocations: Sequence[Allocation], at: float) -> None:
        """Free `allocations` (as `free_allocations`) and delete `world`'s journal and
        snapshot row, all or none: its id is then as good as never used."""
        with self._transaction():
            self._free(allocations, at)
            self._db.execute("DELETE FROM edits WHERE world=?", (world,))
            self._db.execute("DELETE FROM snapshots WHERE world=?", (world,))

    # -- snapshots --

    def snapshot(self, world: str) -> tuple[int, Path] | None:
        row = self._db.execute("SELECT seq, path FROM snapshots WHERE world=?", (world,)).fetchone()
        return None if row is None else (int(row[0]), Path(row[1]))

    def save_snapshot(self, world: str, seq: int, path: Path) -> None:
        with self._db:
            self._db.execute(
                "INSERT OR REPLACE INTO snapshots (world, seq, path) VALUES (?,?,?)",
                (world, seq, str(path)),
            )

    # -- settings --

    def setting(self, name: str) -> bytes | None:
        row = self._db.execute("SELECT value FROM settings WHERE name=?", (name,)).fetchone()
        return None if row is None else bytes(row[0])

    def save_setting(self, name: str, value: bytes) -> None:
        with self._db:
            self._db.execute(
                "INSERT OR REPLACE INTO settings (name, value) VALUES (?,?)", (name, value)
            )
