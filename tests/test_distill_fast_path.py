"""The shortcuts of the distilled policy's decision path give exactly what they stand for,
on recorded episodes of the shipped policy (its own epochs, its own commitments):

- `lean_epoch` with a `TaskLegs` cache carried from epoch to epoch equals `lean_epoch`
  without one, bit for bit (the legs between tasks and the ways home come from the cache);
- the cache recomputes a task whose data changed under the same id;
- `holds_at_station` says True only where `idle_action` holds, and on the common case."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace

import numpy as np
import pytest

from mock_vehicle.scenarios import generate
from policies.distill.epoch import Epoch, TaskLegs, lean_epoch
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
