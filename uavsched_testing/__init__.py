"""uavsched's testing kit: fixtures (the pytest plugin) and helpers for asyncio integration tests.

    from uavsched_testing import FleetHandle, StatusLog, submit

The pytest fixtures come from `uavsched_testing.plugin`, registered as the `uavsched`
pytest11 entry point (nothing to import). Names are loaded on first use, so that the
plugin, imported by every pytest run, does not pay for the daemon's imports up front.
See docs/testing.md.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from uavsched_testing.brokers import (
        BrokerChoice,
        BrokerKind,
        BrokerUnavailable,
        MosquittoBroker,
        MqttBroker,
        free_port,
        free_udp_port,
        mosquitto_available,
        start_broker,
    )
    from uavsched_testing.daemon import daemon_config, run_daemon, submit, vehicles_ready
    from uavsched_testing.fleet import FleetHandle, start_fleet
    from uavsched_testing.plugin import BrokerFactory, DaemonFactory, FleetFactory
    from uavsched_testing.statuses import SETTLED, TERMINAL, StatusLog, check_sequence, watch_statuses
    from uavsched_testing.waiting import WaitTimeout, wait_until

_WHERE: dict[str, tuple[str, ...]] = {
    "brokers": (
        "BrokerChoice",
        "BrokerKind",
        "BrokerUnavailable",
        "MosquittoBroker",
        "MqttBroker",
        "free_port",
        "free_udp_port",
        "mosquitto_available",
        "start_broker",
    ),
    "daemon": ("daemon_config", "run_daemon", "submit", "vehicles_ready"),
    "fleet": ("FleetHandle", "start_fleet"),
    "plugin": ("BrokerFactory", "DaemonFactory", "FleetFactory"),
    "statuses": ("SETTLED", "TERMINAL", "StatusLog", "check_sequence", "watch_statuses"),
    "waiting": ("WaitTimeout", "wait_until"),
}
_MODULE_OF = {name: module for module, names in _WHERE.items() for name in names}

__all__ = [
    "SETTLED",
    "TERMINAL",
    "BrokerChoice",
    "BrokerFactory",
    "BrokerKind",
    "BrokerUnavailable",
    "DaemonFactory",
    "FleetFactory",
    "FleetHandle",
    "MosquittoBroker",
    "MqttBroker",
    "StatusLog",
    "WaitTimeout",
    "check_sequence",
    "daemon_config",
    "free_port",
    "free_udp_port",
    "mosquitto_available",
    "run_daemon",
    "start_broker",
    "start_fleet",
    "submit",
    "vehicles_ready",
    "wait_until",
    "watch_statuses",
]


def __getattr__(name: str) -> Any:
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value  # once loaded, a plain attribute
    return value


def __dir__() -> list[str]:
    return __all__
