"""The distilled allocator's fast path changes nothing the network sees, on recorded episodes
of every scenario, N = 3–50, with the policy's own commitments as hints:

- the lean epoch (`lean_epoch`) holds exactly the numbers of the solver's instance it stands
  for (`epoch_of(build_instance(...))`): every start, leg, energy, window and budget;
- the compiled candidate features (`kernels.candidate_features`, behind
  `features.candidates`) equal the numpy formulation they replaced, kept here frozen as
  the reference (`reference_candidates`)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pytest
from numpy.typing import NDArray

from mock_vehicle.physics.leg import J_PER_WH
from mock_vehicle.scenarios import generate
from policies.distill.candidates import (
    CLIP,
    CONTEXT_FEATURES,
    N_FEATURES,
    SLACK_TOLERANCE_S,
    TASK_FEATURES,
    TIME_SCALE_S,
    Candidates,
    candidates,
)
from policies.distill.epoch import Epoch, epoch_of, lean_epoch
from policies.distill.policy import DistilledPolicy, make_policy
from policies.interface import BoolArray, FleetSnapshot, FloatArray, MacroAction
from policies.planning.routing import build_instance
from policies.planning.starts import Commitment
from policies.sim import EventSimulator


class Recording:
    """The shipped distilled policy, recording each epoch with the commitments it held."""

    def __init__(self, policy: DistilledPolicy) -> None:
        self.policy = policy
        self.name = policy.name
        self.epochs: list[tuple[FleetSnapshot, dict[str, Commitment]]] = []

    def reset(self, seed: int) -> None:
        self.policy.reset(seed)

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        self.epochs.append((snapshot, dict(self.policy.commitments)))
        return self.policy.decide(snapshot)


def assert_same(a: Epoch, b: Epoch) -> None:
    for name in Epoch.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            assert x.shape == y.shape, name
            np.testing.assert_allclose(y, x, rtol=1e-12, atol=1e-9, err_msg=name)
        else:
            assert x == y, name


@pytest.mark.parametrize(
    ("scenario", "n", "seed"),
    [("multi_constraint", 10, 3), ("temporal", 20, 4), ("baseline", 10, 5), ("multi_constraint", 50, 6)],
)
def test_lean_epoch_equals_the_instance_blocks(scenario: str, n: int, seed: int) -> None:
    recording = Recording(make_policy({}))
    EventSimulator(generate(scenario, n, seed), recording, seed).run()
    busy_kinds: set[str] = set()
    for snap, hints in recording.epochs:
        cfg = recording.policy.routing_config
        assert_same(epoch_of(build_instance(snap, cfg, hints)), lean_epoch(snap, cfg, hints))
        fleet = snap.fleet
        busy_kinds.update(str(s) for s, free in zip(fleet.status, fleet.free, strict=True) if not free)
    # The episode exercised the branches of the start estimate: in service, flying to a task,
    # bound for, queued at and charging at a station.
    assert len(recording.epochs) > 10
    assert {"serving", "cruising"} <= busy_kinds
    if scenario != "baseline":
        assert {"queued", "charging"} & busy_kinds


# ---------------------------------------------------------------- the numpy reference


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


def reference_candidates(epoch: Epoch) -> Candidates:
    """The candidate features of every free vehicle of the epoch."""
    free = tuple(int(k) for k in np.flatnonzero(epoch.free))
    nv, nt = epoch.n_vehicles, len(epoch.tasks)
    nf = len(free)
    feats = np.zeros((nf, nt + 1, N_FEATURES))
    mask = np.zeros((nf, nt + 1), dtype=np.bool_)
    mask[:, nt] = True
    if not free:
        return Candidates(free, feats, mask)
    rows = np.array(free, dtype=np.int64)
    cap_j = epoch.capacity_wh[rows] * J_PER_WH
    budget = epoch.energy_budget_j[rows]
    ctx = np.zeros((nf, len(CONTEXT_FEATURES)))
    ctx[:, 0] = epoch.soc[rows]
    ctx[:, 1] = budget / cap_j
    ctx[:, 3], ctx[:, 4] = (nf - 1) / max(nv, 1), nt / max(nv, 1)
    ctx[:, 6] = epoch.on_ground[rows]
    ctx[:, 5], ctx[:, 7] = CLIP, -CLIP
    if nt:
        _task_features(epoch, rows, budget, cap_j, feats, mask, ctx)
    feats[:, :, 1 + len(TASK_FEATURES) :] = ctx[:, None, :]
    feats[:, nt, 0] = 1.0
    return Candidates(free, feats, mask)


def _task_features(
    epoch: Epoch,
    rows: NDArray[np.int64],
    budget: FloatArray,
    cap_j: FloatArray,
    feats: FloatArray,
    mask: BoolArray,
    ctx: FloatArray,
) -> None:
    """Fill the (free vehicle, task) features, the offer mask and the task-derived context."""
    nv, nt = epoch.n_vehicles, len(epoch.tasks)
    t0 = epoch.start_time_s
    leg = epoch.leg_s
    arrive = t0[:, None] + leg  # (vehicles, tasks)
    w_open, w_close = epoch.window_open_s, epoch.window_close_s
    begin = np.maximum(arrive, w_open[None, :])
    slack = w_close[None, :] - begin
    need = epoch.leg_j + epoch.home_j[None, :]
    ok = (slack >= -SLACK_TOLERANCE_S) & (need <= epoch.energy_budget_j[:, None]) & np.isfinite(arrive)
    arrive_ok = np.where(ok, arrive, np.inf)
    leg_ok = np.where(ok, leg, np.inf)
    # Follow-ups: tasks j' still reachable after j, from j's earliest service end.
    end_j = np.min(np.where(ok, begin, np.inf), axis=0) + epoch.service_s
    leg_tt = epoch.task_leg_s
    reach = end_j[:, None] + leg_tt <= w_close[None, :]
    np.fill_diagonal(reach, False)
    follow = reach.sum(axis=1).astype(np.float64)
    nearest = (leg_tt + np.diag(np.full(nt, np.inf))).min(axis=1) if nt > 1 else np.full(nt, np.inf)
    is_free = epoch.free
    everyone = np.ones(nv, dtype=np.bool_)
    far = CLIP * TIME_SCALE_S

    best_other = _best_excluding_self(arrive_ok, rows, everyone)
    best_free = _best_excluding_self(arrive_ok, rows, is_free)
    best_leg = _best_excluding_self(leg_ok, rows, everyone)
    best_leg_free = _best_excluding_self(leg_ok, rows, is_free)
    mine_arrive, mine_leg = arrive[rows], leg[rows]
    # Vehicles that arrive first and can serve it (strict: a vehicle never counts itself).
    earlier = (arrive_ok[None, :, :] < mine_arrive[:, None, :]).sum(axis=1).astype(np.float64)
    task = feats[:, :nt, 1 : 1 + len(TASK_FEATURES)]  # a view: filled in place
    task[:, :, 0] = _scaled(slack[rows])
    task[:, :, 1] = _scaled(mine_leg)
    task[:, :, 2] = _scaled(np.maximum(0.0, w_open[None, :] - mine_arrive))
    task[:, :, 3] = np.clip(need[rows] / np.maximum(budget, 1.0)[:, None], 0.0, CLIP)
    task[:, :, 4] = np.clip((budget[:, None] - need[rows]) / cap_j[:, None], -1.0, 1.0)
    task[:, :, 5] = _scaled(np.where(np.isfinite(best_other), best_other - mine_arrive, far))
    task[:, :, 6] = _scaled(np.where(np.isfinite(best_free), best_free - mine_arrive, far))
    task[:, :, 7] = _scaled(np.where(np.isfinite(best_leg), best_leg - mine_leg, far))
    task[:, :, 8] = _scaled(np.where(np.isfinite(best_leg_free), best_leg_free - mine_leg, far))
    task[:, :, 9] = np.minimum(earlier, CLIP)
    task[:, :, 10] = ~np.isfinite(best_other)
    task[:, :, 11] = _scaled(w_close - epoch.time_s)
    task[:, :, 12] = _scaled(epoch.service_s)
    task[:, :, 13] = np.array([t.priority for t in epoch.tasks], dtype=np.float64) / 3.0
    task[:, :, 14] = np.minimum(follow, 10.0) / 10.0
    task[:, :, 15] = _scaled(nearest)
    mine = ok[rows]
    mask[:, :nt] = mine
    ctx[:, 2] = np.minimum(mine.sum(axis=1), 10.0) / 10.0
    has = mine.any(axis=1)
    lead_arrive = task[:, :, TASK_FEATURES.index("lead_over_others")]
    ctx[has, 5] = np.where(mine, task[:, :, 0], np.inf).min(axis=1)[has]
    ctx[has, 7] = np.where(mine, lead_arrive, -np.inf).max(axis=1)[has]


@pytest.mark.parametrize(
    ("scenario", "n", "seed"),
    [("multi_constraint", 10, 7), ("temporal", 20, 8), ("baseline", 3, 9), ("multi_constraint", 50, 10)],
)
def test_compiled_features_equal_the_numpy_reference(scenario: str, n: int, seed: int) -> None:
    recording = Recording(make_policy({}))
    EventSimulator(generate(scenario, n, seed), recording, seed).run()
    compared = 0
    for snap, hints in recording.epochs:
        epoch = lean_epoch(snap, recording.policy.routing_config, hints)
        got, want = candidates(epoch), reference_candidates(epoch)
        assert got.starts == want.starts
        np.testing.assert_array_equal(got.mask, want.mask)
        np.testing.assert_allclose(got.features, want.features, rtol=1e-12, atol=1e-12)
        compared += got.features.size
    assert compared > 1000
