"""Processes the tests start, each in its own session: how to stop one with its children, and
a headless client's events and log. The client tests (tests/client/conftest.py) and the
system trials (tests/system/trial.py) both start them."""

from __future__ import annotations

import json
import os
import signal
import subprocess
from dataclasses import dataclass
from pathlib import Path


def stop(process: subprocess.Popen, sig: int = signal.SIGTERM) -> None:
    """Send `sig` to the process's session, then SIGKILL it if it has not ended in 10 s."""
    if process.poll() is None:
        os.killpg(process.pid, sig)
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()


@dataclass
class Client:
    """A `cuvr-client --headless` process, its JSON-lines events file and its log."""

    name: str
    process: subprocess.Popen
    events: Path
    log: Path

    def finish(self, timeout: float = 90) -> str:
        """Wait for the client to end, require a clean exit, and return its log."""
        self.process.wait(timeout=timeout)
        output = self.log.read_text()
        assert self.process.returncode == 0, f"{self.name}: {output[-2000:]}"
        return output

    def read_events(self) -> list[dict]:
        """The events written so far (none before the file exists, and not a last line the
        client is still writing)."""
        if not self.events.exists():
            return []
        lines = self.events.read_text().splitlines()
        return [json.loads(line) for line in lines if line.endswith("}")]

    def kinds(self, kind: str) -> list[dict]:
        return [e for e in self.read_events() if e["kind"] == kind]

    def last_stats(self) -> dict:
        stats = self.kinds("stats")
        return stats[-1]["stats"] if stats else {}
