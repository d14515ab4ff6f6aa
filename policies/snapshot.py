"""One builder of the policies' `FleetSnapshot`, for the simulators' world and for the daemon.

Both describe what they know in the small typed records below — each vehicle
(`VehicleState`: where it is, its charge, status, task and station, and on a pad
its `PadCharge`), each station (`StationState`: its pads, its charger, who is on
its pads and who waits), the open tasks, the vehicle spec and the wind
(`WindEstimate`) — and everything derived is computed here, once, the same way:
busy pads, queue length, when each busy pad frees up (the charger physics of
`mock_vehicle.physics.charging`) and the charge knee (the station's own
charger). Nothing here imports the daemon: scheduler -> policies -> mock_vehicle.

`build_snapshot` takes one record per vehicle (the daemon's path);
`snapshot_from_fleet` takes the fleet already as columns (`FleetArrays`, the
simulator's path, which projects every vehicle at once) and the pad charges by
vehicle id. Both end in the same station derivation.

How the daemon calls it (its snapshot is `FleetView.snapshot(now, open_tasks, free)` in
`scheduler/fleet_view.py`), for each tracked vehicle `tv` whose `tv.state` (`s`) is known:

- `VehicleState(id=tv.id, east_m, north_m` = `self.local(s)`, `alt_m` =
  `s.rel_alt_m` in the air (0.0 on the ground or when NaN), `soc` =
  `self.host.planning_soc(tv)` (0.0 when NaN), `state_of_health` =
  `tv.entry.state_of_health`, `usable_capacity_wh` =
  `usable_capacity_wh(spec.battery, tv.entry.state_of_health)`, `status` as it
  is worked out today, `free` = `free(tv)`, `task_id` = `tv.job.task_id` (None
  without a job), `station_id` = `self.at_station(tv)`, `vel_east_m_s` /
  `vel_north_m_s` = `s.vel_east_m_s` / `s.vel_north_m_s` (0.0 when NaN),
  `charge` = on a pad (`self.charging(tv)` and `self.at_station(tv)` not None):
  `PadCharge(target_soc=tv.job.target_soc)` with a charge job,
  `PadCharge(target_soc=0.99)` without one (the mock's pad charges to 0.99),
  and, if the daemon records it, `started_s` / `soc_at_start` = the mission
  time and the charge when `battery_charge_state` turned CHARGING (needed for a
  swap station, whose swap otherwise counts from now); None off a pad.
- `StationState(id=sid, east_m, north_m` from `self.host.stations[sid]`,
  `pads` = `st.pads`, `charger` = `ChargerParams(st.charge_power_w,
  st.swap_time_s)` (the knee is `DEFAULT_CV_KNEE_SOC`, 0.8, until
  `StationEntry` has a `cv_knee_soc` to pass as the third argument), `charging`
  = the ids of the vehicles on its pads (as above), `queued` = the ids of the
  vehicles landed at it and not charging whose pad is still to come (a charge
  job at that station, or a charge below 0.99, which the mock's pad queue holds).
- `tasks` = the `TaskView`s built today; `spec` = `self.host.config.vehicle_spec`;
  `wind` = `WindEstimate(*fleet_wind(...))`; `time_s` = `now`; then
  `build_snapshot(now, vehicles, stations, tasks, spec, wind)`.

The station then reports `pads_busy` = len(charging), `queue_length` =
len(queued), `pad_free_at_s` from each charge, and `cv_knee_soc` from the charger.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from mock_vehicle.physics.charging import ChargerParams, charge_time_s
from mock_vehicle.scenarios.model import VehicleSpec
from policies.interface import FleetArrays, FleetSnapshot, StationView, TaskView, VehicleStatus


class SnapshotInputError(ValueError):
    """A station lists a vehicle on its pads that the fleet lacks, or that has no pad charge."""


@dataclass(frozen=True, slots=True)
class PadCharge:
    """A vehicle's charge on a pad: what tells when its pad frees up.

    With `started_s` and `soc_at_start` (when it got the pad, on the snapshot's clock,
    and its charge then) the pad frees at `started_s` + the charger's time from
    `soc_at_start` to `target_soc`; without them, at the snapshot's time + the time
    from the vehicle's charge now (a swap then counts from now)."""

    target_soc: float
    started_s: float | None = None
    soc_at_start: float | None = None


@dataclass(frozen=True, slots=True)
class VehicleState:
    """One vehicle as its keeper knows it (the simulator's world, the daemon's telemetry)."""

    id: str
    east_m: float
    north_m: float
    alt_m: float
    soc: float
    state_of_health: float
    usable_capacity_wh: float
    status: VehicleStatus
    free: bool
    task_id: str | None = None
    station_id: str | None = None
    vel_east_m_s: float = 0.0
    vel_north_m_s: float = 0.0
    charge: PadCharge | None = None  # on a pad only


@dataclass(frozen=True, slots=True)
class StationState:
    """One station: its pads and charger, the vehicles on its pads and those waiting for one."""

    id: str
    east_m: float
    north_m: float
    pads: int
    charger: ChargerParams
    charging: tuple[str, ...] = ()
    queued: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class WindEstimate:
    east_m_s: float = 0.0
    north_m_s: float = 0.0
    gust_std_m_s: float = 0.0


@lru_cache(maxsize=4096)
def _end_from_start_s(
    started_s: float, soc_at_start: float, target_soc: float, capacity_wh: float, charger: ChargerParams
) -> float:
    # Asked again at every snapshot while the charge lasts: the answer never changes.
    return started_s + charge_time_s(soc_at_start, target_soc, capacity_wh, charger)


def pad_free_at_s(
    charge: PadCharge, soc_now: float, capacity_wh: float, charger: ChargerParams, time_s: float
) -> float:
    """When the pad of a vehicle charging as `charge` says frees up (absolute seconds)."""
    if charge.started_s is not None and charge.soc_at_start is not None:
        return _end_from_start_s(
            charge.started_s, charge.soc_at_start, charge.target_soc, capacity_wh, charger
        )
    return time_s + charge_time_s(soc_now, charge.target_soc, capacity_wh, charger)


def station_views(
    time_s: float,
    fleet: FleetArrays,
    charges: Mapping[str, PadCharge],
    stations: Sequence[StationState],
    vehicle_index: Mapping[str, int] | None = None,
) -> tuple[StationView, ...]:
    """The stations as the policies see them; a station's charging vehicles are looked up in
    `fleet` (by `vehicle_index`, the rows of `fleet.ids`, when the caller keeps one)."""
    index = vehicle_index
    if index is None:
        index = {vid: i for i, vid in enumerate(fleet.ids)} if any(st.charging for st in stations) else {}
    views = []
    for st in stations:
        ends = []
        for vid in st.charging:
            i = index.get(vid)
            charge = charges.get(vid)
            if i is None or charge is None:
                what = "not in the fleet" if i is None else "without a pad charge"
                raise SnapshotInputError(f"station {st.id!r}: vehicle {vid!r} on a pad is {what}")
            soc, cap_wh = float(fleet.soc[i]), float(fleet.usable_capacity_wh[i])
            ends.append(pad_free_at_s(charge, soc, cap_wh, st.charger, time_s))
        views.append(
            StationView(
                st.id,
                st.east_m,
                st.north_m,
                st.pads,
                len(st.charging),
                len(st.queued),
                st.charger.charge_power_w,
                st.charger.swap_time_s,
                st.charger.cv_knee_soc,
                tuple(sorted(ends)),
            )
        )
    return tuple(views)


def snapshot_from_fleet(
    time_s: float,
    fleet: FleetArrays,
    charges: Mapping[str, PadCharge],
    stations: Sequence[StationState],
    tasks: Sequence[TaskView],
    spec: VehicleSpec,
    wind: WindEstimate,
    vehicle_index: Mapping[str, int] | None = None,
) -> FleetSnapshot:
    """The snapshot from the fleet as columns and the pad charges by vehicle id
    (`vehicle_index`: the row of each id in `fleet.ids`, if the caller keeps one)."""
    return FleetSnapshot(
        time_s=time_s,
        fleet=fleet,
        tasks=tuple(tasks),
        stations=station_views(time_s, fleet, charges, stations, vehicle_index),
        spec=spec,
        wind_east_m_s=wind.east_m_s,
        wind_north_m_s=wind.north_m_s,
        gust_std_m_s=wind.gust_std_m_s,
    )


def fleet_arrays(vehicles: Sequence[VehicleState]) -> FleetArrays:
    """The vehicles as the snapshot's parallel arrays, in the order given."""

    def col(name: str) -> np.ndarray[tuple[int], np.dtype[np.float64]]:
        return np.array([getattr(v, name) for v in vehicles], dtype=np.float64)

    return FleetArrays(
        ids=tuple(v.id for v in vehicles),
        east_m=col("east_m"),
        north_m=col("north_m"),
        alt_m=col("alt_m"),
        vel_east_m_s=col("vel_east_m_s"),
        vel_north_m_s=col("vel_north_m_s"),
        soc=col("soc"),
        state_of_health=col("state_of_health"),
        usable_capacity_wh=col("usable_capacity_wh"),
        free=np.array([v.free for v in vehicles], dtype=np.bool_),
        status=tuple(v.status for v in vehicles),
        task_id=tuple(v.task_id for v in vehicles),
        station_id=tuple(v.station_id for v in vehicles),
    )


def build_snapshot(
    time_s: float,
    vehicles: Sequence[VehicleState],
    stations: Sequence[StationState],
    tasks: Sequence[TaskView],
    spec: VehicleSpec,
    wind: WindEstimate,
) -> FleetSnapshot:
    """The snapshot from one record per vehicle (see the module docstring for the daemon's inputs)."""
    charges = {v.id: v.charge for v in vehicles if v.charge is not None}
    return snapshot_from_fleet(time_s, fleet_arrays(vehicles), charges, stations, tasks, spec, wind)
