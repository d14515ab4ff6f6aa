"""The event-driven fleet simulator: time jumps from event to event.

Each step of a plan is solved in closed form when it begins: a cruise leg's
duration comes from the ground speed in the mean wind plus the gust averaged
over the leg, drawn from its exact Gaussian law (physics.wind); the battery
drains linearly at constant power, so the moment it would empty is known and
scheduled as an event, and so is the moment it reaches the next level of PX4's
battery failsafe. Between events nothing is computed; positions and
charge in the middle of a step are interpolated when a snapshot needs them.
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections.abc import Generator
from enum import IntEnum

import numpy as np

from mock_vehicle.physics.charging import soc_after_charge
from mock_vehicle.physics.failsafe import BatteryFailsafe
from mock_vehicle.physics.leg import J_PER_WH, sample_leg_duration_s
from mock_vehicle.scenarios.model import Scenario
from policies.interface import FloatArray, Policy, VehicleStatus
from policies.sim.world import PX4_FAILSAFE, TIME_EPS_S, FleetWorld, Step, StepKind, VehicleRT


class _Ev(IntEnum):
    RELEASE = 0
    DEADLINE = 1
    STEP_END = 2
    CRASH = 3
    WAKE = 4
    EPOCH = 5
    FAILSAFE = 6


class EventSimulator(FleetWorld):
    def __init__(
        self,
        scenario: Scenario,
        policy: Policy,
        seed: int,
        *,
        failsafe: BatteryFailsafe | None = PX4_FAILSAFE,
    ) -> None:
        super().__init__(scenario, policy, seed, failsafe=failsafe)
        self._heap: list[tuple[float, int, _Ev, int, int]] = []
        self._seq = itertools.count()
        # Each vehicle's motion within its step, one row per vehicle, refreshed only
        # for vehicles whose step changed: snapshots then project the whole fleet at once.
        self._kin = np.zeros((len(self.vehicles), 9))
        self._kin_stale: set[int] = set(range(len(self.vehicles)))

    def _push(self, t: float, kind: _Ev, idx: int, epoch: int = 0) -> None:
        heapq.heappush(self._heap, (t, next(self._seq), kind, idx, epoch))

    def _run(self) -> float:
        epochs = self.epochs()
        try:
            while True:
                self.decide(next(epochs))
        except StopIteration as stop:
            end_s: float = stop.value
            return end_s

    def epochs(self) -> Generator[float, None, float]:
        """Advance the clock, yielding each time a decision epoch is due (its time);
        the caller decides (or not) before asking for the next. Returns the end time."""
        for task in self.tasks:
            self._push(task.spec.release_s, _Ev.RELEASE, task.idx)
        for task in sorted(self.tasks, key=lambda x: x.spec.deadline_s):
            self._push(task.spec.deadline_s, _Ev.DEADLINE, task.idx)
        t = 0.0
        heap = self._heap
        while True:
            if self.epoch_needed:
                self.epoch_needed = False
                yield t
            if self.all_tasks_terminal or not heap:
                break
            t_next = heap[0][0]
            if t_next > self.horizon_s:
                t = self.horizon_s
                break
            t = max(t, t_next)
            while heap and heap[0][0] <= t + TIME_EPS_S:
                _, _, kind, idx, epoch = heapq.heappop(heap)
                self._handle(kind, idx, epoch, t)
        return t

    def schedule_epoch(self, t: float) -> None:
        """Make a decision epoch happen at t (fixed-step and barrier alignments use this)."""
        self._push(t, _Ev.EPOCH, -1)

    def _handle(self, kind: _Ev, idx: int, epoch: int, t: float) -> None:
        self.clock_s = t
        if kind is _Ev.EPOCH:
            self.epoch_needed = True
            self.epoch_scheduled(t)
            return
        if kind is _Ev.RELEASE:
            self.release_task(self.tasks[idx])
            return
        if kind is _Ev.DEADLINE:
            self.deadline_passed(self.tasks[idx], t)
            return
        v = self.vehicles[idx]
        if epoch != v.epoch or v.status is VehicleStatus.LOST:
            return  # superseded by a later decision
        self._settle(v, t)
        if kind is _Ev.CRASH:
            self.vehicle_lost(v, t)
        elif kind is _Ev.FAILSAFE:
            trigger = self.failsafe_trigger(v)
            if trigger is not None:
                self.battery_failsafe(v, t, trigger[1])
        else:
            self.finish_step(v, t)

    def epoch_scheduled(self, t: float) -> None:
        """A `schedule_epoch` time has come (a hook for subclasses)."""
        return None

    # ---- the clock ----

    def _begin(self, v: VehicleRT, step: Step, t: float) -> None:
        kind = step.kind
        if kind is StepKind.WAIT:
            v.step_end = step.until_s
            if math.isfinite(step.until_s):
                self._push(max(t, step.until_s), _Ev.WAKE, v.idx, v.epoch)
            return
        if kind is StepKind.CHARGE:
            v.step_end = math.inf
            if v.status is VehicleStatus.CHARGING:
                self._charging_started(v, t)
            return
        if kind is StepKind.CRUISE:
            duration = self._cruise_duration(v, step)
            end = t + duration
            v.vel_e = (step.target_east_m - v.east) / duration
            v.vel_n = (step.target_north_m - v.north) / duration
        elif kind is StepKind.HOVER:
            end = max(t, step.until_s)
        else:
            end = t + step.duration_s
        v.step_end = end
        rate = self.soc_rate_per_s(v, step.power_w)
        t_empty = t + v.soc / rate if rate > 0.0 else math.inf
        trigger = self.failsafe_trigger(v) if rate > 0.0 else None
        # The soc is linear in time within the step: the threshold is met in closed form.
        t_failsafe = t + max(v.soc - trigger[0], 0.0) / rate if trigger is not None else math.inf
        if t_failsafe < end and t_failsafe <= t_empty:
            self._push(t_failsafe, _Ev.FAILSAFE, v.idx, v.epoch)
        elif t_empty < end:
            self._push(t_empty, _Ev.CRASH, v.idx, v.epoch)
        elif math.isfinite(end):
            self._push(end, _Ev.WAKE if kind is StepKind.HOVER else _Ev.STEP_END, v.idx, v.epoch)

    def _cruise_duration(self, v: VehicleRT, step: Step) -> float:
        de = step.target_east_m - v.east
        dn = step.target_north_m - v.north
        dist = math.hypot(de, dn)
        return sample_leg_duration_s(dist, de / dist, dn / dist, step.airspeed_m_s, self.wind, self.rng)

    def _charging_started(self, v: VehicleRT, t: float) -> None:
        self._kin_stale.add(v.idx)
        end = self.stations[v.station].busy[v.idx]
        v.step_end = end
        self._push(end, _Ev.STEP_END, v.idx, v.epoch)

    def _project(self, v: VehicleRT, t: float) -> tuple[float, float, float, float, float]:
        """(east, north, alt, soc, energy drawn in Wh) at t within the current step."""
        step = v.step
        dt = t - v.step_t0
        if step is None or dt <= 0.0:
            return v.east, v.north, v.alt, v.soc, 0.0
        kind = step.kind
        if kind is StepKind.WAIT:
            return v.east, v.north, v.alt, v.soc, 0.0
        if kind is StepKind.CHARGE:
            if v.status is not VehicleStatus.CHARGING:
                return v.east, v.north, v.alt, v.soc, 0.0
            soc = soc_after_charge(v.step_soc0, dt, v.cap_wh, self.stations[v.station].charger)
            return v.east, v.north, v.alt, min(soc, step.target_soc), 0.0
        drain_w = self.drain_w(step.power_w)
        soc = v.step_soc0 - drain_w * dt / (v.cap_wh * J_PER_WH)
        east, north, alt = v.east, v.north, v.alt
        if kind is StepKind.CRUISE:
            span = v.step_end - v.step_t0
            frac = 1.0 if span <= 0.0 else min(1.0, dt / span)
            east = v.step_east0 + frac * (step.target_east_m - v.step_east0)
            north = v.step_north0 + frac * (step.target_north_m - v.step_north0)
        elif kind is StepKind.VERTICAL:
            alt = v.step_alt0 + step.vertical_speed_m_s * dt
            alt = min(alt, step.alt_to_m) if step.vertical_speed_m_s > 0 else max(alt, step.alt_to_m)
        return east, north, alt, soc, drain_w * dt / J_PER_WH

    def _settle(self, v: VehicleRT, t: float) -> None:
        east, north, alt, soc, energy_wh = self._project(v, t)
        v.distance_m += math.hypot(east - v.east, north - v.north)
        v.east, v.north, v.alt, v.soc = east, north, alt, soc
        v.energy_wh += energy_wh
        v.step_t0, v.step_soc0 = t, soc
        v.step_east0, v.step_north0, v.step_alt0 = east, north, alt
        self._kin_stale.add(v.idx)

    def _motion_changed(self, v: VehicleRT) -> None:
        self._kin_stale.add(v.idx)

    def _fleet_now(self, t: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        kin = self._kin
        for i in self._kin_stale:
            v = self.vehicles[i]
            kin[i] = (
                v.step_t0,
                v.step_east0,
                v.step_north0,
                v.step_alt0,
                v.step_soc0,
                v.vel_e,
                v.vel_n,
                v.vel_up,
                v.soc_rate,
            )
        self._kin_stale.clear()
        dt = np.maximum(t - kin[:, 0], 0.0)
        east = kin[:, 1] + kin[:, 5] * dt
        north = kin[:, 2] + kin[:, 6] * dt
        alt = kin[:, 3] + kin[:, 7] * dt
        soc = kin[:, 4] - kin[:, 8] * dt
        for v in self.vehicles:
            if v.status is VehicleStatus.CHARGING:
                soc[v.idx] = self._project(v, t)[3]
        return east, north, alt, soc
