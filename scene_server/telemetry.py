"""Counters for `/metrics` (Prometheus text format) and structured (JSON) log lines."""

from __future__ import annotations

import json
import logging
import sys
import time
from collections import Counter
from dataclasses import dataclass, field

from aiohttp.http_exceptions import HttpProcessingError

CLIENT_FAULT_LINES_PER_SECOND = 5


@dataclass
class Metrics:
    clients: int = 0
    bytes_sent: int = 0
    chunks_served: int = 0
    edits: int = 0
    rejections: Counter = field(default_factory=Counter)  # reason -> count
    world_versions: dict[str, int] = field(default_factory=dict)

    def reject(self, reason: str) -> None:
        self.rejections[reason] += 1

    def render(self) -> str:
        lines = [
            "# TYPE cuvr_clients gauge",
            f"cuvr_clients {self.clients}",
            "# TYPE cuvr_bytes_sent_total counter",
            f"cuvr_bytes_sent_total {self.bytes_sent}",
            "# TYPE cuvr_chunks_served_total counter",
            f"cuvr_chunks_served_total {self.chunks_served}",
            "# TYPE cuvr_edits_total counter",
            f"cuvr_edits_total {self.edits}",
            "# TYPE cuvr_rejections_total counter",
        ]
        lines += [
            f'cuvr_rejections_total{{reason="{reason}"}} {count}'
            for reason, count in sorted(self.rejections.items())
        ]
        lines.append("# TYPE cuvr_world_version gauge")
        lines += [
            f'cuvr_world_version{{world="{world}"}} {version}'
            for world, version in sorted(self.world_versions.items())
        ]
        return "\n".join(lines) + "\n"


class JsonLines(logging.Formatter):
    """One JSON object per line: time, level, event, and the record's `fields`."""

    def format(self, record: logging.LogRecord) -> str:
        entry = {
            "ts": round(record.created, 3),
            "level": record.levelname.lower(),
            "event": record.getMessage(),
            **getattr(record, "fields", {}),
        }
        if record.exc_info:
            entry["traceback"] = self.formatException(record.exc_info)
        return json.dumps(entry, default=str)


class ClientFaults(logging.Filter):
    """aiohttp logs a request that does not parse as an error with its traceback, but it
    is the client's fault and aiohttp has answered it 400: one warning line instead, and
    at most CLIENT_FAULT_LINES_PER_SECOND of them, so a flood of garbage cannot flood the
    log (the next line counts those left out)."""

    def __init__(self) -> None:
        super().__init__()
        self.second, self.lines, self.left_out = 0, 0, 0

    def filter(self, record: logging.LogRecord) -> bool:
        fault = record.exc_info[1] if record.exc_info else None
        if not isinstance(fault, HttpProcessingError):
            return True
        second = int(time.monotonic())
        if second != self.second:
            self.second, self.lines = second, 0
        self.lines += 1
        if self.lines > CLIENT_FAULT_LINES_PER_SECOND:
            self.left_out += 1
            return False
        peer = record.args[0] if isinstance(record.args, tuple) and record.args else None
        record.fields = {"peer": peer, "reason": fault.message, "left_out": self.left_out}
        record.levelno, record.levelname = logging.WARNING, "WARNING"
        record.msg, record.args, record.exc_info, record.exc_text = "bad request", (), None, None
        self.left_out = 0
        return True


LOG = logging.getLogger("cuvr.scene_server")


def setup_logging(level: int = logging.INFO) -> None:
    """Our lines, and aiohttp's warnings and errors, as JSON lines on stderr."""
    ours, theirs = logging.StreamHandler(sys.stderr), logging.StreamHandler(sys.stderr)
    for handler in (ours, theirs):
        handler.setFormatter(JsonLines())
    theirs.addFilter(ClientFaults())
    aiohttp_log = logging.getLogger("aiohttp")
    for logger, handler, least in ((LOG, ours, level), (aiohttp_log, theirs, logging.WARNING)):
        logger.handlers[:] = [handler]
        logger.setLevel(least)
        logger.propagate = False


def log(
    event: str, level: int = logging.INFO, exc_info: bool | BaseException = False, **fields: object
) -> None:
    """One structured line; `exc_info` adds an exception (True: the one being handled), as
    its traceback."""
    LOG.log(level, event, exc_info=exc_info, extra={"fields": fields})
