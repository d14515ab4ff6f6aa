"""The world's records: a vehicle's planned steps, and the run-time state of each task,
station and vehicle (`FleetWorld` and its clocks read and write them)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import Enum, auto

from mock_vehicle.physics.failsafe import FailsafeResponse
from mock_vehicle.scenarios.model import Station, Task
from policies.interface import TaskView, VehicleStatus
from policies.snapshot import PadCharge, StationState


class StepKind(Enum):
    VERTICAL = auto()
    CRUISE = auto()
    SERVE = auto()
    CHARGE = auto()
    HOVER = auto()
    WAIT = auto()


@dataclass(slots=True)
class Step:
    kind: StepKind
    duration_s: float = 0.0  # VERTICAL, SERVE
    power_w: float = 0.0
    alt_to_m: float = 0.0  # VERTICAL
    vertical_speed_m_s: float = 0.0  # VERTICAL, signed
    target_east_m: float = 0.0  # CRUISE
    target_north_m: float = 0.0
    airspeed_m_s: float = 0.0
    station: int = -1  # CHARGE
    target_soc: float = 0.0
    until_s: float = math.inf  # HOVER, WAIT
    micro_leg: bool = False  # CRUISE: checkpoints are decided by the micro hook, if any
    micro_hover: bool = False  # HOVER: a pause inside a plan, the vehicle stays busy


class TaskState(Enum):
    PENDING = auto()
    OPEN = auto()
    ASSIGNED = auto()
    COMPLETED = auto()
    FAILED = auto()
    EXPIRED = auto()


TERMINAL_TASK_STATES = frozenset({TaskState.COMPLETED, TaskState.FAILED, TaskState.EXPIRED})


class TaskRT:
    __slots__ = ("assigned", "failure_reason", "idx", "spec", "state", "view")

    def __init__(self, idx: int, spec: Task) -> None:
        self.idx = idx
        self.spec = spec
        self.state = TaskState.PENDING
        self.assigned = -1
        self.failure_reason: str | None = None
        self.view = TaskView(
            spec.id,
            spec.east_m,
            spec.north_m,
            spec.release_s,
            spec.deadline_s,
            spec.service_s,
            spec.priority,
            service_landed=spec.service_mode == "landed",
        )


class StationRT:
    __slots__ = ("busy", "charger", "idx", "queue", "spec", "state")

    def __init__(self, idx: int, spec: Station) -> None:
        self.idx = idx
        self.spec = spec
        self.charger = spec.charger
        self.busy: dict[int, float] = {}  # vehicle index -> expected end of its charge
        self.queue: deque[int] = deque()
        # Its description for the snapshot builder, dropped when its pads or queue change.
        self.state: StationState | None = None


class VehicleRT:
    __slots__ = (
        "alt",
        "cap_wh",
        "charge",
        "charge_count",
        "decisions_now",
        "decisions_now_t",
        "distance_m",
        "east",
        "energy_wh",
        "epoch",
        "failsafe",
        "free",
        "home_east",
        "home_north",
        "id",
        "idx",
        "last_done_s",
        "micro_hovers",
        "micro_on",
        "north",
        "plan",
        "soc",
        "soc_rate",
        "soh",
        "station",
        "status",
        "step",
        "step_alt0",
        "step_east0",
        "step_end",
        "step_north0",
        "step_soc0",
        "step_t0",
        "stranded",
        "task",
        "vel_e",
        "vel_n",
        "vel_up",
    )

    def __init__(self, idx: int, vid: str, east: float, north: float, soc: float, soh: float, cap: float):
        self.idx = idx
        self.id = vid
        self.east = east
        self.north = north
        self.alt = 0.0
        self.soc = soc
        self.soh = soh
        self.cap_wh = cap
        self.status = VehicleStatus.LANDED
        self.task = -1
        self.station = -1
        self.plan: deque[Step] = deque()
        self.step: Step | None = None
        self.step_t0 = 0.0
        self.step_soc0 = soc
        self.step_east0 = east
        self.step_north0 = north
        self.step_alt0 = 0.0
        self.step_end = math.inf
        self.free = True
        self.vel_e = 0.0  # ground velocity and soc change rate within the current step
        self.vel_n = 0.0
        self.vel_up = 0.0
        self.soc_rate = 0.0
        self.epoch = 0
        self.energy_wh = 0.0
        self.distance_m = 0.0  # ground track flown (horizontal legs)
        self.last_done_s = 0.0
        self.charge_count = 0
        self.decisions_now = 0
        self.decisions_now_t = -1.0
        self.micro_on = False  # on a leg whose checkpoints the micro hook decides
        self.micro_hovers = 0  # hovers in a row on the current leg
        self.home_east, self.home_north = east, north  # where PX4's return flies to
        self.failsafe: FailsafeResponse | None = None  # what the failsafe did this flight
        self.stranded = False  # down in the field below the arming floor: lost
        self.charge: PadCharge | None = None  # on a pad: what its charge's end is computed from

    @property
    def airborne(self) -> bool:
        return self.alt > 0.0


class InvalidActionError(Exception):
    """An action the world refuses; the vehicle holds instead."""
