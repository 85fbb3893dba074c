"""The store's multi-statement writes are all or none, on a real state file.

The connection autocommits each statement (isolation_level None), and `with connection:` only
commits a transaction already begun, so a write of several statements needs its own BEGIN:
without one, a failure (or a crash) halfway left the rows before it written. For freeing that
is a group deleted but not noted as freed, which a restart would hand out at once, skipping
its quarantine.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from scene_server.store import Allocation, StateStore

HELD = Allocation("first", "updates", "239.255.0.1", 49990)


@pytest.fixture
def store(tmp_path: Path):
    store = StateStore(tmp_path / "state.sqlite")
    store.save_allocations([HELD])
    yield store
    store.close()


def test_a_save_whose_last_row_conflicts_saves_none(store: StateStore) -> None:
    fresh = Allocation("second", "updates", "239.255.0.2", 49990)
    clash = Allocation("third", "updates", HELD.group, HELD.port)  # UNIQUE (grp, port)
    with pytest.raises(sqlite3.IntegrityError):
        store.save_allocations([fresh, clash])
    assert store.allocations() == [HELD]


def test_a_free_that_cannot_note_the_group_freed_deletes_nothing(store: StateStore) -> None:
    """The note fails for real: a trigger on the file (what a full disk or a crash would do
    between the two statements). The allocation must still be there, not lost unnoted."""
    other = sqlite3.connect(store.path)
    other.execute(
        "CREATE TRIGGER refuse_freed BEFORE INSERT ON freed "
        "BEGIN SELECT RAISE(ABORT, 'no room to note it'); END"
    )
    other.commit()
    other.close()
    with pytest.raises(sqlite3.IntegrityError, match="no room to note it"):
        store.free_allocations([HELD], at=1000.0)
    assert store.allocations() == [HELD]
    assert store.freed() == {}


def test_a_store_reopened_after_a_failed_write_takes_the_next_one(store: StateStore) -> None:
    """The failed write's transaction is rolled back, not left open on the connection."""
    clash = Allocation("third", "updates", HELD.group, HELD.port)
    with pytest.raises(sqlite3.IntegrityError):
        store.save_allocations([clash])
    store.free_allocations([HELD], at=1000.0)
    reopened = StateStore(store.path)
    try:
        assert reopened.allocations() == []
        assert reopened.freed() == {HELD.group: 1000.0}
    finally:
        reopened.close()
