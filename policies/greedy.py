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
otherwise holds (`policies.planning.idle`, the rule the solvers and the
distilled allocator share). "Best station" minimises arrival time plus the
expected wait for a pad, among stations it can reach.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from mock_vehicle.physics.leg import J_PER_WH
from policies.estimates import exit_energy_j, leg_durations_s, spec_costs
from policies.interface import BoolArray, Charge, FleetSnapshot, MacroAction, Serve
from policies.planning.idle import idle_action
from policies.planning.margins import GreedyConfig, landed_floor_j

__all__ = ["GreedyConfig", "GreedyPolicy"]  # GreedyConfig lives with the planning pieces it configures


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
            approach_j = climb_s[:, None] * c.climb_w + leg_s * c.cruise_w
            need_j = (approach_j + stay_j[None, :] + exit_j[None, :]) * cfg.energy_margin
            if landed.any():
                # Landed: still above the arming floor on the ground (margins.landed_floor_j).
                floor_j = landed_floor_j(cfg, c.landing_j, fleet.usable_capacity_wh[free_idx])
                floored = approach_j * cfg.energy_margin + floor_j[:, None]
                need_j = np.where(landed[None, :], np.maximum(need_j, floored), need_j)
            reachable = need_j <= avail_j[:, None]
            feasible = on_time & reachable & np.isfinite(leg_s)
            energy_limited: BoolArray = np.asarray((on_time & ~reachable).any(axis=1))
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
            action = idle_action(snapshot, v, bool(energy_limited[i]), claims, cfg, c)
            actions[v.id] = action
            if isinstance(action, Charge):
                claims[action.station_id] = claims.get(action.station_id, 0) + 1
        return actions
