"""What the daemon's parts (intake, dispatch, jobs, the micro follower, the fleet view) need
of the daemon that wires them: a `Protocol`, so that none of them imports `scheduler.daemon`
and dependencies point one way (daemon -> parts -> host)."""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Coroutine
from typing import TYPE_CHECKING, Any, Literal, Protocol

import mavlink_bridge as mb
from policies.estimates import SpecCosts
from policies.interface import FleetSnapshot, Policy, SpeedLevel
from scheduler.config import DaemonConfig, StationEntry
from scheduler.mqtt_api import Topics
from scheduler.records import Job, TrackedVehicle, VehicleFailsafe
from scheduler.store import NewTask, StoredTask, TaskState, TaskStore
from scheduler.supervisor import StationFacts

if TYPE_CHECKING:
    from scheduler.freshness import FreshnessRules


class FleetViewPart(Protocol):
    """What the parts read of the fleet view (scheduler/fleet_view.py)."""

    def local(self, s: mb.VehicleState) -> tuple[float, float]: ...

    def at_station(self, tv: TrackedVehicle) -> str | None: ...

    def charging(self, tv: TrackedVehicle) -> bool: ...

    def station_facts(self) -> list[StationFacts]: ...

    def snapshot(
        self, now: float, open_tasks: list[StoredTask], free: Callable[[TrackedVehicle], bool]
    ) -> FleetSnapshot: ...


class JobsPart(Protocol):
    """What the parts ask of the job runner (scheduler/jobs.py)."""

    async def hold(self, tv: TrackedVehicle) -> None: ...


class IntakePart(Protocol):
    """What the dispatcher reads of the intake (scheduler/intake.py)."""

    pending: dict[str, NewTask]  # checked, not yet committed
    open_count: int


class DaemonHost(Protocol):
    config: DaemonConfig
    vehicles: dict[str, TrackedVehicle]
    stations: dict[str, tuple[StationEntry, float, float]]  # by id: (entry, east_m, north_m)
    store: TaskStore
    costs: SpecCosts
    freshness: FreshnessRules
    reaction_s: list[float]
    policy: Policy
    topics: Topics

    # Read-only (a protocol property): the daemon's own parts satisfy these structurally.
    @property
    def view(self) -> FleetViewPart: ...

    @property
    def jobs(self) -> JobsPart: ...

    @property
    def intake(self) -> IntakePart: ...

    stopped: asyncio.Event
    wake_event: asyncio.Event
    last_pass_s: float  # monotonic start of the last dispatch pass
    # Changes of state the store could not write yet (disk full), and each such task as we see it.
    unwritten: dict[str, StoredTask]
    unwritten_log: list[tuple[str, TaskState, str | None, str | None, float]]

    def mission_now(self) -> float: ...

    def wall_seconds(self, mission_s: float) -> float: ...

    def spawn(self, coro: Coroutine[Any, Any, None], name: str) -> asyncio.Task[None]: ...

    def wake(self) -> None: ...

    def wake_soon(self) -> None: ...

    def wake_at(self, until_s: float, now_s: float) -> None: ...

    def post(self, topic: str, msg: object, retain: bool = False) -> None: ...

    def publish_status(self, task: StoredTask, note: str | None = None) -> None: ...

    def publish_vehicle(self, tv: TrackedVehicle) -> None: ...

    def write_unwritten(self) -> None: ...

    def open_tasks(self) -> list[StoredTask]: ...

    def get_task(self, task_id: str) -> StoredTask | None: ...

    def set_state(
        self, task: StoredTask, state: TaskState, vehicle_id: str | None, reason: str | None
    ) -> StoredTask: ...

    def release(self, task: StoredTask, reason: str) -> None: ...

    def start_job(
        self, tv: TrackedVehicle, job: Job, *, speed: SpeedLevel = SpeedLevel.CRUISE, resume: bool = False
    ) -> None: ...

    def cancel_job(self, tv: TrackedVehicle, release_reason: str | None = None) -> None: ...

    def decision(
        self,
        tv: TrackedVehicle,
        action: Literal["serve", "charge", "hold"],
        task: str | None,
        station: str | None,
        why: str,
    ) -> None: ...

    def soc_estimate(self, tv: TrackedVehicle) -> float: ...

    def planning_soc(self, tv: TrackedVehicle) -> float: ...

    def stale_reason(self, tv: TrackedVehicle) -> str | None: ...

    def capacity_wh(self, tv: TrackedVehicle) -> float: ...

    def failsafe(self, tv: TrackedVehicle) -> VehicleFailsafe: ...
