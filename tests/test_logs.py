"""The daemon's JSON log lines."""

from __future__ import annotations

import json
import logging

from scheduler.logs import JsonFormatter


def test_json_lines_carry_level_logger_message_and_extras() -> None:
    record = logging.LogRecord(
        "scheduler.daemon", logging.WARNING, __file__, 1, "vehicle %s lost", ("uav3",), None
    )
    record.vehicle = "uav3"
    line = JsonFormatter().format(record)
    body = json.loads(line)
    assert body["level"] == "WARNING"
    assert body["logger"] == "scheduler.daemon"
    assert body["msg"] == "vehicle uav3 lost"
    assert body["vehicle"] == "uav3"
    assert body["ts"].endswith("Z")
    assert "\n" not in line


def test_exceptions_are_kept_on_the_line() -> None:
    try:
        raise ValueError("boom")
    except ValueError:
        import sys

        record = logging.LogRecord("x", logging.ERROR, __file__, 1, "failed", (), sys.exc_info())
    body = json.loads(JsonFormatter().format(record))
    assert "ValueError: boom" in body["exc"]
