"""The fixed-tick reference simulator: the same world, integrated step by step.

Every tick (1 s by default) each vehicle's gust state takes an exact OU step,
a cruising vehicle advances by its instantaneous ground speed, and the battery
drains by power × time, with steps that end inside a tick handing the rest of
the tick to the next step; a level of PX4's battery failsafe reached inside a
tick cuts the step there, as a step's end does. Decisions are taken at tick boundaries. It is the
baseline the event-driven simulator is measured against (benchmarks/), and
the shape of the integration the MAVLink mock vehicle runs.
"""

from __future__ import annotations

import math

import numpy as np

from mock_vehicle.physics.charging import charge_time_s, soc_after_charge
from mock_vehicle.physics.failsafe import BatteryFailsafe, FailsafeResponse
from mock_vehicle.physics.leg import J_PER_WH
from mock_vehicle.physics.wind import ou_stationary_sample, ou_step
from mock_vehicle.scenarios.model import Scenario
from policies.interface import FloatArray, Policy, VehicleStatus
from policies.sim.world import PX4_FAILSAFE, TIME_EPS_S, FleetWorld, Step, StepKind, VehicleRT


class TickSimulator(FleetWorld):
    def __init__(
        self,
        scenario: Scenario,
        policy: Policy,
        seed: int,
        tick_s: float = 1.0,
        *,
        failsafe: BatteryFailsafe | None = PX4_FAILSAFE,
    ) -> None:
        if tick_s <= 0.0:
            raise ValueError("tick_s must be positive")
        super().__init__(scenario, policy, seed, failsafe=failsafe)
        self.tick_s = tick_s

    def _run(self) -> float:
        dt = self.tick_s
        gusts = ou_stationary_sample(self.wind, self.rng, size=len(self.vehicles))
        by_deadline = sorted(self.tasks, key=lambda x: x.spec.deadline_s)
        next_release = next_deadline = 0
        k = 0
        t = 0.0
        while t <= self.horizon_s:
            while (
                next_release < len(self.tasks) and self.tasks[next_release].spec.release_s <= t + TIME_EPS_S
            ):
                self.release_task(self.tasks[next_release])
                next_release += 1
            while next_deadline < len(by_deadline) and by_deadline[next_deadline].spec.deadline_s <= t:
                self.deadline_passed(by_deadline[next_deadline], t)
                next_deadline += 1
            if self.epoch_needed:
                self.decide(t)
            if self.all_tasks_terminal:
                break
            gusts = ou_step(gusts, dt, self.wind, self.rng)
            for v in self.vehicles:
                if v.status is not VehicleStatus.LOST:
                    self._advance(v, t, dt, gusts[v.idx])
            k += 1
            t = k * dt
        return min(t, self.horizon_s)

    def _advance(self, v: VehicleRT, t: float, dt: float, gust: FloatArray) -> None:
        now = t
        remaining = dt
        while remaining > TIME_EPS_S and v.step is not None and v.status is not VehicleStatus.LOST:
            step = v.step
            kind = step.kind
            if kind is StepKind.WAIT:
                if step.until_s > now + remaining:
                    return
                now = max(now, step.until_s)
                remaining = t + dt - now
                self.finish_step(v, now)
                continue
            if kind is StepKind.CHARGE:
                if v.status is not VehicleStatus.CHARGING:
                    return
                charger = self.stations[v.station].charger
                need = charge_time_s(v.soc, step.target_soc, v.cap_wh, charger)
                if need > remaining:
                    v.soc = soc_after_charge(v.soc, remaining, v.cap_wh, charger)
                    return
                v.soc = step.target_soc
                now += need
                remaining -= need
                self.finish_step(v, now)
                continue
            vg = 0.0
            if kind is StepKind.CRUISE:
                de = step.target_east_m - v.east
                dn = step.target_north_m - v.north
                dist = math.hypot(de, dn)
                vg = self.ground_speed(
                    de / dist,
                    dn / dist,
                    step.airspeed_m_s,
                    self.wind_e + gust[0],
                    self.wind_n + gust[1],
                )
                left = dist / vg if vg > 0.0 else math.inf
            elif kind is StepKind.HOVER:
                left = step.until_s - now
            else:
                left = v.step_t0 + step.duration_s - now
            use = min(max(left, 0.0), remaining)
            drain_w = self.drain_w(step.power_w)
            rate = drain_w / (v.cap_wh * J_PER_WH)
            response: FailsafeResponse | None = None
            trigger = self.failsafe_trigger(v) if rate > 0.0 else None
            if trigger is not None:
                to_threshold = max(v.soc - trigger[0], 0.0) / rate
                if to_threshold < left and to_threshold <= use:
                    use, response = to_threshold, trigger[1]
            if rate > 0.0 and v.soc < rate * use:
                t_empty = v.soc / rate
                v.energy_wh += drain_w * t_empty / J_PER_WH
                self.vehicle_lost(v, now + t_empty)
                return
            v.soc -= rate * use
            v.energy_wh += drain_w * use / J_PER_WH
            now += use
            remaining -= use
            done = response is None and left <= use
            if kind is StepKind.CRUISE:
                v.vel_e, v.vel_n = de / dist * vg, dn / dist * vg
                if done:
                    v.distance_m += dist
                    v.east, v.north = step.target_east_m, step.target_north_m
                else:
                    v.distance_m += vg * use
                    v.east += v.vel_e * use
                    v.north += v.vel_n * use
            elif kind is StepKind.VERTICAL:
                v.alt = step.alt_to_m if done else v.alt + step.vertical_speed_m_s * use
            if response is not None:
                self.battery_failsafe(v, now, response)  # the rest of the tick goes to its plan
                continue
            if not done:
                return
            self.finish_step(v, now)

    def _begin(self, v: VehicleRT, step: Step, t: float) -> None:
        v.step_end = math.inf

    def _charging_started(self, v: VehicleRT, t: float) -> None:
        return None

    def _settle(self, v: VehicleRT, t: float) -> None:
        return None  # the state is integrated up to the current tick already

    def _fleet_now(self, t: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        vs = self.vehicles
        n = len(vs)
        return (
            np.fromiter((v.east for v in vs), np.float64, n),
            np.fromiter((v.north for v in vs), np.float64, n),
            np.fromiter((v.alt for v in vs), np.float64, n),
            np.fromiter((v.soc for v in vs), np.float64, n),
        )
