"""The shortcuts of the distilled policy's decision path give exactly what they stand for,
on recorded episodes of the shipped policy (its own epochs, its own commitments):

- `lean_epoch` with a `TaskLegs` cache carried from epoch to epoch equals `lean_epoch`
  without one, bit for bit (the legs between tasks and the ways home come from the cache);
- the cache recomputes a task whose data changed under the same id;
- `holds_at_station` says True only where `idle_action` holds, and on the common case;
- the compiled flat candidate list and one-task-each rule equal the numpy and Python
  code they replaced (kept here frozen), ties and NaNs included."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace

import numpy as np
import pytest

from mock_vehicle.scenarios import generate
from policies.distill.candidates import N_FEATURES, TASK_FEATURES, Candidates, FlatCandidates, flatten
from policies.distill.epoch import Epoch, TaskLegs, lean_epoch
from policies.distill.kernels import one_each
from policies.distill.policy import DistilledPolicy
from policies.interface import FleetSnapshot, Hold, MacroAction
from policies.planning.idle import holds_at_station, idle_action
from policies.planning.starts import Commitment
from policies.registry import load
from policies.sim import EventSimulator


class Recording:
    """The shipped policy, recording each epoch with the commitments it held."""

    def __init__(self, policy: DistilledPolicy) -> None:
        self.policy = policy
        self.name = policy.name
        self.epochs: list[tuple[FleetSnapshot, dict[str, Commitment]]] = []

    def reset(self, seed: int) -> None:
        self.policy.reset(seed)

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        self.epochs.append((snapshot, dict(self.policy.commitments)))
        return self.policy.decide(snapshot)


def record(scenario: str, n: int, seed: int) -> Recording:
    policy = load("distilled:micro=pretrained")
    if not isinstance(policy, DistilledPolicy):
        raise TypeError(type(policy).__name__)
    recording = Recording(policy)
    EventSimulator(generate(scenario, n, seed), recording, seed).run()
    return recording


def assert_identical(a: Epoch, b: Epoch) -> None:
    for name in Epoch.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype, name
            assert x.shape == y.shape, name
            assert np.array_equal(x, y, equal_nan=True), name
        else:
            assert x == y, name


@pytest.mark.parametrize(("scenario", "n", "seed"), [("multi_constraint", 50, 6), ("temporal", 20, 4)])
def test_the_task_leg_cache_changes_no_number(scenario: str, n: int, seed: int) -> None:
    recording = record(scenario, n, seed)
    cfg = recording.policy.routing_config
    cache = TaskLegs()
    for snap, hints in recording.epochs:
        assert_identical(lean_epoch(snap, cfg, hints), lean_epoch(snap, cfg, hints, cache))
    assert len(recording.epochs) > 50


def test_the_task_leg_cache_recomputes_a_task_that_moved() -> None:
    recording = record("multi_constraint", 10, 3)
    cfg = recording.policy.routing_config
    snap, hints = next((s, h) for s, h in recording.epochs if sum(t.assigned_to is None for t in s.tasks) > 2)
    cache = TaskLegs()
    before = lean_epoch(snap, cfg, hints, cache)  # the cache now holds these tasks
    first = next(t for t in snap.tasks if t.assigned_to is None)
    moved = tuple(replace(t, east_m=t.east_m + 500.0) if t is first else t for t in snap.tasks)
    other = replace(snap, tasks=moved)
    after = lean_epoch(other, cfg, hints, cache)
    assert_identical(lean_epoch(other, cfg, hints), after)
    assert not np.array_equal(before.task_leg_s, after.task_leg_s)  # the moved task's legs did change


def test_holds_at_station_only_where_idle_action_holds() -> None:
    recording = record("multi_constraint", 20, 2)
    config = recording.policy.idle_config
    said = 0
    for snap, _ in recording.epochs:
        station_ids = {st.id for st in snap.stations}
        for i in np.flatnonzero(snap.fleet.free):
            for limited in (False, True):
                if holds_at_station(snap.fleet, int(i), limited, station_ids, config):
                    said += 1
                    assert idle_action(snap, snap.fleet.view(int(i)), limited, {}, config) == Hold()
    assert said > 100  # the common case is the one it answers


def reference_flatten(cands: Candidates, per_vehicle: int) -> FlatCandidates:
    """`candidates.flatten` as it was in numpy (before `kernels.flat_candidates`), frozen here."""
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
    return FlatCandidates(cands.features[r_arr, np.where(c_arr >= 0, c_arr, nt)], r_arr, c_arr)


def reference_one_each(legs_s: np.ndarray) -> np.ndarray:
    """`policy._one_each` as it was in Python (before `kernels.one_each`), frozen here."""
    kept = np.full(legs_s.shape[1], np.inf)
    flat = np.flatnonzero(np.isfinite(legs_s))
    used = np.zeros(legs_s.shape[0], dtype=bool)
    for e in flat[np.argsort(legs_s.flat[flat], kind="stable")]:
        b, j = divmod(int(e), legs_s.shape[1])
        if not used[b] and not np.isfinite(kept[j]):
            used[b], kept[j] = True, legs_s[b, j]
    return kept


def test_the_compiled_flat_list_and_one_task_each_equal_what_they_replaced() -> None:
    rng = np.random.default_rng(0)
    for trial in range(200):
        nf, nt = int(rng.integers(1, 12)), int(rng.integers(0, 30))
        # Coarse values: many ties, which the stable order must break by column.
        feats = np.round(rng.random((nf, nt + 1, N_FEATURES)) * 4.0) / 4.0
        if trial % 7 == 0 and nt:
            feats[0, : nt // 2, 2] = np.nan  # NaNs sort last
        mask = rng.random((nf, nt + 1)) < 0.7
        mask[:, nt] = True
        cands = Candidates(tuple(range(nf)), feats, mask)
        for per_vehicle in (0, 3, 8):
            want, got = reference_flatten(cands, per_vehicle), flatten(cands, per_vehicle)
            assert np.array_equal(want.rows, got.rows)
            assert np.array_equal(want.cols, got.cols)
            assert np.array_equal(want.features, got.features, equal_nan=True)
        legs = np.round(rng.random((int(rng.integers(0, 9)), nt)) * 5.0)
        legs[rng.random(legs.shape) < 0.3] = np.inf
        kept = np.full(nt, np.inf)
        one_each(legs, kept)
        assert np.array_equal(reference_one_each(legs), kept)
