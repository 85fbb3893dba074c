"""Counters for `/metrics` (Prometheus text format) and structured (JSON) log lines."""

from __future__ import annotations

import json
import logging
import sys
from collections import Counter
from dataclasses import dataclass, field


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


LOG = logging.getLogger("cuvr.scene_server")


def setup_logging(level: int = logging.INFO) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonLines())
    LOG.handlers[:] = [handler]
    LOG.setLevel(level)
    LOG.propagate = False


def log(event: str, level: int = logging.INFO, exc_info: bool = False, **fields: object) -> None:
    """One structured line; `exc_info` adds the exception being handled, as its traceback."""
    LOG.log(level, event, exc_info=exc_info, extra={"fields": fields})
