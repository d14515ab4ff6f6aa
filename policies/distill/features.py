"""Candidate features of the distilled allocator: one row per (free vehicle, open task), plus
one "no task" row per free vehicle.

Everything is read off the rolling-horizon `RoutingInstance` the solver baselines plan on
(`policies/baselines/routing.py`), so the student sees exactly what its teacher sees: every
vehicle, busy ones at their expected free time and place, the open unassigned tasks, the
legs at the planned airspeed, time windows on arrival, the energy budget above the reserve
and the way home. The features are relative (slack, arrival against the other vehicles',
energy against the budget) and scaled to about unit size, so one network serves every
fleet size: nothing here is sized by N.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mock_vehicle.physics.leg import J_PER_WH
from policies.baselines.routing import RoutingInstance

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

TIME_SCALE_S = 600.0
CLIP = 4.0
# Slack a candidate may lack and still be offered (s): the solver's legs carry a time margin.
SLACK_TOLERANCE_S = 0.0

TASK_FEATURES = (
    "slack",  # window close − start of service, scaled
    "travel",  # the leg there (climb included)
    "wait",  # release − arrival (a task not yet released), scaled
    "energy_ratio",  # (leg + service + way home) / budget
    "energy_left",  # budget − that, as a fraction of the pack
    "lead_over_others",  # the best other vehicle's arrival − ours (> 0: we are first)
    "lead_over_free",  # the same against the other free vehicles only
    "shorter_than_others",  # the best other vehicle's leg − ours (the solver minimises legs)
    "shorter_than_free",  # the same against the other free vehicles only
    "earlier_others",  # how many other vehicles arrive first and can serve it
    "only_me",  # no other vehicle can serve it in time
    "urgency",  # window close − now
    "service",
    "priority",
    "follow_ups",  # open tasks still reachable in time after serving this one
    "nearest_task",  # leg to the nearest other open task
)
CONTEXT_FEATURES = (
    "soc",
    "budget",  # energy budget above the reserve, as a fraction of the pack
    "feasible_tasks",  # how many tasks this vehicle can serve in time and charge
    "free_vehicles",  # other free vehicles, per vehicle of the fleet
    "open_tasks",  # open unassigned tasks per vehicle
    "tightest_slack",  # the least slack over the tasks it can serve
    "on_ground",
    "best_lead",  # the largest lead_over_others of its feasible tasks
)
N_FEATURES = 1 + len(TASK_FEATURES) + len(CONTEXT_FEATURES)  # the first is the "no task" flag


@dataclass(frozen=True, eq=False)
class Candidates:
    """The candidates of one epoch: `features[v, c]` for free vehicle v (fleet order among
    the free ones) and candidate c — the open tasks in instance order, then "no task" last."""

    starts: tuple[int, ...]  # instance start index of each free vehicle
    features: FloatArray  # (free vehicles, tasks + 1, N_FEATURES)
    mask: BoolArray  # (free vehicles, tasks + 1): offered (in time and within the charge)

    @property
    def n_tasks(self) -> int:
        return int(self.features.shape[1]) - 1


@dataclass(frozen=True, eq=False)
class FlatCandidates:
    """The offered candidates of an epoch as one list: (free vehicle row, task column) pairs —
    each vehicle's `per_vehicle` soonest-arriving offered tasks — then one "no task" entry per
    free vehicle (column −1). The allocator picks from this list one entry at a time."""

    features: FloatArray  # (entries, N_FEATURES)
    rows: NDArray[np.int64]
    cols: NDArray[np.int64]  # task column, −1 for "no task"


def flatten(cands: Candidates, per_vehicle: int) -> FlatCandidates:
    nt = cands.n_tasks
    rows: list[int] = []
    cols: list[int] = []
    travel = cands.features[:, :nt, 1 + TASK_FEATURES.index("travel")]
    for r in range(len(cands.starts)):
        offered = np.flatnonzero(cands.mask[r, :nt])
        if offered.size > per_vehicle:
            offered = offered[np.argsort(travel[r, offered], kind="stable")[:per_vehicle]]
        rows.extend([r] * offered.size)
        cols.extend(int(c) for c in np.sort(offered))
    rows.extend(range(len(cands.starts)))
    cols.extend([-1] * len(cands.starts))
    r_arr, c_arr = np.array(rows, dtype=np.int64), np.array(cols, dtype=np.int64)
    feats = cands.features[r_arr, np.where(c_arr >= 0, c_arr, nt)]
    return FlatCandidates(feats, r_arr, c_arr)


def _scaled(x: FloatArray) -> FloatArray:
    return np.clip(x / TIME_SCALE_S, -CLIP, CLIP)


def _best_excluding_self(values: FloatArray, rows: NDArray[np.int64], among: BoolArray) -> FloatArray:
    """For each row r of `rows`: the least of `values[k, j]` over the vehicles k in `among`,
    k ≠ r, per column j (inf where there is none). Two passes of argmin, no per-row loop."""
    pool = np.where(among[:, None], values, np.inf)
    first = pool.argmin(axis=0)
    best = pool[first, np.arange(pool.shape[1])]
    masked = pool.copy()
    masked[first, np.arange(pool.shape[1])] = np.inf
    second = masked.min(axis=0)
    out: FloatArray = np.where(first[None, :] == rows[:, None], second[None, :], best[None, :])
    return out


def candidates(inst: RoutingInstance) -> Candidates:
    """The candidate features of every free vehicle of `inst`."""
    free = tuple(k for k, s in enumerate(inst.starts) if s.free)
    nv, nt = inst.n_vehicles, len(inst.tasks)
    nf = len(free)
    feats = np.zeros((nf, nt + 1, N_FEATURES))
    mask = np.zeros((nf, nt + 1), dtype=np.bool_)
    mask[:, nt] = True
    if not free:
        return Candidates(free, feats, mask)
    rows = np.array(free, dtype=np.int64)
    cap_j = np.array([inst.starts[k].capacity_wh for k in free]) * J_PER_WH
    budget = inst.energy_budget_j[rows]
    ctx = np.zeros((nf, len(CONTEXT_FEATURES)))
    ctx[:, 0] = [inst.starts[k].soc for k in free]
    ctx[:, 1] = budget / cap_j
    ctx[:, 3], ctx[:, 4] = (nf - 1) / max(nv, 1), nt / max(nv, 1)
    ctx[:, 6] = [float(inst.starts[k].on_ground) for k in free]
    ctx[:, 5], ctx[:, 7] = CLIP, -CLIP
    if nt:
        tn = np.arange(nv, nv + nt)
        t0 = np.array([s.time_s for s in inst.starts])
        leg = inst.travel_s[:nv, nv : nv + nt]
        arrive = t0[:, None] + leg  # (vehicles, tasks)
        w_open, w_close = inst.window_open_s[tn], inst.window_close_s[tn]
        begin = np.maximum(arrive, w_open[None, :])
        slack = w_close[None, :] - begin
        need = inst.energy_j[:nv, nv : nv + nt] + inst.energy_j[tn, inst.end_node][None, :]
        ok = (slack >= -SLACK_TOLERANCE_S) & (need <= inst.energy_budget_j[:, None]) & np.isfinite(arrive)
        arrive_ok = np.where(ok, arrive, np.inf)
        leg_ok = np.where(ok, leg, np.inf)
        # Follow-ups: tasks j' still reachable after j, from j's earliest service end.
        end_j = np.min(np.where(ok, begin, np.inf), axis=0) + inst.service_s[tn]
        leg_tt = inst.travel_s[nv : nv + nt, nv : nv + nt]
        reach = end_j[:, None] + leg_tt <= w_close[None, :]
        np.fill_diagonal(reach, False)
        follow = reach.sum(axis=1).astype(np.float64)
        nearest = (leg_tt + np.diag(np.full(nt, np.inf))).min(axis=1) if nt > 1 else np.full(nt, np.inf)
        is_free = np.array([s.free for s in inst.starts], dtype=np.bool_)
        everyone = np.ones(nv, dtype=np.bool_)
        far = CLIP * TIME_SCALE_S

        best_other = _best_excluding_self(arrive_ok, rows, everyone)
        best_free = _best_excluding_self(arrive_ok, rows, is_free)
        best_leg = _best_excluding_self(leg_ok, rows, everyone)
        best_leg_free = _best_excluding_self(leg_ok, rows, is_free)
        mine_arrive, mine_leg = arrive[rows], leg[rows]
        # Vehicles that arrive first and can serve it (strict: a vehicle never counts itself).
        earlier = (arrive_ok[None, :, :] < mine_arrive[:, None, :]).sum(axis=1).astype(np.float64)
        task = np.stack(
            [
                _scaled(slack[rows]),
                _scaled(mine_leg),
                _scaled(np.maximum(0.0, w_open[None, :] - mine_arrive)),
                np.clip(need[rows] / np.maximum(budget, 1.0)[:, None], 0.0, CLIP),
                np.clip((budget[:, None] - need[rows]) / cap_j[:, None], -1.0, 1.0),
                _scaled(np.where(np.isfinite(best_other), best_other - mine_arrive, far)),
                _scaled(np.where(np.isfinite(best_free), best_free - mine_arrive, far)),
                _scaled(np.where(np.isfinite(best_leg), best_leg - mine_leg, far)),
                _scaled(np.where(np.isfinite(best_leg_free), best_leg_free - mine_leg, far)),
                np.minimum(earlier, CLIP),
                (~np.isfinite(best_other)).astype(np.float64),
                np.broadcast_to(_scaled(w_close - inst.time_s), (nf, nt)),
                np.broadcast_to(_scaled(inst.service_s[tn]), (nf, nt)),
                np.broadcast_to(np.array([t.priority for t in inst.tasks], dtype=np.float64) / 3.0, (nf, nt)),
                np.broadcast_to(np.minimum(follow, 10.0) / 10.0, (nf, nt)),
                np.broadcast_to(_scaled(nearest), (nf, nt)),
            ],
            axis=2,
        )
        mine = ok[rows]
        mask[:, :nt] = mine
        feats[:, :nt, 1 : 1 + len(TASK_FEATURES)] = task
        ctx[:, 2] = np.minimum(mine.sum(axis=1), 10.0) / 10.0
        has = mine.any(axis=1)
        lead_arrive = task[:, :, TASK_FEATURES.index("lead_over_others")]
        ctx[has, 5] = np.where(mine, task[:, :, 0], np.inf).min(axis=1)[has]
        ctx[has, 7] = np.where(mine, lead_arrive, -np.inf).max(axis=1)[has]
    feats[:, :, 1 + len(TASK_FEATURES) :] = ctx[:, None, :]
    feats[:, nt, 0] = 1.0
    return Candidates(free, feats, mask)
