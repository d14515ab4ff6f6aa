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
from dataclasses import replace

import numpy as np

from mock_vehicle.physics.battery import usable_capacity_wh
from mock_vehicle.physics.failsafe import BatteryFailsafe, FailsafeResponse
from mock_vehicle.physics.leg import J_PER_WH, track_ground_speed_m_s
from mock_vehicle.scenarios.model import Scenario
from policies.interface import (
    Charge,
    ClairvoyantPolicy,
    FleetSnapshot,
    FloatArray,
    Hold,
    MacroAction,
    Policy,
    Serve,
    SpeedLevel,
    VehicleStatus,
)
from policies.micro import (
    DIVERT_CHARGE_TARGET_SOC,
    LegOutcome,
    MicroAction,
    MicroHook,
)
from policies.sim.metrics import EpisodeMetrics, episode_metrics
from policies.sim.plans import RETURN_ACCEPT_M, TIME_EPS_S, FlightPlanner
from policies.sim.records import (
    TERMINAL_TASK_STATES,
    InvalidActionError,
    StationRT,
    Step,
    StepKind,
    TaskRT,
    TaskState,
    VehicleRT,
)
from policies.sim.view import WorldView
from policies.snapshot import PadCharge, WindEstimate, pad_free_at_s

log = logging.getLogger(__name__)

# The records and constants other modules read from here.
__all__ = [
    "PX4_FAILSAFE",
    "RETURN_ACCEPT_M",
    "TERMINAL_TASK_STATES",
    "TIME_EPS_S",
    "FleetWorld",
    "InvalidActionError",
    "Step",
    "StepKind",
    "TaskRT",
    "TaskState",
    "VehicleRT",
]


# PX4's battery failsafe as the mock vehicle flies it (the engines' default).
PX4_FAILSAFE = BatteryFailsafe.px4_default()
# A vehicle asked more often than this at one instant holds until the next epoch.
MAX_DECISIONS_PER_INSTANT = 4


class FleetWorld(abc.ABC):
    """Shared state and rules; subclasses run the clock (see `run`).

    The episode's state machine: decisions, step sequencing, the micro level's checkpoints,
    PX4's battery failsafe, tasks and stations. Its transitions read and write the same
    vehicle, task and station records and call one another (a finished step starts the
    next, a failsafe releases a task), so they stay one class, in sections; what stands
    apart is elsewhere: the plans and their physics (`plans.py`), the records
    (`records.py`), the policies' view (`view.py`), the metrics (`metrics.py`)."""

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
        ordered = sorted(scenario.tasks, key=lambda t: (t.release_s, t.id))
        self.tasks = [TaskRT(i, t) for i, t in enumerate(ordered)]
        self.task_index = {t.spec.id: t.idx for t in self.tasks}
        # A policy with a micro level flies its legs checkpoint by checkpoint.
        self.micro: MicroHook | None = getattr(policy, "micro", None)
        self.planner = FlightPlanner(
            spec, self.wind_e, self.wind_n, failsafe, self.micro is not None,
            self.tasks, self.task_index, self.stations, self.station_index,
        )  # fmt: skip
        for v in self.vehicles:
            v.station = self._station_at(v.east, v.north)
        self.open_tasks: dict[int, TaskRT] = {}
        self.terminal_count = 0
        self.epoch_needed = False
        self.decisions = 0
        self.decision_epochs = 0
        self.decide_cpu_s = 0.0
        self.invalid_actions = 0
        self.hover_power_w = self.rotor.hover_power_w
        self.clock_s = 0.0  # the time of the event being handled (for subclasses' bookkeeping)
        self.view = WorldView(
            self.vehicles, self.stations, self.tasks, self.open_tasks, spec,
            WindEstimate(self.wind_e, self.wind_n, self.wind.gust_std_m_s),
        )  # fmt: skip
        self.vehicle_ids = self.view.vehicle_ids  # fleet order, as every snapshot lists them
        # None: no failsafe, no arming floor, no stranding (the simulator before it had them).
        self.failsafe = failsafe
        self.failsafe_returns = 0  # returns to home the failsafe started
        self.failsafe_landings = 0  # landings in place it started

    # ---- physics and plans (`policies.sim.plans`) ----

    def forward_power(self, airspeed_m_s: float) -> float:
        return self.planner.forward_power(airspeed_m_s)

    def drain_w(self, power_w: float) -> float:
        """Chemical power drawn from the pack for a motor load."""
        return self.planner.drain_w(power_w)

    def soc_rate_per_s(self, v: VehicleRT, power_w: float) -> float:
        return self.planner.drain_w(power_w) / (v.cap_wh * J_PER_WH)

    def ground_speed(self, de: float, dn: float, airspeed: float, we: float, wn: float) -> float:
        return track_ground_speed_m_s(de, dn, airspeed, we, wn)

    def airspeed_for(self, level: SpeedLevel, de: float, dn: float) -> float:
        return self.planner.airspeed_for(level, de, dn)

    def build_plan(self, v: VehicleRT, action: MacroAction) -> list[Step]:
        """The steps that fly `action` from where `v` is (InvalidActionError: refused)."""
        return self.planner.build_plan(v, action)

    def _station_at(self, east: float, north: float) -> int:
        return self.planner.station_at(east, north)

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
        task = self.tasks[v.task].spec if v.task >= 0 else None
        ctx = self.planner.micro_context_at(v, leg, t, task)
        if ctx is None:
            return replace(leg, micro_leg=False)
        if not v.micro_on:
            v.micro_hovers = 0
        v.micro_on = True
        action = micro.choose(ctx)
        if action is MicroAction.DIVERT and task is not None:
            self._divert_to_charge(v, t)
            return None
        return self.planner.micro_step(v, leg, t, ctx, action)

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
            v.plan = deque([self.planner.land_step(v.alt), *rest])
            self._next_step(v, t)
            return
        self._interrupt(v, t)
        self._release_task(v)
        v.failsafe = response
        if response is FailsafeResponse.RETURN:
            self.failsafe_returns += 1
            plan = self.planner.return_plan(v, fs)
        else:
            self.failsafe_landings += 1
            plan = [self.planner.land_step(v.alt)]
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
        return self.view.at(t, *self._fleet_now(t))

    def metrics(self, end_time_s: float, wall_s: float) -> EpisodeMetrics:
        return episode_metrics(
            self.tasks, self.vehicles, self.decisions, self.decision_epochs, self.invalid_actions,
            self.decide_cpu_s, end_time_s, wall_s,
        )  # fmt: skip

    def start(self) -> None:
        """Every vehicle starts free, idle where it stands, at t = 0."""
        for v in self.vehicles:
            self._next_step(v, 0.0)

    def close(self, t: float) -> None:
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
        self.start()
        end = self._run()
        self.close(end)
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
