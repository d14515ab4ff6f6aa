"""`uavsched mock`: N vehicles from a scenario on real UDP, stopped cleanly by SIGINT/SIGTERM."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time

import pytest

from mavlink_bridge.codec import MavlinkCodec


def heard_systems(sock: socket.socket, expected: set[int], seconds: float) -> set[int]:
    """The PX4 systems heard until all of `expected` were, or `seconds` passed (start-up under load)."""
    codec = MavlinkCodec(255, 190)
    seen: set[int] = set()
    deadline = time.monotonic() + seconds
    sock.settimeout(0.2)
    while time.monotonic() < deadline and not expected <= seen:
        try:
            data = sock.recv(4096)
        except TimeoutError:
            continue
        for msg in codec.decode(data):
            if msg.get_type() == "HEARTBEAT" and msg.autopilot == 12:
                seen.add(msg.get_srcSystem())
    return seen


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_mock_command_runs_a_fleet_and_stops_cleanly(sig: signal.Signals) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "scheduler.cli",
                "mock",
                "--count",
                "3",
                "--gcs",
                f"udp://127.0.0.1:{port}",
                "--scenario",
                "baseline",
                "--n",
                "3",
                "--speedup",
                "5",
                "--base-sysid",
                "11",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            seen = heard_systems(sock, {11, 12, 13}, 30.0)
        finally:
            proc.send_signal(sig)
            out, err = proc.communicate(timeout=10)
    assert seen == {11, 12, 13}
    assert proc.returncode == 0, err
    assert "system id 11" in out
    assert out.strip().endswith("stopped")


def test_mock_command_rejects_a_bad_gcs_address() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "scheduler.cli", "mock", "--count", "1", "--gcs", "tcp://nowhere"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert proc.returncode == 2
    assert "udp://HOST:PORT" in proc.stderr
