"""`uavsched broker` (the embedded broker for trying the daemon: loopback, no credentials) and the
shipped development mosquitto config, each logged in to with examples/fleet.yaml's `mqtt` as it is."""

from __future__ import annotations

import asyncio
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from scheduler.bus import MqttBus
from scheduler.cli_broker import is_loopback
from scheduler.config import load_config
from uavsched_testing.brokers import MosquittoBroker, accepts_connections, free_port

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE_FLEET = ROOT / "examples" / "fleet.yaml"
DEV_CONF = ROOT / "examples" / "mosquitto" / "dev.conf"


def uavsched(*args: str) -> list[str]:
    return [sys.executable, "-m", "scheduler.cli", *args]


async def round_trip(port: int) -> bytes:
    """Log in with examples/fleet.yaml's own `mqtt` settings (moved to `port`), as the daemon
    would (persistent session, its client id), and get back what it publishes."""
    config = load_config(EXAMPLE_FLEET, env={"UAVSCHED_MQTT__URL": f"mqtt://127.0.0.1:{port}"})
    mq = config.mqtt
    got: asyncio.Future[bytes] = asyncio.get_running_loop().create_future()

    async def on_message(topic: str, payload: bytes) -> None:
        if not got.done():
            got.set_result(payload)

    bus = MqttBus(
        mq.host, mq.port, client_id=mq.client_id or "t", username=mq.username, password=mq.password_value()
    )
    bus.subscribe("uavsched/demo/events", on_message)
    async with bus:
        await bus.wait_connected(10.0)
        await bus.publish("uavsched/demo/events", b"hello", qos=1)
        return await asyncio.wait_for(got, 10.0)


def test_broker_serves_the_example_fleet_file_and_stops_on_ctrl_c() -> None:
    port = free_port()
    proc = subprocess.Popen(
        uavsched("broker", "--port", str(port)), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        deadline = time.monotonic() + 30.0
        while not accepts_connections(port):
            assert proc.poll() is None, proc.communicate()[1]
            assert time.monotonic() < deadline, "the broker did not listen within 30 s"
            time.sleep(0.1)
        assert asyncio.run(round_trip(port)) == b"hello"
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=15)
    assert proc.returncode == 0, err
    said = out + err
    # One line saying where, and what it is for: trying, with mosquitto for anything else.
    assert re.search(
        rf"MQTT broker on mqtt://127\.0\.0\.1:{port}, for trying uavsched .*loopback only.*mosquitto", said
    )


def test_broker_refuses_to_listen_beyond_loopback() -> None:
    proc = subprocess.run(uavsched("broker", "--host", "0.0.0.0"), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "loopback only" in proc.stderr
    assert "mosquitto" in proc.stderr


def test_broker_on_a_taken_port_says_so_and_how_to_pick_another() -> None:
    port = free_port()
    first = subprocess.Popen(
        uavsched("broker", "--port", str(port)), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        deadline = time.monotonic() + 30.0
        while not accepts_connections(port):
            assert first.poll() is None, first.communicate()[1]
            assert time.monotonic() < deadline
            time.sleep(0.1)
        second = subprocess.run(
            uavsched("broker", "--port", str(port)), capture_output=True, text=True, timeout=60
        )
    finally:
        first.send_signal(signal.SIGINT)
        first.communicate(timeout=15)
    assert second.returncode == 2
    assert f"cannot start the MQTT broker on 127.0.0.1:{port}" in second.stderr
    assert "--port N picks another" in second.stderr


@pytest.mark.parametrize(
    ("host", "loopback"),
    [
        ("127.0.0.1", True),
        ("127.3.2.1", True),
        ("::1", True),
        ("localhost", True),
        ("0.0.0.0", False),
        ("10.0.0.5", False),
        ("example.org", False),
    ],
)
def test_loopback_hosts(host: str, loopback: bool) -> None:
    assert is_loopback(host) is loopback


def test_the_development_mosquitto_config_lets_the_example_fleet_file_in() -> None:
    """Fails (does not skip) without mosquitto: `make test` installs it."""
    text = DEV_CONF.read_text(encoding="utf-8")
    assert re.search(r"^listener 1883 127\.0\.0\.1$", text, re.M)  # loopback only
    assert re.search(r"^max_queued_messages 100000$", text, re.M)  # the daemon's headroom (docs/daemon.md)
    with MosquittoBroker.from_config(DEV_CONF) as broker:
        assert asyncio.run(round_trip(broker.ports[1883])) == b"hello"
