"""Greedy's rule for a free vehicle without a task: charge, top up, land or hold.

A vehicle left without a task goes to charge when energy is what stops it (some task
would be on time but is out of its reach), tops up when it sits at a station with a free
pad, lands at the best station when airborne with nothing to do, and otherwise holds.
"Best station" minimises arrival time plus the expected wait for a pad, among stations it
can reach. Greedy applies it to the vehicles its allocation leaves idle; the solver
baselines and the distilled allocator apply it to theirs, so the charging behaviour is the
same whichever of them decides the tasks.
"""

from __future__ import annotations

from collections.abc import Set

import numpy as np

from mock_vehicle.physics.charging import charge_time_s
from mock_vehicle.physics.leg import J_PER_WH
from policies.estimates import SpecCosts, leg_durations_s, spec_costs
from policies.interface import (
    Charge,
    FleetArrays,
    FleetSnapshot,
    Hold,
    MacroAction,
    StationView,
    VehicleStatus,
    VehicleView,
)
from policies.planning.margins import GreedyConfig


def idle_action(
    snap: FleetSnapshot,
    v: VehicleView,
    energy_limited: bool,
    claims: dict[str, int],
    config: GreedyConfig,
    costs: SpecCosts | None = None,
) -> MacroAction:
    """The rule for free vehicle `v` (see the module docstring). `energy_limited`: some open
    task is on time for it but not within its charge; `claims` counts the charges already
    sent to each station at this epoch; `costs` defaults to the snapshot spec's."""
    c = costs if costs is not None else spec_costs(snap.spec)
    here = snap.station(v.station_id) if (v.station_id is not None and not v.airborne) else None
    if here is not None:
        pad_free_now = here.pads_busy + here.queue_length + claims.get(here.id, 0) < here.pads
        if v.soc < config.charge_target_soc - 0.01 and (
            energy_limited or (v.soc < config.top_up_below_soc and pad_free_now)
        ):
            return Charge(here.id, charge_target(here, config))
        if not energy_limited:
            return Hold()
    if not (energy_limited or v.airborne) or (here is not None and v.soc >= config.charge_target_soc - 0.01):
        return Hold()  # nothing to do, or energy-limited with a full pack: charging won't help
    station = best_station(snap, v, c, claims, config)
    return Charge(station.id, charge_target(station, config))


def holds_at_station(
    fleet: FleetArrays, i: int, energy_limited: bool, station_ids: Set[str], config: GreedyConfig
) -> bool:
    """True when `idle_action` surely gives free vehicle `i` of `fleet` a plain Hold because
    it sits on the ground at a station (one of `station_ids`), energy does not limit it and
    its pack is above the top-up level or the target: the common case of an idle vehicle,
    answered from the fleet arrays without building its `VehicleView`. False: ask
    `idle_action` (it may still hold)."""
    station_id = fleet.station_id[i]
    if energy_limited or station_id is None or station_id not in station_ids:
        return False
    if fleet.alt_m[i] > 0.0 and fleet.status[i] is not VehicleStatus.LOST:  # airborne
        return False
    soc = float(fleet.soc[i])
    return not (soc < config.charge_target_soc - 0.01 and soc < config.top_up_below_soc)


def charge_target(station: StationView, config: GreedyConfig) -> float:
    """The soc a charge at `station` aims for: full at a swap station, else the target."""
    return 1.0 if station.swap_time_s is not None else config.charge_target_soc


def best_station(
    snap: FleetSnapshot, v: VehicleView, c: SpecCosts, claims: dict[str, int], config: GreedyConfig
) -> StationView:
    """The reachable station with the earliest arrival plus expected pad wait (none
    reachable: the nearest)."""
    stations = snap.stations
    st_e = np.array([s.east_m for s in stations])
    st_n = np.array([s.north_m for s in stations])
    leg_s, _ = leg_durations_s(
        np.array(v.east_m),
        np.array(v.north_m),
        st_e,
        st_n,
        c.cruise_airspeed_m_s,
        snap.wind_east_m_s,
        snap.wind_north_m_s,
    )
    climb_s = max(0.0, c.cruise_alt_m - v.alt_m) / c.climb_rate_m_s
    land_s = c.cruise_alt_m / c.descent_rate_m_s
    arrive = snap.time_s + climb_s + leg_s + land_s
    need_j = climb_s * c.climb_w + leg_s * c.cruise_w + c.landing_j
    have_j = v.soc * v.usable_capacity_wh * J_PER_WH
    reachable = need_j * config.energy_margin <= have_j
    waits = np.array(
        [
            expected_wait_s(
                s,
                float(arrive[k]),
                claims.get(s.id, 0),
                charge_time_s(0.3, charge_target(s, config), v.usable_capacity_wh, s.charger),
            )
            for k, s in enumerate(stations)
        ]
    )
    cost = np.where(reachable, arrive + waits, np.inf)
    if not np.isfinite(cost).any():
        cost = arrive  # nothing is safely reachable: make for the nearest
    return stations[int(np.argmin(cost))]


def expected_wait_s(s: StationView, arrive_s: float, extra_claims: int, charge_s: float) -> float:
    """The wait for a pad at `s` arriving at `arrive_s`, behind its queue and `extra_claims`
    vehicles sent there this epoch, each charge taking about `charge_s`."""
    ahead = s.queue_length + extra_claims
    free_now = s.pads - s.pads_busy
    if ahead < free_now:
        return 0.0
    frees = sorted(s.pad_free_at_s)
    k = ahead - free_now
    if k < len(frees):
        return max(0.0, frees[k] - arrive_s)
    rounds = (k - len(frees)) // max(s.pads, 1) + 1
    last = frees[-1] if frees else arrive_s
    return max(0.0, last + rounds * charge_s - arrive_s)
