"""The fleet world shared by the event-driven and the fixed-tick simulators.

It owns everything but the passage of time: tasks and their lifecycle, the
vehicles' plans, station pads and queues, decision epochs, snapshots and
metrics. A subclass supplies the clock: how a step begins, how the state of a
vehicle in the middle of a step is read, and how a step is cut short.

Rules (documented in docs/simulator.md):
- A macro action becomes a plan of steps: climb to cruise altitude when
  below it, cruise, then serve (Serve: hovering, or for a task whose
  service_mode is "landed" land and serve with the motors idle) or land and
  charge (Charge); Hold hovers (airborne) or waits (landed).
- A decision epoch happens when a vehicle becomes free, a task is released,
  or a Hold's `until_s` passes; every free vehicle (idle or holding) is asked.
- Conflicts: actions are applied in the snapshot's vehicle order; a task
  already taken, an unknown id, or an unflyable leg makes the action invalid:
  it is counted and the vehicle holds. One task never goes to two vehicles.
- A vehicle on a task aborts it (task failed) when its deadline passes or
  when it arrives too late to finish the service by the deadline.
- PX4's battery failsafe (`BatteryFailsafe`, the mock's parameters): a flying
  vehicle at the critical charge gives its task back to the pool and returns
  to its home (its start position) and lands; at the emergency charge it lands
  where it is. One already landing lands on (PX4's Land mode, in which the
  daemon lands at a pad, takes no return). On the ground below the low charge it cannot take off; down
  away from every station so, it is stranded (lost).
- Battery at 0 in the air: the vehicle is lost, its task failed.
- Vehicles wait for a pad landed (no energy); pads serve first come, first served.
"""

from __future__ import annotations

import abc
import logging
import math
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, replace
from enum import Enum, auto

import numpy as np

from mock_vehicle.physics.battery import battery_drain_rate_w, usable_capacity_wh
from mock_vehicle.physics.failsafe import BatteryFailsafe, FailsafeResponse
from mock_vehicle.physics.leg import J_PER_WH, track_ground_speed_m_s
from mock_vehicle.physics.power import forward_power_w, vertical_power_w
from mock_vehicle.scenarios.model import Scenario, Station, Task
from policies.interface import (
    Charge,
    ClairvoyantPolicy,
    FleetArrays,
    FleetSnapshot,
    FloatArray,
    Hold,
    MacroAction,
    Policy,
    Serve,
    SpeedLevel,
    TaskView,
    VehicleStatus,
)
from policies.micro import (
    CHECKPOINT_M,
    DIVERT_CHARGE_TARGET_SOC,
    MAX_HOVERS_PER_LEG,
    MICRO_HOVER_S,
    LegOutcome,
    MicroAction,
    MicroHook,
    level_airspeed_m_s,
    micro_context,
    speed_level,
)
from policies.sim.metrics import EpisodeMetrics
from policies.snapshot import PadCharge, StationState, WindEstimate, pad_free_at_s, snapshot_from_fleet

log = logging.getLogger(__name__)


TIME_EPS_S = 1e-6
# PX4's battery failsafe as the mock vehicle flies it (the engines' default).
PX4_FAILSAFE = BatteryFailsafe.px4_default()
# Within this of home a return lands at once (the mock's acceptance).
RETURN_ACCEPT_M = 1.0
# A vehicle asked more often than this at one instant holds until the next epoch.
MAX_DECISIONS_PER_INSTANT = 4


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


class FleetWorld(abc.ABC):
    """Shared state and rules; subclasses run the clock (see `run`)."""

    def __init__(
        self,
        scenario: Scenario,
        policy: Policy,
        seed: int,
        *,
        failsafe: BatteryFailsafe | None = PX4_FAILSAFE,
    ) -> None:
        self.scenario = scenario
        self.policy = policy
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        spec = scenario.fleet.spec
        self.spec = spec
        self.rotor = spec.rotorcraft
        self.battery = spec.battery
        self.wind_e = scenario.wind.mean_east_m_s
        self.wind_n = scenario.wind.mean_north_m_s
        self.wind = scenario.wind.params
        self.horizon_s = scenario.horizon_s
        self.vehicles = [
            VehicleRT(
                i,
                v.id,
                v.east_m,
                v.north_m,
                v.soc,
                v.state_of_health,
                usable_capacity_wh(self.battery, v.state_of_health),
            )
            for i, v in enumerate(scenario.fleet.vehicles)
        ]
        self.stations = [StationRT(i, s) for i, s in enumerate(scenario.stations)]
        self.station_index = {s.id: i for i, s in enumerate(scenario.stations)}
        for v in self.vehicles:
            v.station = self._station_at(v.east, v.north)
        ordered = sorted(scenario.tasks, key=lambda t: (t.release_s, t.id))
        self.tasks = [TaskRT(i, t) for i, t in enumerate(ordered)]
        self.task_index = {t.spec.id: t.idx for t in self.tasks}
        self.open_tasks: dict[int, TaskRT] = {}
        self.terminal_count = 0
        self.epoch_needed = False
        self.decisions = 0
        self.decision_epochs = 0
        self.decide_cpu_s = 0.0
        self.invalid_actions = 0
        self._power_cache: dict[float, float] = {}
        self._drain_cache: dict[float, float] = {}
        self.hover_power_w = self.rotor.hover_power_w
        self._vehicle_ids = tuple(v.id for v in self.vehicles)
        self._vehicle_row = {v.id: v.idx for v in self.vehicles}
        self._station_ids = tuple(s.spec.id for s in self.stations)
        self._soh = np.array([v.soh for v in self.vehicles])
        self._cap_wh = np.array([v.cap_wh for v in self.vehicles])
        self.climb_power_w = vertical_power_w(spec.climb_rate_m_s, self.rotor)
        self.descent_power_w = vertical_power_w(-spec.descent_rate_m_s, self.rotor)
        # A policy with a micro level flies its legs checkpoint by checkpoint.
        self.micro: MicroHook | None = getattr(policy, "micro", None)
        self.clock_s = 0.0  # the time of the event being handled (for subclasses' bookkeeping)
        self._wind_estimate = WindEstimate(self.wind_e, self.wind_n, self.wind.gust_std_m_s)
        # None: no failsafe, no arming floor, no stranding (the simulator before it had them).
        self.failsafe = failsafe
        self.failsafe_returns = 0  # returns to home the failsafe started
        self.failsafe_landings = 0  # landings in place it started

    # ---- physics helpers (cached: a handful of distinct values per episode) ----

    def forward_power(self, airspeed_m_s: float) -> float:
        p = self._power_cache.get(airspeed_m_s)
        if p is None:
            p = self._power_cache[airspeed_m_s] = float(forward_power_w(airspeed_m_s, self.rotor))
        return p

    def drain_w(self, power_w: float) -> float:
        """Chemical power drawn from the pack for a motor load."""
        d = self._drain_cache.get(power_w)
        if d is None:
            d = self._drain_cache[power_w] = float(battery_drain_rate_w(power_w, self.battery))
        return d

    def soc_rate_per_s(self, v: VehicleRT, power_w: float) -> float:
        return self.drain_w(power_w) / (v.cap_wh * J_PER_WH)

    def ground_speed(self, de: float, dn: float, airspeed: float, we: float, wn: float) -> float:
        return track_ground_speed_m_s(de, dn, airspeed, we, wn)

    def airspeed_for(self, level: SpeedLevel, de: float, dn: float) -> float:
        return level_airspeed_m_s(level, de, dn, self.wind_e, self.wind_n, self.spec)

    def _station_at(self, east: float, north: float) -> int:
        for s in self.stations:
            if abs(s.spec.east_m - east) < 1.0 and abs(s.spec.north_m - north) < 1.0:
                return s.idx
        return -1

    # ---- plans ----

    def _climb_step(self, alt_from: float) -> Step | None:
        target = self.spec.cruise_alt_m
        if alt_from >= target - TIME_EPS_S:
            return None
        rate = self.spec.climb_rate_m_s
        return Step(StepKind.VERTICAL, (target - alt_from) / rate, self.climb_power_w, target, rate)

    def _cruise_step(self, v: VehicleRT, east: float, north: float, level: SpeedLevel) -> Step | None:
        de, dn = east - v.east, north - v.north
        dist = math.hypot(de, dn)
        if dist < 1e-6:
            return None
        de, dn = de / dist, dn / dist
        airspeed = self.airspeed_for(level, de, dn)
        if self.ground_speed(de, dn, airspeed, self.wind_e, self.wind_n) <= 0.0:
            raise InvalidActionError(
                f"leg to ({east:.0f}, {north:.0f}) cannot be flown at {airspeed:.1f} m/s in this wind"
            )
        return Step(
            StepKind.CRUISE,
            power_w=self.forward_power(airspeed),
            target_east_m=east,
            target_north_m=north,
            airspeed_m_s=airspeed,
        )

    def build_plan(self, v: VehicleRT, action: MacroAction) -> list[Step]:
        steps: list[Step | None] = []
        if isinstance(action, Serve):
            ti = self.task_index.get(action.task_id)
            if ti is None:
                raise InvalidActionError(f"unknown task {action.task_id!r}")
            task = self.tasks[ti]
            if task.state is not TaskState.OPEN:
                raise InvalidActionError(f"task {action.task_id!r} is {task.state.name.lower()}, not open")
            landed = task.spec.service_mode == "landed"
            cruise = self._cruise_step(v, task.spec.east_m, task.spec.north_m, action.speed)
            if cruise is not None or v.airborne or not landed:
                self._check_can_take_off(v)
                steps.append(self._climb_step(v.alt))
                steps.append(cruise)
                self._mark_micro(steps[-1])
            if landed:
                # Land on the spot, serve with the motors idle; the next plan takes off.
                if cruise is not None or v.airborne:
                    steps.append(self._land_step(self.spec.cruise_alt_m))
                steps.append(Step(StepKind.SERVE, task.spec.service_s, 0.0))
            else:
                steps.append(Step(StepKind.SERVE, task.spec.service_s, self.hover_power_w))
        elif isinstance(action, Charge):
            si = self.station_index.get(action.station_id)
            if si is None:
                raise InvalidActionError(f"unknown station {action.station_id!r}")
            if not 0.0 < action.target_soc <= 1.0:
                raise InvalidActionError(f"target_soc {action.target_soc} outside (0, 1]")
            station = self.stations[si]
            if not (v.station == si and not v.airborne):
                self._check_can_take_off(v)
                steps.append(self._climb_step(v.alt))
                steps.append(self._cruise_step(v, station.spec.east_m, station.spec.north_m, action.speed))
                self._mark_micro(steps[-1])
                steps.append(self._land_step(self.spec.cruise_alt_m))
            if v.soc < action.target_soc:
                steps.append(Step(StepKind.CHARGE, station=si, target_soc=action.target_soc))
            if not any(step is not None for step in steps):
                raise InvalidActionError("already charged to the target at that station")
        else:
            until = math.inf if action.until_s is None else action.until_s
            kind = StepKind.HOVER if v.airborne else StepKind.WAIT
            power = self.hover_power_w if v.airborne else 0.0
            steps.append(Step(kind, power_w=power, until_s=until))
        return [s for s in steps if s is not None]

    def _check_can_take_off(self, v: VehicleRT) -> None:
        """PX4 refuses to arm below BAT_LOW_THR: a landed vehicle that low cannot take off."""
        if not v.airborne and self.failsafe is not None and not self.failsafe.can_arm(v.soc):
            raise InvalidActionError(
                f"charge {v.soc:.3f} below the arming floor {self.failsafe.low_soc}: cannot take off"
            )

    def _mark_micro(self, step: Step | None) -> None:
        if step is not None and self.micro is not None:
            step.micro_leg = True

    def _land_step(self, alt_from: float) -> Step:
        rate = self.spec.descent_rate_m_s
        return Step(StepKind.VERTICAL, alt_from / rate, self.descent_power_w, 0.0, -rate)

    def _return_plan(self, v: VehicleRT, fs: BatteryFailsafe) -> list[Step]:
        """PX4's return to launch from where the vehicle is: up to the return altitude (a
        higher one is kept), across to home at cruise speed (the maximum if cruise makes no
        headway), down. No way home in this wind: land where it is."""
        if math.hypot(v.home_east - v.east, v.home_north - v.north) <= RETURN_ACCEPT_M:
            return [self._land_step(v.alt)]
        steps: list[Step] = []
        alt = max(v.alt, fs.return_alt_m)
        if alt > v.alt + TIME_EPS_S:
            rate = self.spec.climb_rate_m_s
            steps.append(Step(StepKind.VERTICAL, (alt - v.alt) / rate, self.climb_power_w, alt, rate))
        for level in (SpeedLevel.CRUISE, SpeedLevel.FAST):
            try:
                cruise = self._cruise_step(v, v.home_east, v.home_north, level)
            except InvalidActionError:
                continue
            if cruise is not None:
                steps.append(cruise)
            return [*steps, self._land_step(alt)]
        return [self._land_step(v.alt)]

    # ---- decisions ----

    def decide(self, t: float) -> None:
        """Ask the policy for every free vehicle and start the plans it gives."""
        self.epoch_needed = False
        free = [v for v in self.vehicles if v.free]
        if not free:
            return
        for v in free:
            if v.decisions_now_t != t:
                v.decisions_now_t, v.decisions_now = t, 0
        askable = [v for v in free if v.decisions_now < MAX_DECISIONS_PER_INSTANT]
        if not askable:
            return
        snap = self.snapshot(t)
        self.decision_epochs += 1
        started = time.thread_time()
        actions: Mapping[str, MacroAction] = self.policy.decide(snap)
        self.decide_cpu_s += time.thread_time() - started
        self.apply_actions(t, askable, actions)

    def apply_actions(self, t: float, askable: list[VehicleRT], actions: Mapping[str, MacroAction]) -> None:
        """Start the plans of `actions` for the free vehicles `askable` (missing ones hold)."""
        for v in askable:
            v.decisions_now += 1
            action = actions.get(v.id)
            if action is None:
                action = Hold()
            try:
                plan = self.build_plan(v, action)
            except InvalidActionError as err:
                self.invalid_actions += 1
                log.debug("t=%.1f %s: invalid action %s: %s", t, v.id, action, err)
                action = Hold()
                plan = self.build_plan(v, action)
            if isinstance(action, Hold) and v.step is not None and v.step.until_s == plan[0].until_s:
                continue  # keep holding, nothing changes
            self._interrupt(v, t)
            if isinstance(action, Serve):
                task = self.tasks[self.task_index[action.task_id]]
                self._assign(task, v)
            if not isinstance(action, Hold):
                self.decisions += 1
            v.plan = deque(plan)
            self._next_step(v, t)

    def _assign(self, task: TaskRT, v: VehicleRT) -> None:
        task.state = TaskState.ASSIGNED
        task.assigned = v.idx
        task.view = replace(task.view, assigned_to=v.id)
        v.task = task.idx

    # ---- step sequencing ----

    def _next_step(self, v: VehicleRT, t: float) -> None:
        """Start the vehicle's next planned step, or free it when the plan is done."""
        while v.plan:
            step = v.plan.popleft()
            if v.micro_on and not (step.kind is StepKind.CRUISE or step.micro_hover):
                self._end_micro_leg(v, t, step)
            if step.micro_leg and self.micro is not None:
                checkpoint = self._micro_checkpoint(v, step, t)
                if checkpoint is None:
                    continue  # diverted: the plan was replaced
                step = checkpoint
            v.epoch += 1
            v.step = step
            v.step_t0 = t
            v.step_soc0 = v.soc
            v.step_east0, v.step_north0, v.step_alt0 = v.east, v.north, v.alt
            if step.kind is StepKind.SERVE:
                task = self.tasks[v.task]
                if t + step.duration_s > task.spec.deadline_s + TIME_EPS_S:
                    self._fail_task(task, t, "arrived too late to finish before the deadline")
                    v.plan.clear()
                    break
                v.status = VehicleStatus.SERVING
            elif step.kind is StepKind.VERTICAL:
                v.status = VehicleStatus.TAKING_OFF if step.vertical_speed_m_s > 0 else VehicleStatus.LANDING
                v.station = -1
            elif step.kind is StepKind.CRUISE:
                v.status = VehicleStatus.CRUISING
            elif step.kind is StepKind.CHARGE:
                v.station = step.station
                self._arrive_at_station(v, t)
            elif step.kind is StepKind.HOVER:
                v.status = VehicleStatus.CRUISING if step.micro_hover else VehicleStatus.HOLDING
            else:
                v.status = VehicleStatus.LANDED
            self._start(v, step, t)
            return
        v.epoch += 1
        v.step = None
        if self._stranded_here(v):
            self.vehicle_stranded(v, t)
            return
        v.status = VehicleStatus.HOLDING if v.airborne else VehicleStatus.LANDED
        # Idle until the policy says otherwise; hovering costs energy.
        v.step = Step(StepKind.HOVER, power_w=self.hover_power_w) if v.airborne else Step(StepKind.WAIT)
        v.step_t0, v.step_soc0 = t, v.soc
        v.step_east0, v.step_north0, v.step_alt0 = v.east, v.north, v.alt
        self._start(v, v.step, t)
        self.epoch_needed = True

    def _start(self, v: VehicleRT, step: Step, t: float) -> None:
        v.free = (step.kind is StepKind.HOVER and not step.micro_hover) or step.kind is StepKind.WAIT
        v.vel_e = v.vel_n = 0.0
        v.vel_up = step.vertical_speed_m_s if step.kind is StepKind.VERTICAL else 0.0
        powered = step.kind is not StepKind.WAIT and step.kind is not StepKind.CHARGE
        v.soc_rate = self.soc_rate_per_s(v, step.power_w) if powered else 0.0
        self._begin(v, step, t)
        self._motion_changed(v)

    def finish_step(self, v: VehicleRT, t: float) -> None:
        """The current step has ended at t (its state already brought up to t)."""
        step = v.step
        if step is None:
            return
        if step.kind is StepKind.SERVE:
            task = self.tasks[v.task]
            if task.state is TaskState.ASSIGNED:
                if t <= task.spec.deadline_s + TIME_EPS_S:
                    self._terminate(task, TaskState.COMPLETED)
                    v.last_done_s = t
                else:
                    self._fail_task(task, t, "deadline passed during service")
            v.task = -1
        elif step.kind is StepKind.CHARGE:
            self._leave_station_pad(v, t)
            v.charge_count += 1
        elif step.kind is StepKind.VERTICAL and step.vertical_speed_m_s < 0:
            v.alt = 0.0
            v.station = self._station_at(v.east, v.north)
            # A new flight starts with the failsafe's levels re-armed: it can only take off
            # above the low level, where PX4 clears them.
            v.failsafe = None
        v.step = None
        self._next_step(v, t)

    def _interrupt(self, v: VehicleRT, t: float) -> None:
        """Cut the current step at t (state settled by the clock)."""
        if v.micro_on and self.micro is not None:
            v.micro_on = False
            self.micro.leg_ended(v.idx, t, LegOutcome.ABORTED)
        if v.step is not None:
            self._settle(v, t)
            if v.step.kind is StepKind.CHARGE:
                self._leave_station_pad(v, t)
        v.step = None
        v.plan.clear()
        v.epoch += 1

    # ---- the micro level ----

    def _micro_checkpoint(self, v: VehicleRT, leg: Step, t: float) -> Step | None:
        """Ask the micro hook at a checkpoint of `leg`; the step to start now (None: diverted).

        The leg stays at the front of the plan until the last checkpoint, so each
        segment ends with another question."""
        micro = self.micro
        if micro is None:  # pragma: no cover - guarded by the caller
            return leg
        on_charge_leg = v.task < 0
        task = self.tasks[v.task].spec if v.task >= 0 else None
        ctx = micro_context(
            vehicle=v.idx,
            time_s=t,
            east_m=v.east,
            north_m=v.north,
            target_east_m=leg.target_east_m,
            target_north_m=leg.target_north_m,
            soc=v.soc,
            wind_east_m_s=self.wind_e,
            wind_north_m_s=self.wind_n,
            spec=self.spec,
            on_charge_leg=on_charge_leg,
            release_s=task.release_s if task is not None else math.nan,
            deadline_s=task.deadline_s if task is not None else math.nan,
            service_s=task.service_s if task is not None else 0.0,
            hovers_on_leg=v.micro_hovers if v.micro_on else 0,
        )
        if ctx is None:
            return replace(leg, micro_leg=False)
        dist, ue, un = ctx.remaining_m, ctx.track_east, ctx.track_north
        if not v.micro_on:
            v.micro_hovers = 0
        v.micro_on = True
        action = micro.choose(ctx)
        if action is MicroAction.DIVERT and not on_charge_leg:
            self._divert_to_charge(v, t)
            return None
        if action is MicroAction.HOVER and v.micro_hovers < MAX_HOVERS_PER_LEG:
            v.micro_hovers += 1
            v.plan.appendleft(leg)
            return Step(
                StepKind.HOVER, power_w=self.hover_power_w, until_s=t + MICRO_HOVER_S, micro_hover=True
            )
        v.micro_hovers = 0
        level = speed_level(action)
        airspeed = self.airspeed_for(level, ue, un)
        if self.ground_speed(ue, un, airspeed, self.wind_e, self.wind_n) <= 0.0:
            airspeed = leg.airspeed_m_s  # the macro level's speed is known to be flyable
        if dist > CHECKPOINT_M * 1.5:
            v.plan.appendleft(leg)
            return Step(
                StepKind.CRUISE,
                power_w=self.forward_power(airspeed),
                target_east_m=v.east + ue * CHECKPOINT_M,
                target_north_m=v.north + un * CHECKPOINT_M,
                airspeed_m_s=airspeed,
            )
        return replace(leg, micro_leg=False, airspeed_m_s=airspeed, power_w=self.forward_power(airspeed))

    def _end_micro_leg(self, v: VehicleRT, t: float, next_step: Step) -> None:
        v.micro_on = False
        if self.micro is not None:
            # A landed service's leg ends in a landing: the task, not the vehicle, tells which.
            arrived = LegOutcome.ARRIVED_TASK if v.task >= 0 else LegOutcome.ARRIVED_STATION
            self.micro.leg_ended(v.idx, t, arrived)

    def _divert_to_charge(self, v: VehicleRT, t: float) -> None:
        """Give the task back (open again) and make for the nearest station to charge."""
        if self.micro is not None:
            v.micro_on = False
            self.micro.leg_ended(v.idx, t, LegOutcome.DIVERTED)
        self._release_task(v)
        nearest = min(
            self.stations, key=lambda s: math.hypot(s.spec.east_m - v.east, s.spec.north_m - v.north)
        )
        v.plan = deque(self.build_plan(v, Charge(nearest.spec.id, DIVERT_CHARGE_TARGET_SOC, SpeedLevel.ECO)))

    def _release_task(self, v: VehicleRT) -> None:
        """The vehicle gives its task back to the pool (open again for anyone)."""
        if v.task >= 0:
            task = self.tasks[v.task]
            if task.state is TaskState.ASSIGNED:
                task.state = TaskState.OPEN
                task.assigned = -1
                task.view = replace(task.view, assigned_to=None)
                self.epoch_needed = True
            v.task = -1

    # ---- PX4's battery failsafe ----

    def failsafe_trigger(self, v: VehicleRT) -> tuple[float, FailsafeResponse] | None:
        """For a flying vehicle: the charge at which the failsafe acts next, and how."""
        if self.failsafe is None:
            return None
        return self.failsafe.next_response(v.failsafe)

    def battery_failsafe(self, v: VehicleRT, t: float, response: FailsafeResponse) -> None:
        """A flying vehicle's charge reached a failsafe threshold at t (its state settled to
        t by the clock). Its task goes back to the pool, as the daemon releases a task whose
        vehicle PX4 took over, and it returns home or lands where it is; not free meanwhile."""
        fs = self.failsafe
        if fs is None:  # pragma: no cover - the clocks only ask with a failsafe
            return
        if self._landing(v):
            # Already on its way down (the daemon lands at a pad in PX4's Land mode, which the
            # battery failsafe does not turn into a return): it lands on, the threshold passed.
            v.failsafe = response
            rest = list(v.plan)
            self._interrupt(v, t)
            v.plan = deque([self._land_step(v.alt), *rest])
            self._next_step(v, t)
            return
        self._interrupt(v, t)
        self._release_task(v)
        v.failsafe = response
        if response is FailsafeResponse.RETURN:
            self.failsafe_returns += 1
            plan = self._return_plan(v, fs)
        else:
            self.failsafe_landings += 1
            plan = [self._land_step(v.alt)]
        log.debug("t=%.1f vehicle %s battery failsafe at soc %.3f: %s", t, v.id, v.soc, response.value)
        v.plan = deque(plan)
        self._next_step(v, t)

    @staticmethod
    def _landing(v: VehicleRT) -> bool:
        step = v.step
        return (
            step is not None
            and step.kind is StepKind.VERTICAL
            and step.vertical_speed_m_s < 0.0
            and step.alt_to_m <= 0.0
        )

    def _stranded_here(self, v: VehicleRT) -> bool:
        """Down away from every station below the arming floor: it can neither charge nor fly."""
        fs = self.failsafe
        return fs is not None and not v.airborne and v.station < 0 and not fs.can_arm(v.soc)

    def vehicle_stranded(self, v: VehicleRT, t: float) -> None:
        """The vehicle is down in the field with too little charge to arm: lost for the episode."""
        v.stranded = True
        v.status = VehicleStatus.LOST
        v.free = False
        v.vel_e = v.vel_n = v.vel_up = v.soc_rate = 0.0
        v.step = None
        v.plan.clear()
        v.epoch += 1
        v.step_t0, v.step_soc0 = t, v.soc
        v.step_east0, v.step_north0, v.step_alt0 = v.east, v.north, v.alt
        self._motion_changed(v)
        self._release_task(v)
        log.debug("t=%.1f vehicle %s stranded at soc %.3f away from every station", t, v.id, v.soc)

    # ---- tasks ----

    def release_task(self, task: TaskRT) -> None:
        if task.state is TaskState.PENDING:
            task.state = TaskState.OPEN
            self.open_tasks[task.idx] = task
            self.epoch_needed = True

    def deadline_passed(self, task: TaskRT, t: float) -> None:
        if task.state is TaskState.OPEN:
            self._terminate(task, TaskState.EXPIRED)
        elif task.state is TaskState.ASSIGNED:
            v = self.vehicles[task.assigned]
            self._fail_task(task, t, "deadline passed before the service ended")
            if v.task == -1 and v.status is not VehicleStatus.LOST:
                self._interrupt(v, t)
                self._next_step(v, t)

    def _fail_task(self, task: TaskRT, t: float, reason: str) -> None:
        task.failure_reason = reason
        if task.assigned >= 0:
            self.vehicles[task.assigned].task = -1
        self._terminate(task, TaskState.FAILED)
        log.debug("t=%.1f task %s failed: %s", t, task.spec.id, reason)

    def _terminate(self, task: TaskRT, state: TaskState) -> None:
        if task.state in TERMINAL_TASK_STATES:
            return
        task.state = state
        self.open_tasks.pop(task.idx, None)
        self.terminal_count += 1

    def vehicle_lost(self, v: VehicleRT, t: float) -> None:
        if v.micro_on and self.micro is not None:
            v.micro_on = False
            self.micro.leg_ended(v.idx, t, LegOutcome.LOST)
        v.soc = 0.0
        v.status = VehicleStatus.LOST
        v.free = False
        v.vel_e = v.vel_n = v.vel_up = v.soc_rate = 0.0
        self._motion_changed(v)
        v.step = None
        v.plan.clear()
        v.epoch += 1
        if v.task >= 0:
            self._fail_task(self.tasks[v.task], t, "vehicle lost: battery depleted")
        log.debug("t=%.1f vehicle %s lost (battery depleted)", t, v.id)

    @property
    def all_tasks_terminal(self) -> bool:
        return self.terminal_count == len(self.tasks)

    # ---- stations ----

    def _arrive_at_station(self, v: VehicleRT, t: float) -> None:
        st = self.stations[v.station]
        if len(st.busy) < st.spec.pads and not st.queue:
            self._start_charging(v, st, t)
        else:
            st.queue.append(v.idx)
            st.state = None
            v.status = VehicleStatus.QUEUED

    def _start_charging(self, v: VehicleRT, st: StationRT, t: float) -> None:
        step = v.step
        target = step.target_soc if step is not None else 0.95
        v.status = VehicleStatus.CHARGING
        v.charge = PadCharge(target, t, v.soc)
        st.busy[v.idx] = pad_free_at_s(v.charge, v.soc, v.cap_wh, st.charger, t)
        st.state = None
        v.step_t0, v.step_soc0 = t, v.soc

    def _leave_station_pad(self, v: VehicleRT, t: float) -> None:
        st = self.stations[v.station]
        st.state = None
        if v.idx in st.busy:
            del st.busy[v.idx]
            v.charge = None
            while st.queue and len(st.busy) < st.spec.pads:
                nxt = self.vehicles[st.queue.popleft()]
                self._start_charging(nxt, st, t)
                self._charging_started(nxt, t)
        elif v.idx in st.queue:
            st.queue.remove(v.idx)

    # ---- snapshot and metrics ----

    def snapshot(self, t: float) -> FleetSnapshot:
        """The policies' view at t, built by `policies.snapshot` (the daemon's builder too)."""
        vs = self.vehicles
        n = len(vs)
        east, north, alt, soc = self._fleet_now(t)
        ids = self._vehicle_ids
        station_ids = self._station_ids
        fleet = FleetArrays(
            ids=ids,
            east_m=east,
            north_m=north,
            alt_m=alt,
            vel_east_m_s=np.fromiter((v.vel_e for v in vs), np.float64, n),
            vel_north_m_s=np.fromiter((v.vel_n for v in vs), np.float64, n),
            soc=soc,
            state_of_health=self._soh,
            usable_capacity_wh=self._cap_wh,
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
            self._wind_estimate,
            self._vehicle_row,
        )

    def metrics(self, end_time_s: float, wall_s: float) -> EpisodeMetrics:
        n = len(self.tasks)
        completed = sum(1 for t in self.tasks if t.state is TaskState.COMPLETED)
        failed = sum(1 for t in self.tasks if t.state is TaskState.FAILED)
        expired = sum(1 for t in self.tasks if t.state is TaskState.EXPIRED)
        return EpisodeMetrics(
            makespan_s=max((v.last_done_s for v in self.vehicles), default=0.0),
            completion_rate=completed / n if n else 1.0,
            energy_wh=sum(v.energy_wh for v in self.vehicles),
            distance_m=sum(v.distance_m for v in self.vehicles),
            failure_rate=failed / n if n else 0.0,
            vehicles_lost=sum(1 for v in self.vehicles if v.status is VehicleStatus.LOST),
            vehicles_stranded=sum(1 for v in self.vehicles if v.stranded),
            tasks_total=n,
            tasks_completed=completed,
            tasks_failed=failed,
            tasks_expired=expired,
            decisions=self.decisions,
            decision_epochs=self.decision_epochs,
            invalid_actions=self.invalid_actions,
            charges=sum(v.charge_count for v in self.vehicles),
            end_time_s=end_time_s,
            wall_s=wall_s,
            decide_cpu_s=self.decide_cpu_s,
        )

    def _close(self, t: float) -> None:
        """End of episode at t: settle every vehicle, expire what is left."""
        for v in self.vehicles:
            if v.step is not None and v.status is not VehicleStatus.LOST:
                self._settle(v, t)
        for task in self.tasks:
            if task.state in (TaskState.PENDING, TaskState.OPEN):
                self._terminate(task, TaskState.EXPIRED)
            elif task.state is TaskState.ASSIGNED:
                self._fail_task(task, t, "episode ended before the service ended")

    def run(self) -> EpisodeMetrics:
        """Play the episode to its end and return its metrics."""
        started = time.perf_counter()
        self.policy.reset(self.seed)
        if isinstance(self.policy, ClairvoyantPolicy):
            self.policy.plan_episode(self.scenario)  # the oracle only: it sees every task now
        for v in self.vehicles:
            self._next_step(v, 0.0)  # every vehicle starts free, idle where it stands
        end = self._run()
        self._close(end)
        return self.metrics(end, time.perf_counter() - started)

    # ---- the clock (subclasses) ----

    @abc.abstractmethod
    def _run(self) -> float:
        """Advance time until every task is terminal or the horizon; return the end time."""

    @abc.abstractmethod
    def _begin(self, v: VehicleRT, step: Step, t: float) -> None:
        """A step has just started at t."""

    @abc.abstractmethod
    def _settle(self, v: VehicleRT, t: float) -> None:
        """Bring the vehicle's position, altitude, soc and energy up to t within its step."""

    @abc.abstractmethod
    def _fleet_now(self, t: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """(east, north, alt, soc) of every vehicle at t, without changing them."""

    def _motion_changed(self, v: VehicleRT) -> None:
        """The vehicle's step base or rates changed (a hook for cached projections)."""
        return None

    @abc.abstractmethod
    def _charging_started(self, v: VehicleRT, t: float) -> None:
        """A queued vehicle got a pad at t."""
