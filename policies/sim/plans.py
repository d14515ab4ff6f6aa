"""How the world flies a macro action: the steps of its plan, and the physics they are
costed with.

`FlightPlanner.build_plan` turns a `Serve`, `Charge` or `Hold` into the steps a vehicle flies
from where it is (climb, cruise, land, serve, charge, hover or wait), refusing what cannot be
flown (`InvalidActionError`); `return_plan` is PX4's return to launch. The power of each flight
regime and the pack's drain for it are cached: an episode asks for a handful of values.
"""

from __future__ import annotations

import math
from dataclasses import replace

from mock_vehicle.physics.battery import battery_drain_rate_w
from mock_vehicle.physics.failsafe import BatteryFailsafe
from mock_vehicle.physics.leg import track_ground_speed_m_s
from mock_vehicle.physics.power import forward_power_w, vertical_power_w
from mock_vehicle.scenarios.model import Task, VehicleSpec
from policies.interface import Charge, MacroAction, Serve, SpeedLevel
from policies.micro import (
    CHECKPOINT_M,
    MAX_HOVERS_PER_LEG,
    MICRO_HOVER_S,
    MicroAction,
    MicroContext,
    level_airspeed_m_s,
    micro_context,
    speed_level,
)
from policies.sim.records import InvalidActionError, StationRT, Step, StepKind, TaskRT, TaskState, VehicleRT

TIME_EPS_S = 1e-6
# Within this of home a return lands at once (the mock's acceptance).
RETURN_ACCEPT_M = 1.0


class FlightPlanner:
    """Plans and their physics for one airframe in the mean wind (see the module docstring)."""

    def __init__(
        self,
        spec: VehicleSpec,
        wind_east_m_s: float,
        wind_north_m_s: float,
        failsafe: BatteryFailsafe | None,
        micro_legs: bool,
        tasks: list[TaskRT],
        task_index: dict[str, int],
        stations: list[StationRT],
        station_index: dict[str, int],
    ) -> None:
        self.spec = spec
        self.rotor = spec.rotorcraft
        self.battery = spec.battery
        self.wind_e, self.wind_n = wind_east_m_s, wind_north_m_s
        # None: no arming floor (the simulator before PX4's failsafe).
        self.failsafe = failsafe
        # Task and charge legs flown checkpoint by checkpoint (a policy with a micro level).
        self.micro_legs = micro_legs
        self.tasks, self.task_index = tasks, task_index
        self.stations, self.station_index = stations, station_index
        self._power_cache: dict[float, float] = {}
        self._drain_cache: dict[float, float] = {}
        self.hover_power_w = self.rotor.hover_power_w
        self.climb_power_w = vertical_power_w(spec.climb_rate_m_s, self.rotor)
        self.descent_power_w = vertical_power_w(-spec.descent_rate_m_s, self.rotor)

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

    def ground_speed(self, de: float, dn: float, airspeed: float, we: float, wn: float) -> float:
        return track_ground_speed_m_s(de, dn, airspeed, we, wn)

    def airspeed_for(self, level: SpeedLevel, de: float, dn: float) -> float:
        return level_airspeed_m_s(level, de, dn, self.wind_e, self.wind_n, self.spec)

    def station_at(self, east: float, north: float) -> int:
        for s in self.stations:
            if abs(s.spec.east_m - east) < 1.0 and abs(s.spec.north_m - north) < 1.0:
                return s.idx
        return -1

    def climb_step(self, alt_from: float) -> Step | None:
        target = self.spec.cruise_alt_m
        if alt_from >= target - TIME_EPS_S:
            return None
        rate = self.spec.climb_rate_m_s
        return Step(StepKind.VERTICAL, (target - alt_from) / rate, self.climb_power_w, target, rate)

    def cruise_step(self, v: VehicleRT, east: float, north: float, level: SpeedLevel) -> Step | None:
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
            cruise = self.cruise_step(v, task.spec.east_m, task.spec.north_m, action.speed)
            if cruise is not None or v.airborne or not landed:
                self.check_can_take_off(v)
                steps.append(self.climb_step(v.alt))
                steps.append(cruise)
                self.mark_micro(steps[-1])
            if landed:
                # Land on the spot, serve with the motors idle; the next plan takes off.
                if cruise is not None or v.airborne:
                    steps.append(self.land_step(self.spec.cruise_alt_m))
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
                self.check_can_take_off(v)
                steps.append(self.climb_step(v.alt))
                steps.append(self.cruise_step(v, station.spec.east_m, station.spec.north_m, action.speed))
                self.mark_micro(steps[-1])
                steps.append(self.land_step(self.spec.cruise_alt_m))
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

    def check_can_take_off(self, v: VehicleRT) -> None:
        """PX4 refuses to arm below BAT_LOW_THR: a landed vehicle that low cannot take off."""
        if not v.airborne and self.failsafe is not None and not self.failsafe.can_arm(v.soc):
            raise InvalidActionError(
                f"charge {v.soc:.3f} below the arming floor {self.failsafe.low_soc}: cannot take off"
            )

    def mark_micro(self, step: Step | None) -> None:
        if step is not None and self.micro_legs:
            step.micro_leg = True

    def land_step(self, alt_from: float) -> Step:
        rate = self.spec.descent_rate_m_s
        return Step(StepKind.VERTICAL, alt_from / rate, self.descent_power_w, 0.0, -rate)

    def return_plan(self, v: VehicleRT, fs: BatteryFailsafe) -> list[Step]:
        """PX4's return to launch from where the vehicle is: up to the return altitude (a
        higher one is kept), across to home at cruise speed (the maximum if cruise makes no
        headway), down. No way home in this wind: land where it is."""
        if math.hypot(v.home_east - v.east, v.home_north - v.north) <= RETURN_ACCEPT_M:
            return [self.land_step(v.alt)]
        steps: list[Step] = []
        alt = max(v.alt, fs.return_alt_m)
        if alt > v.alt + TIME_EPS_S:
            rate = self.spec.climb_rate_m_s
            steps.append(Step(StepKind.VERTICAL, (alt - v.alt) / rate, self.climb_power_w, alt, rate))
        for level in (SpeedLevel.CRUISE, SpeedLevel.FAST):
            try:
                cruise = self.cruise_step(v, v.home_east, v.home_north, level)
            except InvalidActionError:
                continue
            if cruise is not None:
                steps.append(cruise)
            return [*steps, self.land_step(alt)]
        return [self.land_step(v.alt)]

    def micro_context_at(self, v: VehicleRT, leg: Step, t: float, task: Task | None) -> MicroContext | None:
        """What `v` knows at a checkpoint of `leg` toward `task` (None: a charge leg); None
        when it is at the leg's end already."""
        return micro_context(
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
            on_charge_leg=task is None,
            release_s=task.release_s if task is not None else math.nan,
            deadline_s=task.deadline_s if task is not None else math.nan,
            service_s=task.service_s if task is not None else 0.0,
            hovers_on_leg=v.micro_hovers if v.micro_on else 0,
        )

    def micro_step(self, v: VehicleRT, leg: Step, t: float, ctx: MicroContext, action: MicroAction) -> Step:
        """The step a micro action (other than a divert) starts at a checkpoint of `leg`: a
        short hover, the next segment at its speed (the leg back at the front of the plan),
        or the rest of the leg. A divert on a charge leg flies on at cruise."""
        if action is MicroAction.HOVER and v.micro_hovers < MAX_HOVERS_PER_LEG:
            v.micro_hovers += 1
            v.plan.appendleft(leg)
            return Step(
                StepKind.HOVER, power_w=self.hover_power_w, until_s=t + MICRO_HOVER_S, micro_hover=True
            )
        v.micro_hovers = 0
        dist, ue, un = ctx.remaining_m, ctx.track_east, ctx.track_north
        airspeed = self.airspeed_for(speed_level(action), ue, un)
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
