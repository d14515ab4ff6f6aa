"""Hostile and odd inputs to the daemon: resubmissions, absurd deadlines, deeply nested JSON,
a corrupt store, a stepped wall clock, weak or exposed signing keys.

Against a real broker and mock vehicles where the daemon's answers are what is tested.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from scheduler.config import ConfigError, load_config
from scheduler.daemon import Daemon
from scheduler.mqtt_api import Topics
from uavsched_testing import DaemonFactory, FleetHandle, StatusLog, submit

SPEEDUP = 50.0
SUBMIT = Topics("test").submit


@pytest.mark.mock_fleet(1, seed=0, speedup=SPEEDUP)
async def test_an_invalid_resubmission_of_a_stored_id_gets_its_status_not_a_rejection(
    mock_fleet: FleetHandle, uavsched_daemon: Daemon, status_log: StatusLog
) -> None:
    depot = mock_fleet.depot
    task = mock_fleet.task("live", depot.east_m + 400.0, depot.north_m, deadline_in_s=9000.0)
    assert (await submit(uavsched_daemon, task)).state == "accepted"
    client = status_log.client
    assert client is not None
    bad = json.dumps({"id": "live", "lat": 999.0, "lon": task.lon, "deadline_in_s": 10.0})
    past = task.model_copy(update={"deadline_in_s": None, "deadline": 1.0})
    await client.publish(SUBMIT, bad.encode(), qos=1)
    await client.publish(SUBMIT, past.model_dump_json(exclude_none=True).encode(), qos=1)
    await status_log.wait_for(
        lambda: sum("duplicate" in (m.get("reason") or "") for m in status_log.by_task["live"]) >= 2, 20.0
    )
    answers = status_log.by_task["live"]
    assert "rejected" not in [m["state"] for m in answers], answers
    notes = [m["reason"] for m in answers if "duplicate" in (m.get("reason") or "")]
    assert "lat" in notes[0]  # the answer says what was wrong with the resubmission


@pytest.mark.mock_fleet(1, seed=0, speedup=SPEEDUP)
async def test_absurd_deadlines_and_deep_nesting_are_rejected_with_a_reason(
    mock_fleet: FleetHandle, uavsched_daemon: Daemon, status_log: StatusLog
) -> None:
    client = status_log.client
    assert client is not None
    lat, lon = mock_fleet.to_geodetic(500.0, 500.0)
    far_future = {"id": "forever", "lat": lat, "lon": lon, "deadline": 1e308}
    huge_in = {"id": "forever2", "lat": lat, "lon": lon, "deadline_in_s": 1e300}
    await client.publish(SUBMIT, json.dumps(far_future).encode(), qos=1)
    await client.publish(SUBMIT, json.dumps(huge_in).encode(), qos=1)
    await client.publish(SUBMIT, b"[" * 12000 + b"]" * 3000, qos=1)  # under 16 KiB
    await client.publish(SUBMIT, b'{"id": "deep", "lat": ' + b"[" * 5000 + b"]" * 5000 + b"}", qos=1)
    await status_log.wait_for(
        lambda: bool(status_log.last("forever") and status_log.last("forever2"))
        and len(status_log.rejected) >= 2,
        20.0,
    )
    for task_id in ("forever", "forever2"):
        answer = status_log.by_task[task_id][-1]
        assert answer["state"] == "rejected"
        assert "deadline" in answer["reason"]
    assert all("nested too deeply" in r["reason"] for r in status_log.rejected[:2]), status_log.rejected
    assert uavsched_daemon.bus.counters.handler_errors == 0  # no traceback escaped a handler
    assert uavsched_daemon.store.get("forever") is None
    good = mock_fleet.task("good", 500.0, 500.0, deadline_in_s=3000.0)
    assert (await submit(uavsched_daemon, good)).state == "accepted"  # still taking work


@pytest.mark.mock_fleet(1, seed=0, speedup=SPEEDUP)
async def test_the_mission_clock_ignores_a_wall_clock_step(
    tmp_path: Path,
    mock_fleet: FleetHandle,
    uavsched_daemon_factory: DaemonFactory,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    cfg = uavsched_daemon_factory.config(mock_fleet, store_path=tmp_path / "store.db")
    daemon = Daemon(cfg)  # not started: the clock is all this test needs
    try:
        before = daemon.mission_now()
        real = time.time
        monkeypatch.setattr(time, "time", lambda: real() + 3600.0)  # NTP steps the clock an hour
        after = daemon.mission_now()
    finally:
        daemon.store.close()
    assert 0.0 <= after - before < 60.0 * SPEEDUP  # not 3600 s × the time scale


def _daemon_yaml(tmp_path: Path, store: Path, vehicle: dict[str, object]) -> Path:
    data = {
        "fleet_id": "corrupt",
        "origin": {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0},
        "area": {"width_m": 2000.0, "height_m": 1500.0},
        "vehicles": [vehicle],
        "stations": [{"id": "s1", "lat_deg": 47.40, "lon_deg": 8.55}],
        "mqtt": {"url": "mqtt://127.0.0.1:9"},
        "policy": "greedy",  # about the store, not the policy: the light one
        "store_path": str(store),
    }
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return path


@pytest.mark.parametrize("command", ["run", "status"])
def test_a_corrupt_store_is_one_line_and_exit_code_2(tmp_path: Path, command: str) -> None:
    store = tmp_path / "store.db"
    store.write_bytes(b"SQLite format 3\x00" + b"\xff" * 4000)  # a header, then garbage
    cfg = _daemon_yaml(tmp_path, store, {"id": "v1", "url": "udpin://127.0.0.1:14999"})
    done = subprocess.run(
        [sys.executable, "-m", "scheduler.cli", command, "--config", str(cfg)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, done.stderr
    assert str(store) in lines[0].replace("\n", "")


@pytest.mark.parametrize(
    ("content", "mode", "expected"),
    [
        (b"x", 0o600, "at least 12"),
        (b"correct horse battery staple", 0o644, "open to other users"),
    ],
    ids=["short passphrase", "world-readable"],
)
def test_weak_or_exposed_signing_keys_are_refused(
    tmp_path: Path, content: bytes, mode: int, expected: str
) -> None:
    key = tmp_path / "fleet.key"
    key.write_bytes(content)
    key.chmod(mode)
    cfg = _daemon_yaml(
        tmp_path,
        tmp_path / "s.db",
        {"id": "v1", "url": "udpin://127.0.0.1:14999", "signing_key_file": "fleet.key"},
    )
    with pytest.raises(ConfigError, match=expected):
        load_config(cfg, env={})


def test_the_signing_key_file_is_read_once(tmp_path: Path) -> None:
    key = tmp_path / "fleet.key"
    key.write_bytes(bytes(range(32)))
    key.chmod(0o600)
    cfg = _daemon_yaml(
        tmp_path,
        tmp_path / "s.db",
        {"id": "v1", "url": "udpin://127.0.0.1:14999", "signing_key_file": "fleet.key"},
    )
    config = load_config(cfg, env={})
    key.write_bytes(b"\x00" * 32)  # changed after the load: the daemon keeps what it read
    assert config.vehicles[0].signing_key_bytes() == bytes(range(32))
