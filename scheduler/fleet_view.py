"""The daemon's view of its fleet: where each vehicle is, the station it sits on, whether it
charges, the stations' pads, and the policies' `FleetSnapshot` built from all of it."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable

import mavlink_bridge as mb
from mock_vehicle.physics.battery import usable_capacity_wh
from policies.interface import (
    FleetArrays,
    FleetSnapshot,
    StationView,
    TaskView,
    VehicleStatus,
    VehicleView,
)
from scheduler.host import DaemonHost
from scheduler.micro_exec import fleet_wind
from scheduler.records import NEAR_M, TrackedVehicle
from scheduler.store import StoredTask, TaskState
from scheduler.supervisor import StationFacts


class FleetView:
    def __init__(self, host: DaemonHost) -> None:
        self.host = host
        self._station_of: dict[str, tuple[mb.VehicleState, str | None]] = {}  # see at_station

    def local(self, s: mb.VehicleState) -> tuple[float, float]:
        if math.isnan(s.lat_deg):
            return (math.nan, math.nan)
        return self.host.config.to_local(s.lat_deg, s.lon_deg)

    def at_station(self, tv: TrackedVehicle) -> str | None:
        s = tv.state
        if s is None or s.in_air or math.isnan(s.lat_deg):
            return None
        # Asked for every vehicle once per station in each pass (the supervisor's and the
        # snapshot's pad counts): with 50 vehicles that was most of the event loop's time.
        # A VehicleState is replaced whole on every update, so the answer holds while it does.
        cached = self._station_of.get(tv.id)
        if cached is not None and cached[0] is s:
            return cached[1]
        east, north = self.local(s)
        found = next(
            (
                sid
                for sid, (_, se, sn) in self.host.stations.items()
                if math.hypot(se - east, sn - north) <= NEAR_M
            ),
            None,
        )
        self._station_of[tv.id] = (s, found)
        return found

    def charging(self, tv: TrackedVehicle) -> bool:
        s = tv.state
        return s is not None and s.battery_charge_state == 7  # MAV_BATTERY_CHARGE_STATE_CHARGING

    def station_facts(self) -> list[StationFacts]:
        busy = Counter(self.at_station(tv) for tv in self.host.vehicles.values() if self.charging(tv))
        return [
            StationFacts(sid, east, north, st.pads - busy[sid])
            for sid, (st, east, north) in self.host.stations.items()
        ]

    def snapshot(
        self, now: float, open_tasks: list[StoredTask], free: Callable[[TrackedVehicle], bool]
    ) -> FleetSnapshot:
        """The policies' view of the fleet at mission time `now`."""
        spec = self.host.config.vehicle_spec
        # Over its task (`in_progress`) a vehicle serves: the policies' estimates of when it
        # frees up, and AH-SMDP's status channel, read SERVING as the simulator reports it.
        serving = {t.vehicle_id for t in open_tasks if t.state == TaskState.IN_PROGRESS}
        views = []
        for tv in self.host.vehicles.values():
            s = tv.state
            if s is None:
                continue
            east, north = self.local(s)
            if not s.link_up:
                status = VehicleStatus.LOST
            elif tv.job is not None and tv.job.kind == "charge":
                status = VehicleStatus.CHARGING if self.charging(tv) else VehicleStatus.CRUISING
            elif tv.job is not None:
                status = VehicleStatus.SERVING if tv.id in serving else VehicleStatus.CRUISING
            elif self.charging(tv):
                status = VehicleStatus.CHARGING
            else:
                status = VehicleStatus.HOLDING if s.in_air else VehicleStatus.LANDED
            views.append(
                VehicleView(
                    tv.id,
                    east,
                    north,
                    0.0 if not s.in_air else (s.rel_alt_m if not math.isnan(s.rel_alt_m) else 0.0),
                    soc if not math.isnan(soc := self.host.planning_soc(tv)) else 0.0,
                    tv.entry.state_of_health,
                    usable_capacity_wh(spec.battery, tv.entry.state_of_health),
                    status,
                    free(tv),
                    tv.job.task_id if tv.job else None,
                    self.at_station(tv),
                    s.vel_east_m_s if not math.isnan(s.vel_east_m_s) else 0.0,
                    s.vel_north_m_s if not math.isnan(s.vel_north_m_s) else 0.0,
                )  # fmt: skip
            )
        tasks = tuple(
            TaskView(
                t.id, t.east_m, t.north_m, t.release_s, t.deadline_s, t.service_s, t.priority, t.vehicle_id
            )
            for t in open_tasks
        )
        facts = {f.id: f for f in self.station_facts()}
        stations = tuple(
            StationView(
                sid,
                east,
                north,
                st.pads,
                st.pads - facts[sid].pads_free,
                0,
                st.charge_power_w,
                st.swap_time_s,
                0.8,
            )
            for sid, (st, east, north) in self.host.stations.items()
        )
        wind = fleet_wind(tv.state for tv in self.host.vehicles.values())  # PX4's estimates (WIND_COV)
        return FleetSnapshot(now, FleetArrays.from_views(views), tasks, stations, spec, *wind)
