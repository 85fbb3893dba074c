"""A snapshot (compaction) that fails on a real server, its folder blocked by a file as a full
disk or a wrong permission would: the edits are accepted all the same, the failure is one line
saying what to do (not a stray traceback from a background task), the next snapshot is tried
once the folder can be written, and a restart serves every edit."""

from __future__ import annotations

import json
import random
import signal
import sys
import time

import aiohttp

from protocol import scene
from tests.scene_server.conftest import ServerProcess
from tests.scene_server.test_server_process import _post, manifest_and_journal, run
from tools.demo import free_port


def _events(server: ServerProcess, event: str) -> list[dict]:
    lines = (json.loads(line) for line in server.log.read_text().splitlines())
    return [e for e in lines if e["event"] == event]


def _logged(server: ServerProcess, event: str) -> list[dict]:
    """The `event` lines, once the compaction running in the background has logged one."""
    deadline = time.monotonic() + 30
    while not _events(server, event) and time.monotonic() < deadline:
        time.sleep(0.1)
    return _events(server, event)


def test_a_failed_snapshot_loses_nothing_and_is_tried_again(gallery_dir, server_process, tmp_path):
    port = free_port()
    config = tmp_path / "server.toml"
    config.write_text(
        f'worlds_dir = "{gallery_dir}"\nstate_path = "state.sqlite"\n'
        f'listen = "127.0.0.1:{port}"\nnetwork = "239.255.{16 * random.randint(4, 14)}.0/20"\n'
        'compact_every = 2\ntokens = [{ token = "owner-token", role = "owner" }]\n'
    )
    blocker = tmp_path / "state-snapshots"  # where the snapshot folder goes
    blocker.write_text("not a folder")
    start = [sys.executable, "-m", "tools.server_cli", "--config", str(config)]
    server = server_process.command(start, port)

    async def edit(ceilings):
        async with aiohttp.ClientSession() as session:
            for ceiling in ceilings:
                ops = [scene.SetHeights(0, 0.0, ceiling)]
                status, _ = await _post(session, server.url, "gallery", ops, token="owner-token")
                assert status == 200

    run(edit([3.1, 3.2, 3.3]))  # the snapshot after the second fails
    (failed,) = _logged(server, "snapshot failed")
    assert failed["level"] == "error" and failed["version"] == 2
    assert failed["folder"] == str(blocker) and "nothing is lost" in failed["action"]
    blocker.unlink()
    run(edit([3.4]))  # the fourth edit's snapshot goes through
    (written,) = _logged(server, "snapshot written")
    assert written["version"] == 4
    server.kill(signal.SIGTERM)
    assert "Traceback" not in server.log.read_text()

    restarted = server_process.command(start, port)
    manifest, journal = manifest_and_journal(restarted.url, "gallery")
    restarted.kill(signal.SIGTERM)
    assert manifest.version == 4 and len(journal) == 4
    (loaded,) = _events(restarted, "world loaded")
    assert (loaded["version"], loaded["replayed"]) == (4, 0)
