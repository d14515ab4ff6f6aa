"""The policies' view of the world: its vehicles, stations and open tasks as a
`FleetSnapshot`, built by `policies.snapshot` (the builder the daemon uses too)."""

from __future__ import annotations

import numpy as np

from mock_vehicle.scenarios.model import VehicleSpec
from policies.interface import FleetArrays, FleetSnapshot, FloatArray
from policies.sim.records import StationRT, TaskRT, VehicleRT
from policies.snapshot import PadCharge, StationState, WindEstimate, snapshot_from_fleet


class WorldView:
    """Builds the snapshot at a time from the world's records (held by reference: they change
    as the episode runs) and the fleet's positions and charge then, which the clock gives."""

    def __init__(
        self,
        vehicles: list[VehicleRT],
        stations: list[StationRT],
        tasks: list[TaskRT],
        open_tasks: dict[int, TaskRT],
        spec: VehicleSpec,
        wind: WindEstimate,
    ) -> None:
        self.vehicles, self.stations, self.tasks, self.open_tasks = vehicles, stations, tasks, open_tasks
        self.spec, self.wind = spec, wind
        self.vehicle_ids = tuple(v.id for v in vehicles)
        self.vehicle_row = {v.id: v.idx for v in vehicles}
        self.station_ids = tuple(s.spec.id for s in stations)
        self.soh = np.array([v.soh for v in vehicles])
        self.cap_wh = np.array([v.cap_wh for v in vehicles])

    def at(
        self, t: float, east: FloatArray, north: FloatArray, alt: FloatArray, soc: FloatArray
    ) -> FleetSnapshot:
        """The snapshot at t, the fleet at (east, north, alt, soc)."""
        vs = self.vehicles
        n = len(vs)
        ids = self.vehicle_ids
        station_ids = self.station_ids
        fleet = FleetArrays(
            ids=ids,
            east_m=east,
            north_m=north,
            alt_m=alt,
            vel_east_m_s=np.fromiter((v.vel_e for v in vs), np.float64, n),
            vel_north_m_s=np.fromiter((v.vel_n for v in vs), np.float64, n),
            soc=soc,
            state_of_health=self.soh,
            usable_capacity_wh=self.cap_wh,
            free=np.fromiter((v.free for v in vs), np.bool_, n),
            status=tuple(v.status for v in vs),
            task_id=tuple(self.tasks[v.task].spec.id if v.task >= 0 else None for v in vs),
            station_id=tuple(station_ids[v.station] if v.station >= 0 else None for v in vs),
        )
        charges: dict[str, PadCharge] = {}
        stations = []
        for s in self.stations:
            for i in s.busy:
                charge = vs[i].charge
                if charge is not None:
                    charges[ids[i]] = charge
            if s.state is None:
                s.state = StationState(
                    s.spec.id,
                    s.spec.east_m,
                    s.spec.north_m,
                    s.spec.pads,
                    s.charger,
                    tuple(ids[i] for i in s.busy),
                    tuple(ids[i] for i in s.queue),
                )
            stations.append(s.state)
        return snapshot_from_fleet(
            t,
            fleet,
            charges,
            stations,
            tuple(task.view for task in self.open_tasks.values()),
            self.spec,
            self.wind,
            self.vehicle_row,
        )
