"""What the daemon keeps of each vehicle and each flight job, shared by its parts.

`TrackedVehicle` is one configured vehicle as the daemon knows it (its bridge handle,
its job, whether it is in service, its failure counts, its battery failsafe); `Job` is
one flight (serve a task, or charge at a station); `JobAborted` ends a job early.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field
from typing import Literal

import mavlink_bridge as mb
from scheduler.config import VehicleEntry
from scheduler.store import TaskState

NEAR_M = 8.0  # within this of a target, a vehicle is there
CRUISE_ALT_M = 30.0
MISSION_STATE_NO_MISSION = 1
MISSION_STATE_NOT_STARTED = 2
MISSION_STATE_ACTIVE = 3
MISSION_STATE_COMPLETE = 5
TERMINAL = frozenset({TaskState.COMPLETED, TaskState.FAILED, TaskState.EXPIRED, TaskState.CANCELLED})


class JobAborted(Exception):  # noqa: N818 - control flow inside a job
    """A job that cannot go on; its task fails (`fail_task`) or goes back to the pool."""

    def __init__(self, reason: str, fail_task: bool = False, vehicle_fault: bool = False) -> None:
        super().__init__(reason)
        self.reason = reason
        self.fail_task = fail_task
        # The vehicle's own doing (it claimed what it was not seen to do, or made no progress):
        # counted as a refusal, so a vehicle that keeps at it is put out of service.
        self.vehicle_fault = vehicle_fault


@dataclass
class Job:
    kind: Literal["serve", "charge"]
    task_id: str | None = None
    station_id: str | None = None
    target_soc: float = 0.95
    task: asyncio.Task[None] | None = None


@dataclass(frozen=True)
class VehicleFailsafe:
    """A vehicle's own battery failsafe (PX4: BAT_LOW_THR, BAT_CRIT_THR, BAT_EMERGEN_THR,
    COM_LOW_BAT_ACT), in %, and where the figures came from ("vehicle" or "config")."""

    low_pct: float
    critical_pct: float
    emergency_pct: float
    action: int
    source: str


@dataclass
class TrackedVehicle:
    entry: VehicleEntry
    vehicle: mb.Vehicle | None = None
    job: Job | None = None
    in_service: bool = True
    reason: str | None = None
    failures: int = 0  # refused commands or uploads in a row
    timeouts: int = 0  # unanswered ones in a row (see supervisor.is_transient)
    retry_after_s: float = 0.0  # monotonic: not dispatched before (backing off after a timeout)
    published: tuple[object, ...] = field(default_factory=tuple)
    last_event_s: float | None = None  # monotonic time of the last event that ended a job
    recovering: bool = True  # until we know what it was doing before a restart: not free
    failsafe: VehicleFailsafe | None = None  # its battery failsafe, read at attach

    @property
    def id(self) -> str:
        return self.entry.id

    @property
    def state(self) -> mb.VehicleState | None:
        return self.vehicle.state if self.vehicle is not None else None
