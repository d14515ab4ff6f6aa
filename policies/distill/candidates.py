"""Candidate features of the distilled allocator: one row per (free vehicle, open task), plus
one "no task" row per free vehicle.

Everything is read off the rolling-horizon `RoutingInstance` the solver baselines plan on
(`policies/planning/routing.py`, read through `epoch.Epoch`), so the student sees exactly
what its teacher sees: every vehicle, busy ones at their expected free time and place, the
open unassigned tasks, the legs at the planned airspeed, time windows on arrival, the energy budget above the
reserve and the way home. The features are relative (slack, arrival against the other vehicles',
energy against the budget) and scaled to about unit size, so one network serves every
fleet size: nothing here is sized by N.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mock_vehicle.physics.leg import J_PER_WH
from policies.distill.epoch import Epoch
from policies.distill.kernels import candidate_features, flat_candidates
from policies.interface import BoolArray, FloatArray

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
    """The flat list of `cands` (`FlatCandidates`), assembled compiled (`kernels.flat_candidates`)."""
    travel_col = 1 + TASK_FEATURES.index("travel")
    feats, rows, cols = flat_candidates(cands.features, cands.mask, travel_col, per_vehicle)
    return FlatCandidates(feats, rows, cols)


def candidates(epoch: Epoch) -> Candidates:
    """The candidate features of every free vehicle of the epoch (`kernels.candidate_features`
    computes them)."""
    free = tuple(np.flatnonzero(epoch.free).tolist())
    nt = len(epoch.tasks)
    feats = np.zeros((len(free), nt + 1, N_FEATURES))
    mask = np.zeros((len(free), nt + 1), dtype=np.bool_)
    candidate_features(
        np.array(free, dtype=np.int64),
        epoch.free,
        epoch.start_time_s,
        epoch.leg_s,
        epoch.leg_j,
        epoch.home_j,
        epoch.energy_budget_j,
        epoch.capacity_wh * J_PER_WH,
        epoch.soc,
        epoch.on_ground,
        epoch.window_open_s,
        epoch.window_close_s,
        epoch.service_s,
        epoch.task_leg_s,
        np.array([t.priority for t in epoch.tasks], dtype=np.float64),
        epoch.time_s,
        TIME_SCALE_S,
        CLIP,
        SLACK_TOLERANCE_S,
        len(TASK_FEATURES),
        feats,
        mask,
    )
    return Candidates(free, feats, mask)
