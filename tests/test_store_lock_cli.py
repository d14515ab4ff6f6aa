"""One daemon per store: a second `uavsched run` on a store in use, or on another fleet's store,
stops with one line and exit status 2 before it connects to anything (the broker sees no second
connection, the first daemon keeps its session); `uavsched status` reads beside the running daemon.
"""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from scheduler.daemon import Daemon
from scheduler.store import TaskStore
from uavsched_testing.brokers import MosquittoHandle, MqttBroker

REPO = Path(__file__).resolve().parents[1]


def write_config(path: Path, daemon: Daemon, **changes: Any) -> Path:
    data = daemon.config.model_dump(mode="json", exclude_none=True)
    data.update(changes)
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return path


async def cli(*args: str) -> subprocess.CompletedProcess[str]:
    # Off the loop: the first daemon runs on it, and must keep answering its broker meanwhile.
    return await asyncio.to_thread(
        subprocess.run,
        [sys.executable, "-m", "scheduler.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )


def one_line(done: subprocess.CompletedProcess[str]) -> str:
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, done.stderr
    return lines[0]


def connections(broker: MqttBroker, client_id: str) -> int:
    """How many times mosquitto logged a client connecting as `client_id`."""
    assert isinstance(broker, MosquittoHandle)
    return sum(1 for line in broker.process.log_text().splitlines() if f" as {client_id} " in line)


@pytest.mark.mqtt_broker("mosquitto")
@pytest.mark.mock_fleet(1, seed=0, speedup=50.0)
async def test_a_second_daemon_on_a_store_in_use_connects_nowhere_and_says_so(
    tmp_path: Path, mqtt_broker: MqttBroker, uavsched_daemon: Daemon
) -> None:
    first = uavsched_daemon
    client_id = first.config.mqtt.client_id
    assert client_id is not None
    assert connections(mqtt_broker, client_id) == 1  # the first daemon's own
    same = write_config(tmp_path / "same.yaml", first)
    # Another fleet, other vehicles, the same store file (the probe's fleet B).
    other = write_config(
        tmp_path / "other.yaml",
        first,
        fleet_id="other",
        vehicles=[{"id": "b1", "url": "udpin://127.0.0.1:9", "system_id": 7}],
        mqtt={"url": mqtt_broker.url, "client_id": "uavsched-other"},
    )
    for config in (same, other):
        line = one_line(await cli("run", "--config", str(config)))
        assert str(first.config.store_path) in line
        assert f"in use by process {os.getpid()}" in line  # the first daemon runs in this process
    # Nothing connected: no second connection under either id, the first daemon's session intact.
    assert connections(mqtt_broker, client_id) == 1
    assert connections(mqtt_broker, "uavsched-other") == 0
    assert first.bus.connected
    assert (first.bus.counters.connects, first.bus.counters.sessions_lost) == (1, 0)
    # Read-only tools are not held off by the lock.
    done = await cli("status", "--config", str(same), "--json")
    assert done.returncode == 0, done.stderr


@pytest.mark.mqtt_broker("mosquitto")
async def test_a_daemon_of_another_fleet_is_refused_its_store(
    tmp_path: Path, mqtt_broker: MqttBroker
) -> None:
    store = tmp_path / "store.db"
    TaskStore.open(store, fleet_id="north").close()  # north's daemon ran here before
    config = tmp_path / "south.yaml"
    data = {
        "fleet_id": "south",
        "origin": {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0},
        "area": {"width_m": 2000.0, "height_m": 1500.0},
        "vehicles": [{"id": "v1", "url": "udpin://127.0.0.1:9"}],
        "stations": [{"id": "s1", "lat_deg": 47.40, "lon_deg": 8.55}],
        "mqtt": {"url": mqtt_broker.url, "client_id": "uavsched-south"},
        "policy": "greedy",
        "store_path": str(store),
    }
    config.write_text(yaml.safe_dump(data), encoding="utf-8")
    for command in ("run", "status"):
        line = one_line(await cli(command, "--config", str(config)))
        assert str(store) in line
        assert "belongs to fleet 'north', not 'south'" in line
    assert connections(mqtt_broker, "uavsched-south") == 0
