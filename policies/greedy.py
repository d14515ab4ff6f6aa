"""The greedy dispatcher: the floor every learned policy must beat.

At each decision epoch, for every free vehicle and open task it computes
(vectorised, in the mean wind, at cruise airspeed):

- the arrival time: climb to cruise altitude if needed, then the leg;
- whether the service can end by the deadline, with a margin on travel time
  (a landed service first lands, then serves with the motors idle);
- the energy to get there, serve, and still reach the cheapest station and
  land, with a margin for gusts, against the charge above a reserve.

Feasible (vehicle, task) pairs are then assigned earliest-arrival first
(ties: higher priority, then earlier deadline), so two free vehicles never
chase one task and the vehicle that gets there first takes it. A vehicle left
without a task goes to charge when energy is what stops it (some task would
be on time but is out of its reach), tops up when it sits at a station with
a free pad, lands at the best station when airborne with nothing to do, and
otherwise holds. "Best station" minimises arrival time plus the expected wait
for a pad, among stations it can reach.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mock_vehicle.physics.charging import charge_time_s
from mock_vehicle.physics.leg import J_PER_WH
from policies.estimates import SpecCosts, exit_energy_j, leg_durations_s, spec_costs
from policies.interface import (
    Charge,
    FleetSnapshot,
    Hold,
    MacroAction,
    Serve,
    StationView,
    VehicleView,
)

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class GreedyConfig:
    reserve_soc: float = 0.08
    energy_margin: float = 1.2
    time_margin: float = 1.08
    # Just past the CC–CV knee (0.8): the slow tail above it would hold a pad
    # far longer than the charge it adds is worth when pads are scarce.
    charge_target_soc: float = 0.85
    top_up_below_soc: float = 0.75


class GreedyPolicy:
    name = "greedy"

    def __init__(self, config: GreedyConfig | None = None) -> None:
        self.config = config or GreedyConfig()

    def reset(self, seed: int) -> None:
        return None

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        cfg = self.config
        c = spec_costs(snapshot.spec)
        fleet = snapshot.fleet
        free_idx = np.flatnonzero(fleet.free)
        if free_idx.size == 0:
            return {}
        free_ids = [fleet.ids[i] for i in free_idx]
        now = snapshot.time_s
        we, wn = snapshot.wind_east_m_s, snapshot.wind_north_m_s
        tasks = [t for t in snapshot.tasks if t.assigned_to is None]
        st_e = np.array([s.east_m for s in snapshot.stations])
        st_n = np.array([s.north_m for s in snapshot.stations])
        actions: dict[str, MacroAction] = {}

        # Energy (J, chemical) from each task to the cheapest station, landing included.
        if tasks:
            tk_e = np.array([t.east_m for t in tasks])
            tk_n = np.array([t.north_m for t in tasks])
            deadline = np.array([t.deadline_s for t in tasks])
            service = np.array([t.service_s for t in tasks])
            landed = np.array([t.service_landed for t in tasks], dtype=np.bool_)
            stay_s, stay_j = c.service_costs(service, landed)
            priority = np.array([t.priority for t in tasks], dtype=np.float64)
            exit_j = exit_energy_j(tk_e, tk_n, st_e, st_n, c, we, wn)
            fe = fleet.east_m[free_idx]
            fn = fleet.north_m[free_idx]
            climb_s = np.maximum(0.0, c.cruise_alt_m - fleet.alt_m[free_idx]) / c.climb_rate_m_s
            avail_j = (
                np.maximum(0.0, fleet.soc[free_idx] - cfg.reserve_soc)
                * fleet.usable_capacity_wh[free_idx]
                * J_PER_WH
            )
            leg_s, _ = leg_durations_s(
                fe[:, None],
                fn[:, None],
                tk_e[None, :],
                tk_n[None, :],
                c.cruise_airspeed_m_s,
                we,
                wn,
            )
            arrival = now + climb_s[:, None] + leg_s * cfg.time_margin
            on_time = arrival + stay_s[None, :] <= deadline[None, :]
            need_j = (
                climb_s[:, None] * c.climb_w + leg_s * c.cruise_w + stay_j[None, :] + exit_j[None, :]
            ) * cfg.energy_margin
            reachable = need_j <= avail_j[:, None]
            feasible = on_time & reachable & np.isfinite(leg_s)
            energy_limited: NDArray[np.bool_] = np.asarray((on_time & ~reachable).any(axis=1))
            # Earliest arrival first; priority and deadline break ties.
            score = np.where(feasible, arrival - 1e-3 * priority[None, :] + 1e-9 * deadline[None, :], np.inf)
            for _ in range(len(free_ids)):
                flat = int(np.argmin(score))
                i, j = divmod(flat, score.shape[1])
                if not math.isfinite(score[i, j]):
                    break
                actions[free_ids[i]] = Serve(tasks[j].id)
                score[i, :] = np.inf
                score[:, j] = np.inf
        else:
            energy_limited = np.zeros(len(free_ids), dtype=bool)

        claims: dict[str, int] = {}
        for i, vid in enumerate(free_ids):
            if vid in actions:
                continue
            v = fleet.view(int(free_idx[i]))
            action = self._idle_action(snapshot, v, bool(energy_limited[i]), c, claims)
            actions[v.id] = action
            if isinstance(action, Charge):
                claims[action.station_id] = claims.get(action.station_id, 0) + 1
        return actions

    def _idle_action(
        self,
        snap: FleetSnapshot,
        v: VehicleView,
        energy_limited: bool,
        c: SpecCosts,
        claims: dict[str, int],
    ) -> MacroAction:
        cfg = self.config
        here = snap.station(v.station_id) if (v.station_id is not None and not v.airborne) else None
        if here is not None:
            pad_free_now = here.pads_busy + here.queue_length + claims.get(here.id, 0) < here.pads
            if v.soc < cfg.charge_target_soc - 0.01 and (
                energy_limited or (v.soc < cfg.top_up_below_soc and pad_free_now)
            ):
                return Charge(here.id, self._target(here))
            if not energy_limited:
                return Hold()
        if not (energy_limited or v.airborne) or (here is not None and v.soc >= cfg.charge_target_soc - 0.01):
            return Hold()  # nothing to do, or energy-limited with a full pack: charging won't help
        station = self._best_station(snap, v, c, claims)
        return Charge(station.id, self._target(station))

    def idle_action(
        self, snap: FleetSnapshot, v: VehicleView, energy_limited: bool, claims: dict[str, int]
    ) -> MacroAction:
        """Greedy's rule for a free vehicle without a task (charge, top up, land or hold);
        `claims` counts the charges already sent to each station at this epoch. The solver
        baselines use it as their charging rule."""
        return self._idle_action(snap, v, energy_limited, spec_costs(snap.spec), claims)

    def _target(self, station: StationView) -> float:
        return 1.0 if station.swap_time_s is not None else self.config.charge_target_soc

    def _best_station(
        self, snap: FleetSnapshot, v: VehicleView, c: SpecCosts, claims: dict[str, int]
    ) -> StationView:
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
        reachable = need_j * self.config.energy_margin <= have_j
        waits = np.array(
            [
                self._expected_wait(
                    s,
                    float(arrive[k]),
                    claims.get(s.id, 0),
                    charge_time_s(0.3, self._target(s), v.usable_capacity_wh, s.charger),
                )
                for k, s in enumerate(stations)
            ]
        )
        cost = np.where(reachable, arrive + waits, np.inf)
        if not np.isfinite(cost).any():
            cost = arrive  # nothing is safely reachable: make for the nearest
        return stations[int(np.argmin(cost))]

    @staticmethod
    def _expected_wait(s: StationView, arrive_s: float, extra_claims: int, charge_s: float) -> float:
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
