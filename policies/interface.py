"""The policy interface: a `FleetSnapshot` goes in, a `MacroAction` per free vehicle comes out.

The fast simulator, the SMDP environment and the daemon all build the same
snapshot, so a policy sees the same inputs in training and in production.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum
from functools import cached_property
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from mock_vehicle.physics.charging import ChargerParams
from mock_vehicle.scenarios.model import Scenario, VehicleSpec

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
Float32Array = NDArray[np.float32]  # what the networks read and write


class SpeedLevel(StrEnum):
    """Airspeed choices of the micro level: eco is the best-range speed for the wind on the leg."""

    ECO = "eco"
    CRUISE = "cruise"
    FAST = "fast"


@dataclass(frozen=True, slots=True)
class Serve:
    """Fly to the task, hover there for its service time."""

    task_id: str
    speed: SpeedLevel = SpeedLevel.CRUISE


@dataclass(frozen=True, slots=True)
class Charge:
    """Fly to the station, land, queue for a pad, charge to `target_soc`."""

    station_id: str
    target_soc: float = 0.95
    speed: SpeedLevel = SpeedLevel.CRUISE


@dataclass(frozen=True, slots=True)
class Hold:
    """Stay (hover if airborne, wait if landed) until the next decision epoch or `until_s`."""

    until_s: float | None = None


MacroAction = Serve | Charge | Hold


class VehicleStatus(StrEnum):
    LANDED = "landed"
    HOLDING = "holding"
    TAKING_OFF = "taking_off"
    CRUISING = "cruising"
    SERVING = "serving"
    LANDING = "landing"
    QUEUED = "queued"
    CHARGING = "charging"
    LOST = "lost"


@dataclass(frozen=True, slots=True)
class VehicleView:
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

    @property
    def airborne(self) -> bool:
        return self.alt_m > 0.0 and self.status is not VehicleStatus.LOST


@dataclass(frozen=True, slots=True)
class TaskView:
    id: str
    east_m: float
    north_m: float
    release_s: float
    deadline_s: float
    service_s: float
    priority: int
    assigned_to: str | None = None
    # True: the vehicle lands for the service and serves with the motors idle
    # (Task.service_mode "landed"); False: it hovers through the service.
    service_landed: bool = False


@dataclass(frozen=True, slots=True)
class StationView:
    id: str
    east_m: float
    north_m: float
    pads: int
    pads_busy: int
    queue_length: int
    charge_power_w: float
    swap_time_s: float | None
    cv_knee_soc: float
    # When each busy pad is expected to free up, soonest first (absolute seconds).
    pad_free_at_s: tuple[float, ...] = ()

    @property
    def charger(self) -> ChargerParams:
        return ChargerParams(self.charge_power_w, self.swap_time_s, self.cv_knee_soc)


@dataclass(frozen=True, eq=False)
class FleetArrays:
    """The vehicles of a snapshot as parallel arrays (one row per vehicle, fleet order):
    what featurizers and vectorised heuristics read. `view(i)` gives one row as a record."""

    ids: tuple[str, ...]
    east_m: FloatArray
    north_m: FloatArray
    alt_m: FloatArray
    vel_east_m_s: FloatArray
    vel_north_m_s: FloatArray
    soc: FloatArray
    state_of_health: FloatArray
    usable_capacity_wh: FloatArray
    free: BoolArray
    status: tuple[VehicleStatus, ...]
    task_id: tuple[str | None, ...]
    station_id: tuple[str | None, ...]

    def __len__(self) -> int:
        return len(self.ids)

    def view(self, i: int) -> VehicleView:
        return VehicleView(
            self.ids[i],
            float(self.east_m[i]),
            float(self.north_m[i]),
            float(self.alt_m[i]),
            float(self.soc[i]),
            float(self.state_of_health[i]),
            float(self.usable_capacity_wh[i]),
            self.status[i],
            bool(self.free[i]),
            self.task_id[i],
            self.station_id[i],
            float(self.vel_east_m_s[i]),
            float(self.vel_north_m_s[i]),
        )

    @classmethod
    def from_views(cls, views: Sequence[VehicleView]) -> FleetArrays:
        def col(name: str) -> FloatArray:
            return np.array([getattr(v, name) for v in views], dtype=np.float64)

        return cls(
            ids=tuple(v.id for v in views),
            east_m=col("east_m"),
            north_m=col("north_m"),
            alt_m=col("alt_m"),
            vel_east_m_s=col("vel_east_m_s"),
            vel_north_m_s=col("vel_north_m_s"),
            soc=col("soc"),
            state_of_health=col("state_of_health"),
            usable_capacity_wh=col("usable_capacity_wh"),
            free=np.array([v.free for v in views], dtype=np.bool_),
            status=tuple(v.status for v in views),
            task_id=tuple(v.task_id for v in views),
            station_id=tuple(v.station_id for v in views),
        )


@dataclass(frozen=True, eq=False)
class FleetSnapshot:
    """The state of the fleet at one decision epoch. `tasks` holds only open (released,
    not yet terminal) tasks; `assigned_to` tells which are taken."""

    time_s: float
    fleet: FleetArrays
    tasks: tuple[TaskView, ...]
    stations: tuple[StationView, ...]
    spec: VehicleSpec
    wind_east_m_s: float = 0.0
    wind_north_m_s: float = 0.0
    gust_std_m_s: float = 0.0

    @cached_property
    def vehicles(self) -> tuple[VehicleView, ...]:
        return tuple(self.fleet.view(i) for i in range(len(self.fleet)))

    @cached_property
    def free_vehicles(self) -> tuple[VehicleView, ...]:
        return tuple(self.fleet.view(int(i)) for i in np.flatnonzero(self.fleet.free))

    @cached_property
    def _vehicle_index(self) -> dict[str, int]:
        return {vid: i for i, vid in enumerate(self.fleet.ids)}

    @cached_property
    def _tasks_by_id(self) -> dict[str, TaskView]:
        return {t.id: t for t in self.tasks}

    @cached_property
    def _stations_by_id(self) -> dict[str, StationView]:
        return {s.id: s for s in self.stations}

    def vehicle(self, vehicle_id: str) -> VehicleView:
        return self.fleet.view(self._vehicle_index[vehicle_id])

    def task(self, task_id: str) -> TaskView:
        return self._tasks_by_id[task_id]

    def find_task(self, task_id: str) -> TaskView | None:
        """The open task `task_id`, or None when it is not open (finished, or unknown)."""
        return self._tasks_by_id.get(task_id)

    @property
    def tasks_by_id(self) -> Mapping[str, TaskView]:
        """The open tasks by id (what `task` and `find_task` look up)."""
        return self._tasks_by_id

    def station(self, station_id: str) -> StationView:
        return self._stations_by_id[station_id]


@runtime_checkable
class Policy(Protocol):
    """Anything that maps a snapshot to actions for (some of) its free vehicles.

    Free vehicles missing from the answer hold. `reset` is called once per
    episode with the episode's seed, before the first decision.
    """

    name: str

    def reset(self, seed: int) -> None: ...

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]: ...


@runtime_checkable
class ClairvoyantPolicy(Protocol):
    """A policy that is shown the whole episode before it starts (the `oracle` baseline).

    When a policy has `plan_episode`, the simulator calls it once per episode, after
    `reset` and before the first decision, with the scenario: every task, released
    or not. Online policies do not have it and never see the future."""

    def plan_episode(self, scenario: Scenario) -> None: ...
