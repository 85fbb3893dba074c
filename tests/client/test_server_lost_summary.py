"""The headless client's closing summary says when the scene server went away (it used to
print where everyone was as if nothing had happened)."""

from __future__ import annotations

import os
import signal
import time

from tests.client.conftest import SPARE_BLOCK, start_server, two_rooms

BLOCK = SPARE_BLOCK  # and the next: a block no other client test's world uses


def test_the_summary_says_the_server_was_lost_and_not_back(tmp_path, client) -> None:
    server = start_server(tmp_path / "server", {"lost": two_rooms("lost", BLOCK)})
    walker = client(server.url, "lost", "ida", [{"wait": 8}])
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not (walker.events.exists() and walker.read_events()):
        time.sleep(0.1)  # the first event is written once the world has loaded
    os.killpg(server.process.pid, signal.SIGKILL)
    server.process.wait()
    output = walker.finish()
    assert "scene server: lost and not back at the end" in output, output[-2000:]
    assert "ida (you): west" in output  # the rest of the summary is still there


def test_the_summary_is_silent_about_a_server_that_stayed(tmp_path, client) -> None:
    server = start_server(tmp_path / "server", {"stays": two_rooms("stays", BLOCK + 1)})
    try:
        output = client(server.url, "stays", "jan", [{"wait": 2}]).finish()
    finally:
        os.killpg(server.process.pid, signal.SIGTERM)
        server.process.wait()
    assert "ida" not in output and "jan (you): west" in output
    assert "scene server:" not in output
