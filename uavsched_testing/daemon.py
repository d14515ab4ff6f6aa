"""The daemon under test: a config for a mock fleet and a broker, a running daemon, submitting tasks.

config = daemon_config(fleet, broker, tmp_path / "store.db", thresholds={"battery_critical_pct": 20})
async with run_daemon(config) as daemon:       # returns once every vehicle is attached
    status = await submit(daemon, fleet.task("t1", 2300.0, 2000.0, deadline_in_s=900.0))
"""

from __future__ import annotations

import contextlib
import secrets
from collections.abc import AsyncIterator, Mapping
from pathlib import Path
from typing import Any

from policies.interface import Policy
from scheduler.config import DaemonConfig
from scheduler.daemon import Daemon
from scheduler.mqtt_api import TaskStatusMsg, TaskSubmit
from scheduler.submit import submit_with
from uavsched_testing.brokers import MqttBroker
from uavsched_testing.defaults import ATTACH_TIMEOUT_S, DEFAULT_FLEET_ID, TEST_WATCHDOG_S
from uavsched_testing.fleet import FleetHandle, vehicle_id
from uavsched_testing.waiting import wait_until


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """`over` on top of `base`: mappings merge key by key, anything else (lists too) replaces."""
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _merge(dict(out[key]), value)
        else:
            out[key] = value
    return out


def daemon_config(
    fleet: FleetHandle,
    broker: MqttBroker,
    store_path: Path | str,
    *,
    fleet_id: str = DEFAULT_FLEET_ID,
    **overrides: Any,
) -> DaemonConfig:
    """A validated `DaemonConfig` for `fleet` on `broker`, storing tasks in `store_path`.

    From the fleet's scenario: origin, area, stations, `vehicle_spec`, one vehicle entry
    per mock vehicle (its id, `fleet.mavlink_url`, its system id, its state of health);
    `time_scale` is the fleet's speedup, `watchdog_s` 0.5, `policy` greedy. The MQTT
    client id is unique per call; on a broker with users the daemon logs in as the first.
    `overrides` are config fields on top (`policy="my.ckpt"`, `mqtt={"password": ...}`):
    a mapping merges into the section, anything else replaces the value.
    """
    scenario = fleet.scenario
    stations = []
    for st in scenario.stations:
        lat, lon = fleet.to_geodetic(st.east_m, st.north_m)
        station: dict[str, Any] = {"id": st.id, "lat_deg": lat, "lon_deg": lon, "pads": st.pads}
        if st.swap_time_s is not None:
            station["swap_time_s"] = st.swap_time_s
        else:
            station["charge_power_w"] = st.charge_power_w
        station["cv_knee_soc"] = st.cv_knee_soc
        stations.append(station)
    mqtt: dict[str, Any] = {"url": broker.url, "client_id": f"uavsched-{fleet_id}-{secrets.token_hex(4)}"}
    if broker.users:
        mqtt["username"], mqtt["password"] = next(iter(broker.users.items()))
    data: dict[str, Any] = {
        "fleet_id": fleet_id,
        "origin": scenario.origin.model_dump(),
        "area": scenario.area.model_dump(),
        "vehicles": [
            {
                "id": vehicle_id(v),
                "url": fleet.mavlink_url,
                "system_id": v.sysid,
                "state_of_health": v.setup.state_of_health,
            }
            for v in fleet.vehicles
        ],
        "stations": stations,
        "mqtt": mqtt,
        "policy": "greedy",
        "store_path": str(store_path),
        "time_scale": fleet.speedup,
        "vehicle_spec": scenario.fleet.spec.model_dump(),
        "watchdog_s": TEST_WATCHDOG_S,
    }
    return DaemonConfig.model_validate(_merge(data, overrides))


def vehicles_ready(daemon: Daemon) -> bool:
    """Every configured vehicle heard and its restart recovery done: the daemon may give it work."""
    return all(tv.vehicle is not None and not tv.recovering for tv in daemon.vehicles.values())


@contextlib.asynccontextmanager
async def run_daemon(
    config: DaemonConfig,
    *,
    policy: Policy | None = None,
    wait_for_vehicles_s: float | None = ATTACH_TIMEOUT_S,
) -> AsyncIterator[Daemon]:
    """The daemon running for the duration of the block (stopped cleanly when it ends).

    Waits up to `wait_for_vehicles_s` (None: not at all) for every vehicle to be attached,
    so a test's first task finds the fleet ready. `policy` replaces `config.policy` with an
    object (a stub policy, say). Refused MQTT credentials raise `BusAuthError` on entry.
    """
    async with Daemon(config, policy=policy) as daemon:
        if wait_for_vehicles_s is not None:
            await wait_until(
                lambda: vehicles_ready(daemon),
                wait_for_vehicles_s,
                what="every vehicle attached to the daemon",
                detail=lambda: "missing: "
                + ", ".join(i for i, tv in daemon.vehicles.items() if tv.vehicle is None or tv.recovering),
            )
        yield daemon


async def submit(
    target: Daemon | DaemonConfig, task: TaskSubmit, *, timeout_s: float = 10.0
) -> TaskStatusMsg:
    """Submit `task` over MQTT as a client would (`uavsched submit`) and return the daemon's
    first answer (`accepted`, `rejected`, or the current state of a known id).

    The broker, credentials and fleet id come from the daemon's config. Raises
    `SubmitTimeout` when no answer comes within `timeout_s`.
    """
    config = target.config if isinstance(target, Daemon) else target
    return await submit_with(config.mqtt, config.fleet_id, task, timeout_s=timeout_s)
