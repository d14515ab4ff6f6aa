"""An anonymous broker: the daemon's fixed client id is all that holds its session there, so a
daemon that connects without credentials says so at start-up, with what to set. Against a real
mosquitto (anonymous, and with users)."""

from __future__ import annotations

import logging
import uuid

import pytest

from scheduler.bus import MqttBus
from uavsched_testing.brokers import MqttBroker
from uavsched_testing.fleet import FleetHandle
from uavsched_testing.plugin import DaemonFactory

WARNING_TEXT = "without credentials"


def anonymous_warnings(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [
        r.getMessage()
        for r in caplog.records
        if r.name == "scheduler.bus" and r.levelno == logging.WARNING and WARNING_TEXT in r.getMessage()
    ]


@pytest.mark.mqtt_broker("mosquitto")
@pytest.mark.mock_fleet(1, seed=0, speedup=50.0)
async def test_a_daemon_on_an_anonymous_broker_warns_once_and_says_what_to_set(
    caplog: pytest.LogCaptureFixture,
    mqtt_broker: MqttBroker,
    mock_fleet: FleetHandle,
    uavsched_daemon_factory: DaemonFactory,
) -> None:
    caplog.set_level(logging.INFO, logger="scheduler.bus")
    daemon = await uavsched_daemon_factory(mock_fleet)  # the broker has no users: no login
    assert daemon.config.mqtt.username is None
    assert daemon.bus.connected
    warnings = anonymous_warnings(caplog)
    assert len(warnings) == 1, warnings
    (warning,) = warnings
    assert repr(daemon.config.mqtt.client_id) in warning
    assert "takes over this session" in warning
    for setting in ("mqtt.username", "mqtt.password_file", "UAVSCHED_MQTT__PASSWORD", "mqtt.cert_file"):
        assert setting in warning


@pytest.mark.mqtt_broker("mosquitto", users={"uavsched-demo": "daemon-pw"})
async def test_a_bus_that_logs_in_does_not_warn(
    caplog: pytest.LogCaptureFixture, mqtt_broker: MqttBroker
) -> None:
    caplog.set_level(logging.INFO, logger="scheduler.bus")
    bus = MqttBus(
        mqtt_broker.host,
        mqtt_broker.port,
        client_id=f"uavsched-demo-{uuid.uuid4().hex[:8]}",
        username="uavsched-demo",
        password="daemon-pw",
    )
    async with bus:
        await bus.wait_connected(timeout_s=10.0)
    assert bus.counters.connects == 1
    assert anonymous_warnings(caplog) == []


@pytest.mark.mqtt_broker("mosquitto")
async def test_a_short_lived_client_holds_no_session_and_does_not_warn(
    caplog: pytest.LogCaptureFixture, mqtt_broker: MqttBroker
) -> None:
    caplog.set_level(logging.INFO, logger="scheduler.bus")
    # As `uavsched submit` connects: a clean session, nothing kept for it that could be taken.
    bus = MqttBus(
        mqtt_broker.host,
        mqtt_broker.port,
        client_id=f"submit-{uuid.uuid4().hex[:8]}",
        persistent_session=False,
    )
    async with bus:
        await bus.wait_connected(timeout_s=10.0)
    assert bus.counters.connects == 1
    assert anonymous_warnings(caplog) == []
