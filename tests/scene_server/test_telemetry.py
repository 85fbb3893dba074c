"""The scene server's structured log: one JSON object per line, and a failure's traceback kept
for the operator (the client only ever sees one line)."""

from __future__ import annotations

import io
import json
import logging

from scene_server import telemetry


def _captured_lines(emit) -> list[dict]:
    stream = io.StringIO()
    handler = logging.StreamHandler(stream)
    handler.setFormatter(telemetry.JsonLines())
    saved = telemetry.LOG.handlers[:]
    telemetry.LOG.handlers[:] = [handler]
    telemetry.LOG.setLevel(logging.INFO)
    try:
        emit()
    finally:
        telemetry.LOG.handlers[:] = saved
    return [json.loads(line) for line in stream.getvalue().splitlines()]


def _fail_inside_a_handler() -> None:
    try:
        {}["missing"]
    except KeyError as error:
        telemetry.log("request failed", level=logging.ERROR, exc_info=True, error=repr(error))


def test_a_failure_logs_one_line_with_its_traceback() -> None:
    (entry,) = _captured_lines(_fail_inside_a_handler)
    assert entry["event"] == "request failed" and entry["level"] == "error"
    assert entry["error"] == "KeyError('missing')"
    assert "_fail_inside_a_handler" in entry["traceback"]
    assert entry["traceback"].strip().endswith("KeyError: 'missing'")


def test_ordinary_events_carry_their_fields_and_no_traceback() -> None:
    (entry,) = _captured_lines(lambda: telemetry.log("world loaded", world="lobby", rooms=3))
    assert (entry["event"], entry["world"], entry["rooms"]) == ("world loaded", "lobby", 3)
    assert "traceback" not in entry
