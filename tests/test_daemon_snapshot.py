"""One snapshot: the daemon's `FleetView` and the simulator's world build the same `FleetSnapshot`.

A recorded state — the simulator's world at decision epochs where vehicles charge on pads
and wait for one — is told to the daemon's fleet view the way telemetry would tell it
(`VehicleState`s: position, charge, charging or not, on the ground or in the air, each
vehicle's job); its snapshot is then held equal to the world's, field by field: the
stations' busy pads, queues, pad free times and charge knee included (which the daemon used
to fill with 0, nothing and a literal 0.8).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import mavlink_bridge as mb
from mavlink_bridge.state import LandedState
from mock_vehicle.geo import GeoOrigin
from mock_vehicle.scenarios import Scenario, generate
from policies.estimates import spec_costs
from policies.greedy import GreedyConfig, GreedyPolicy
from policies.interface import FleetSnapshot, VehicleStatus
from policies.sim import EventSimulator
from scheduler.config import DaemonConfig
from scheduler.fleet_view import FleetView
from scheduler.records import Job, TrackedVehicle
from scheduler.store import StoredTask, TaskState

TARGET_SOC = GreedyConfig().charge_target_soc


class Recording:
    """Greedy, keeping every snapshot it was shown."""

    name = "recording"

    def __init__(self) -> None:
        self.inner = GreedyPolicy()
        self.seen: list[FleetSnapshot] = []

    def reset(self, seed: int) -> None:
        self.inner.reset(seed)

    def decide(self, snapshot: FleetSnapshot) -> Any:
        self.seen.append(snapshot)
        return self.inner.decide(snapshot)


def _config(scenario: Scenario, tmp_path: Path) -> DaemonConfig:
    geo = GeoOrigin(scenario.origin.lat_deg, scenario.origin.lon_deg, scenario.origin.alt_m)
    stations = []
    for st in scenario.stations:
        lat, lon, _ = geo.to_geodetic(st.east_m, st.north_m)
        entry: dict[str, Any] = {"id": st.id, "lat_deg": lat, "lon_deg": lon, "pads": st.pads}
        entry["charge_power_w"] = st.charge_power_w
        entry["cv_knee_soc"] = st.cv_knee_soc
        if st.swap_time_s is not None:
            entry["swap_time_s"] = st.swap_time_s
        stations.append(entry)
    return DaemonConfig.model_validate(
        {
            "fleet_id": "snap",
            "origin": scenario.origin.model_dump(),
            "area": scenario.area.model_dump(),
            "vehicles": [
                {
                    "id": v.id,
                    "url": "udpin://127.0.0.1:14550",
                    "system_id": i + 1,
                    "state_of_health": v.state_of_health,
                }
                for i, v in enumerate(scenario.fleet.vehicles)
            ],
            "stations": stations,
            "mqtt": {"url": "mqtt://127.0.0.1:1883"},
            "store_path": str(tmp_path / "store.db"),
            "vehicle_spec": scenario.fleet.spec.model_dump(),
            "policy": "greedy",
        },
    )


@dataclass
class RecordedHost:
    """The part of the daemon a `FleetView` reads, holding a recorded state."""

    config: DaemonConfig
    vehicles: dict[str, TrackedVehicle]
    stations: dict[str, Any]
    socs: dict[str, float] = field(default_factory=dict)

    def planning_soc(self, tv: TrackedVehicle) -> float:
        return self.socs[tv.id]


class RecordedVehicle:
    """A bridge vehicle that only has a state."""

    def __init__(self, state: mb.VehicleState) -> None:
        self.state = state


def _told(snap: FleetSnapshot, config: DaemonConfig) -> tuple[RecordedHost, list[StoredTask]]:
    """The world's snapshot as the daemon would hear it over MAVLink."""
    geo = config.geo()
    stations = {s.id: (s, *config.to_local(s.lat_deg, s.lon_deg)) for s in config.stations}
    host = RecordedHost(config, {}, stations)
    gust_var = snap.gust_std_m_s**2
    charge_targets = {st.id: st for st in snap.stations}
    for i in range(len(snap.fleet.ids)):
        v = snap.fleet.view(i)
        lat, lon, _ = geo.to_geodetic(v.east_m, v.north_m)
        airborne = v.alt_m > 0.0
        state = mb.VehicleState(
            i + 1,
            lat_deg=lat,
            lon_deg=lon,
            rel_alt_m=v.alt_m,
            vel_east_m_s=v.vel_east_m_s,
            vel_north_m_s=v.vel_north_m_s,
            battery_remaining_pct=v.soc * 100.0,
            battery_charge_state=7 if v.status is VehicleStatus.CHARGING else 1,
            landed_state=LandedState.IN_AIR if airborne else LandedState.ON_GROUND,
            armed=airborne,
            wind_east_m_s=snap.wind_east_m_s,
            wind_north_m_s=snap.wind_north_m_s,
            wind_var_horiz_m2_s2=gust_var,
        )
        entry = next(e for e in config.vehicles if e.id == v.id)
        tv = TrackedVehicle(entry, vehicle=RecordedVehicle(state))  # type: ignore[arg-type]
        if v.task_id is not None:
            tv.job = Job("serve", task_id=v.task_id)
        elif v.status in (VehicleStatus.CHARGING, VehicleStatus.QUEUED):
            # Greedy sent it there, with its charge target (a swap fills the pack).
            swap = charge_targets[v.station_id or ""].swap_time_s is not None
            tv.job = Job("charge", station_id=v.station_id, target_soc=1.0 if swap else TARGET_SOC)
        host.vehicles[v.id] = tv
        host.socs[v.id] = v.soc
    tasks = [
        StoredTask(
            id=t.id,
            lat_deg=0.0,
            lon_deg=0.0,
            alt_m=30.0,
            east_m=t.east_m,
            north_m=t.north_m,
            release_s=t.release_s,
            deadline_s=t.deadline_s,
            service_s=t.service_s,
            priority=t.priority,
            state=TaskState.ASSIGNED if t.assigned_to else TaskState.ACCEPTED,
            vehicle_id=t.assigned_to,
            reason=None,
            created_unix=0.0,
            updated_unix=0.0,
        )  # fmt: skip
        for t in snap.tasks
    ]
    return host, tasks


def _epochs_with_pads_in_use() -> list[FleetSnapshot]:
    scenario = generate("multi_constraint", 10, 3)
    policy = Recording()
    EventSimulator(scenario, policy, 3).run()
    busy = [s for s in policy.seen if any(st.pads_busy for st in s.stations)]
    assert busy, "the recorded episode must have vehicles on pads"
    return busy[:: max(1, len(busy) // 8)]


@pytest.mark.parametrize("epoch", range(4))
def test_the_daemons_snapshot_equals_the_simulators_on_a_recorded_state(epoch: int, tmp_path: Path) -> None:
    scenario = generate("multi_constraint", 10, 3)
    recorded = _epochs_with_pads_in_use()[epoch]
    config = _config(scenario, tmp_path)
    host, tasks = _told(recorded, config)
    free = {vid for vid, f in zip(recorded.fleet.ids, recorded.fleet.free, strict=True) if f}
    view = FleetView(host)  # type: ignore[arg-type]
    told = view.snapshot(recorded.time_s, tasks, lambda tv: tv.id in free)

    assert told.time_s == recorded.time_s
    assert told.fleet.ids == recorded.fleet.ids
    np.testing.assert_allclose(told.fleet.east_m, recorded.fleet.east_m, atol=0.05)
    np.testing.assert_allclose(told.fleet.north_m, recorded.fleet.north_m, atol=0.05)
    np.testing.assert_allclose(told.fleet.soc, recorded.fleet.soc)
    np.testing.assert_array_equal(told.fleet.free, recorded.fleet.free)
    for mine, theirs in zip(told.stations, recorded.stations, strict=True):
        assert mine.id == theirs.id
        assert mine.pads == theirs.pads
        assert mine.pads_busy == theirs.pads_busy, (mine, theirs)
        assert mine.queue_length == theirs.queue_length, (mine, theirs)
        assert mine.cv_knee_soc == theirs.cv_knee_soc
        assert mine.charge_power_w == theirs.charge_power_w
        assert mine.swap_time_s == theirs.swap_time_s
        assert len(mine.pad_free_at_s) == len(theirs.pad_free_at_s)
        # The daemon counts a charge from when it first saw it (here: now); a CC-CV charge
        # ends at the same time counted either way.
        for a, b in zip(sorted(mine.pad_free_at_s), sorted(theirs.pad_free_at_s), strict=True):
            assert math.isfinite(a)
            assert a == pytest.approx(b, abs=1.0)
    np.testing.assert_array_equal(
        [v.status for v in told.vehicles if v.station_id],
        [v.status for v in recorded.vehicles if v.station_id],
    )
    assert [t.id for t in told.tasks] == [t.id for t in recorded.tasks]
    assert told.wind_east_m_s == pytest.approx(recorded.wind_east_m_s)
    assert told.gust_std_m_s == pytest.approx(recorded.gust_std_m_s)
    assert spec_costs(told.spec) == spec_costs(recorded.spec)
