"""When, where and with what charge each vehicle is expected free: its start in a plan.

A free vehicle starts now where it is. A busy one enters the plan when it frees up
(`expected_start`): at its task once the service ends, or landed at a station once its
charge ends. A policy's own record of what it told each vehicle (`Commitment`) sharpens
the estimate for a vehicle in the middle of a service. The solvers' routing instance
(`policies.planning.routing`) and the distilled allocator's lean epoch both start from
these estimates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mock_vehicle.physics.charging import charge_time_s
from mock_vehicle.physics.leg import J_PER_WH
from policies.estimates import SpecCosts, spec_costs
from policies.interface import (
    Charge,
    FleetSnapshot,
    MacroAction,
    Serve,
    StationView,
    TaskView,
    VehicleStatus,
)
from policies.planning.legs import airspeed_power, leg_time_s, speed_of
from policies.planning.margins import RoutingConfig


@dataclass(frozen=True)
class Commitment:
    """What a policy last told a vehicle, at what time, and when it expects it free again."""

    action: MacroAction
    issued_s: float
    free_at_s: float


@dataclass(frozen=True)
class VehicleStart:
    """Where, when and with what charge a vehicle enters the plan."""

    vehicle_id: str
    fleet_index: int
    free: bool  # free now (the plan's first step is started now)
    time_s: float
    east_m: float
    north_m: float
    alt_m: float
    soc: float
    capacity_wh: float
    station_id: str | None = None  # landed at this station

    @property
    def on_ground(self) -> bool:
        return self.alt_m <= 0.0


def heading_station(snap: FleetSnapshot, i: int) -> StationView:
    """The station a vehicle without a task is making for: the one its velocity points at,
    else (hovering, climbing, landing) the nearest."""
    f = snap.fleet
    e, n = float(f.east_m[i]), float(f.north_m[i])
    ve, vn = float(f.vel_east_m_s[i]), float(f.vel_north_m_s[i])
    speed = math.hypot(ve, vn)

    def score(s: StationView) -> float:
        de, dn = s.east_m - e, s.north_m - n
        dist = math.hypot(de, dn)
        if speed < 0.5 or dist < 1.0:
            return dist
        return -(de * ve + dn * vn) / (dist * speed)  # most aligned first

    return min(snap.stations, key=score)


def pad_wait_s(st: StationView, arrive_s: float) -> float:
    """Expected wait for a pad at `arrive_s`: none when one is free, else until the
    pad that frees after the queue ahead (a coarse estimate)."""
    if st.pads_busy + st.queue_length < st.pads:
        return 0.0
    frees = sorted(st.pad_free_at_s)
    if not frees:
        return 0.0
    k = min(st.queue_length, len(frees) - 1)
    return max(0.0, frees[k] - arrive_s)


def pad_free_at_s(st: StationView) -> float:
    """`pad_wait_s` as a time: a vehicle arriving at t waits max(0, this − t)."""
    if st.pads_busy + st.queue_length < st.pads or not st.pad_free_at_s:
        return -math.inf
    frees = sorted(st.pad_free_at_s)
    return frees[min(st.queue_length, len(frees) - 1)]


def expected_start(
    snap: FleetSnapshot,
    i: int,
    config: RoutingConfig,
    hint: Commitment | None = None,
) -> VehicleStart | None:
    """When, where and with what charge vehicle `i` of the snapshot frees up; None if lost."""
    f = snap.fleet
    status = f.status[i]
    if status is VehicleStatus.LOST:
        return None
    c = spec_costs(snap.spec)
    now = snap.time_s
    vid, cap = f.ids[i], float(f.usable_capacity_wh[i])
    e, n, alt, soc = float(f.east_m[i]), float(f.north_m[i]), float(f.alt_m[i]), float(f.soc[i])
    here = f.station_id[i] if alt <= 0.0 else None
    if bool(f.free[i]):
        return VehicleStart(vid, i, True, now, e, n, alt, soc, cap, here)
    we, wn = snap.wind_east_m_s, snap.wind_north_m_s
    action = hint.action if hint is not None else None
    cap_j = cap * J_PER_WH
    task_id = f.task_id[i]
    if task_id is not None:
        task = snap.find_task(task_id)
        if task is not None:
            return _start_after_task(snap, i, task, c, config, hint)
    # Not on a task: on the way to a station, landing, queued or charging.
    if f.station_id[i] is not None:
        st = snap.station(f.station_id[i])  # type: ignore[arg-type]
    elif isinstance(action, Charge):
        st = snap.station(action.station_id)
    else:
        st = heading_station(snap, i)
    target = (
        action.target_soc
        if isinstance(action, Charge)
        else (1.0 if st.swap_time_s is not None else config.charge_target_soc)
    )
    t, used_j = now, 0.0
    if status is VehicleStatus.LANDING:
        t += alt / c.descent_rate_m_s
        used_j += c.land_w * alt / c.descent_rate_m_s
    elif alt > 0.0:
        climb_s = max(0.0, c.cruise_alt_m - alt) / c.climb_rate_m_s
        airspeed, power_w = airspeed_power(c, speed_of(action))
        leg = leg_time_s(c, e, n, st.east_m, st.north_m, airspeed, we, wn)
        if not math.isfinite(leg):
            leg = leg_time_s(c, e, n, st.east_m, st.north_m, c.max_airspeed_m_s, we, wn)
        t += climb_s + leg + c.landing_s
        used_j += climb_s * c.climb_w + leg * power_w + c.landing_j
    soc_at = max(0.0, soc - used_j / cap_j)
    if status is not VehicleStatus.CHARGING:
        t += pad_wait_s(st, t)
    if soc_at < target:
        t += charge_time_s(soc_at, min(target, 0.99) if st.swap_time_s is None else target, cap, st.charger)
        soc_at = target
    return VehicleStart(vid, i, False, t, st.east_m, st.north_m, 0.0, soc_at, cap, st.id)


def _start_after_task(
    snap: FleetSnapshot,
    i: int,
    task: TaskView,
    c: SpecCosts,
    config: RoutingConfig,
    hint: Commitment | None,
) -> VehicleStart:
    f = snap.fleet
    now = snap.time_s
    e, n, alt, soc = float(f.east_m[i]), float(f.north_m[i]), float(f.alt_m[i]), float(f.soc[i])
    cap = float(f.usable_capacity_wh[i])
    if f.status[i] is VehicleStatus.SERVING:
        if hint is not None and isinstance(hint.action, Serve) and hint.action.task_id == task.id:
            # It may have arrived late (gusts): then a tenth of the service is left at least.
            rest_s = max(hint.free_at_s - now, 0.1 * task.service_s)
        else:
            rest_s = task.service_s  # when the service began is unknown: the whole of it
        t = now + min(rest_s, task.service_s)
        used_j = 0.0 if task.service_landed else (t - now) * c.hover_w
    else:
        airspeed, power_w = airspeed_power(c, speed_of(hint.action if hint is not None else None))
        climb_s = max(0.0, c.cruise_alt_m - alt) / c.climb_rate_m_s
        leg = leg_time_s(
            c, e, n, task.east_m, task.north_m, airspeed, snap.wind_east_m_s, snap.wind_north_m_s
        )
        if not math.isfinite(leg):
            leg = math.hypot(task.east_m - e, task.north_m - n) / max(
                1.0, math.hypot(float(f.vel_east_m_s[i]), float(f.vel_north_m_s[i]))
            )
        stay_s, stay_j = (
            (c.landing_s + task.service_s, c.landing_j)
            if task.service_landed
            else (task.service_s, task.service_s * c.hover_w)
        )
        t = now + climb_s + leg + stay_s
        used_j = climb_s * c.climb_w + leg * power_w + stay_j
    soc_at = max(0.0, soc - used_j / (cap * J_PER_WH))
    alt_after = 0.0 if task.service_landed else c.cruise_alt_m  # a landed service ends on the ground
    return VehicleStart(f.ids[i], i, False, t, task.east_m, task.north_m, alt_after, soc_at, cap)
