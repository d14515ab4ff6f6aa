"""`uavsched submit` with nobody listening: one line that says no broker answered there and how to
start one, after a few seconds (not the whole answer timeout)."""

from __future__ import annotations

import subprocess
import sys
import time

from scheduler.submit import CONNECT_TIMEOUT_S
from uavsched_testing.brokers import free_port


def test_submit_without_a_broker_fails_fast_and_says_how_to_start_one() -> None:
    port = free_port()
    started = time.monotonic()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "scheduler.cli",
            "submit",
            "--fleet",
            "demo",
            "--mqtt",
            f"mqtt://127.0.0.1:{port}",
            "--id",
            "t1",
            "--lat",
            "47.40",
            "--lon",
            "8.56",
            "--deadline-in",
            "900",
        ],  # fmt: skip
        capture_output=True,
        text=True,
        timeout=60,
    )
    elapsed_s = time.monotonic() - started
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert f"could not reach the MQTT broker at 127.0.0.1:{port} within {CONNECT_TIMEOUT_S:g} s" in lines[0]
    assert "no broker answered there; start one: `uavsched broker`" in lines[0]
    assert "mosquitto -c examples/mosquitto/dev.conf" in lines[0]
    # The connect timeout, not the 10 s answer timeout (start-up of the interpreter included).
    assert CONNECT_TIMEOUT_S <= elapsed_s < 10.0
