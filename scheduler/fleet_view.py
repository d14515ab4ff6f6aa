"""The daemon's view of its fleet: where each vehicle is, the station it sits on, whether it
charges, the stations' pads, and the policies' `FleetSnapshot` built from all of it."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable

import mavlink_bridge as mb
from mock_vehicle.physics.battery import usable_capacity_wh
from mock_vehicle.physics.charging import ChargerParams
from policies.interface import FleetSnapshot, TaskView, VehicleStatus
from policies.snapshot import PadCharge, StationState, WindEstimate, build_snapshot
from policies.snapshot import VehicleState as SnapshotVehicle
from scheduler.host import DaemonHost
from scheduler.micro_exec import fleet_wind
from scheduler.records import NEAR_M, TrackedVehicle
from scheduler.store import StoredTask, TaskState
from scheduler.supervisor import StationFacts

# A pad charges a vehicle with no charge job this far (the mock's pads, as PX4 docks do, stop
# at full less a margin).
PAD_FULL_SOC = 0.99


class FleetView:
    def __init__(self, host: DaemonHost) -> None:
        self.host = host
        self._station_of: dict[str, tuple[mb.VehicleState, str | None]] = {}  # see at_station
        # When (mission s) and at what charge each vehicle on a pad began charging there.
        self._charge_began: dict[str, tuple[float, float]] = {}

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
        """The policies' view of the fleet at mission time `now`, built by the simulators' own
        builder (`policies.snapshot`): pads busy, queues and pad free times worked out the same way."""
        spec = self.host.config.vehicle_spec
        # Over its task (`in_progress`) a vehicle serves: the policies' estimates of when it
        # frees up, and AH-SMDP's status channel, read SERVING as the simulator reports it.
        serving = {t.vehicle_id for t in open_tasks if t.state == TaskState.IN_PROGRESS}
        vehicles: list[SnapshotVehicle] = []
        on_pads: dict[str, list[str]] = {sid: [] for sid in self.host.stations}
        waiting: dict[str, list[str]] = {sid: [] for sid in self.host.stations}
        for tv in self.host.vehicles.values():
            s = tv.state
            if s is None:
                continue
            record = self._vehicle(tv, s, now, tv.id in serving, free(tv))
            vehicles.append(record)
            if record.station_id is not None and record.station_id in on_pads:
                if record.charge is not None:
                    on_pads[record.station_id].append(tv.id)
                elif (
                    tv.job is not None and tv.job.kind == "charge" and tv.job.station_id == record.station_id
                ):
                    waiting[record.station_id].append(tv.id)  # landed there, its pad still to come
        tasks = tuple(
            TaskView(
                t.id, t.east_m, t.north_m, t.release_s, t.deadline_s, t.service_s, t.priority, t.vehicle_id
            )
            for t in open_tasks
        )
        stations = [
            StationState(
                sid,
                east,
                north,
                st.pads,
                ChargerParams(st.charge_power_w, st.swap_time_s, st.cv_knee_soc),
                tuple(on_pads[sid]),
                tuple(waiting[sid]),
            )
            for sid, (st, east, north) in self.host.stations.items()
        ]
        wind = WindEstimate(*fleet_wind(tv.state for tv in self.host.vehicles.values()))  # WIND_COV
        return build_snapshot(now, vehicles, stations, tasks, spec, wind)

    def _vehicle(
        self, tv: TrackedVehicle, s: mb.VehicleState, now: float, serving: bool, free: bool
    ) -> SnapshotVehicle:
        spec = self.host.config.vehicle_spec
        east, north = self.local(s)
        charging = self.charging(tv)
        if not s.link_up:
            status = VehicleStatus.LOST
        elif tv.job is not None and tv.job.kind == "charge":
            queued = not s.in_air and self.at_station(tv) == tv.job.station_id  # down there, no pad yet
            status = (
                VehicleStatus.CHARGING
                if charging
                else VehicleStatus.QUEUED
                if queued
                else VehicleStatus.CRUISING
            )
        elif tv.job is not None:
            status = VehicleStatus.SERVING if serving else VehicleStatus.CRUISING
        elif charging:
            status = VehicleStatus.CHARGING
        else:
            status = VehicleStatus.HOLDING if s.in_air else VehicleStatus.LANDED
        soc = self.host.planning_soc(tv)
        station_id = self.at_station(tv)
        charge = None
        if charging and station_id is not None:
            began = self._charge_began.setdefault(tv.id, (now, soc))
            target = tv.job.target_soc if tv.job is not None and tv.job.kind == "charge" else PAD_FULL_SOC
            charge = PadCharge(target, started_s=began[0], soc_at_start=began[1])
        else:
            self._charge_began.pop(tv.id, None)
        return SnapshotVehicle(
            tv.id,
            east,
            north,
            0.0 if not s.in_air else (s.rel_alt_m if not math.isnan(s.rel_alt_m) else 0.0),
            soc if not math.isnan(soc) else 0.0,
            tv.entry.state_of_health,
            usable_capacity_wh(spec.battery, tv.entry.state_of_health),
            status,
            free,
            tv.job.task_id if tv.job else None,
            station_id,
            s.vel_east_m_s if not math.isnan(s.vel_east_m_s) else 0.0,
            s.vel_north_m_s if not math.isnan(s.vel_north_m_s) else 0.0,
            charge,
        )
