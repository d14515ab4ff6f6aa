"""Every registered policy that loads plays every built-in scenario at N = 3, 10 and 50
without an invalid action and without sending two vehicles to one task.

Parametrized over the registry (the names whose module or checkpoint exists; a name
not built yet is covered by test_registry's "says what is missing"). Episodes are
truncated to the tasks released in the first few minutes, and the solver baselines
get short budgets, so the whole matrix stays quick; N = 50 is marked slow.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import pytest

from mock_vehicle.scenarios import Scenario, builtin_scenario_names, generate
from policies import registry
from policies.interface import FleetSnapshot, MacroAction, Policy, Serve
from policies.sim import EventSimulator

# Short budgets: the test checks what the policies send, not how well they plan.
FAST_OPTIONS = {
    "ortools": "ortools:limit=0.03",
    "pyvrp": "pyvrp:iters=5",
    "oracle": "oracle:limit=1,replan_limit=0.05",
    "ga": "ga:population=10,generations=3",
    "ga-replan": "ga-replan:population=10,generations=3,replan_generations=2",
    "greedy+micro": "greedy+micro:pretrained",
}
# The tasks released by then are played (fewer at N = 50, where each solve is larger).
RELEASED_BY_S = {3: 240.0, 10: 240.0, 50: 120.0}
NAMES = [name for name in registry.REGISTRY if registry.is_available(name)]


class Checked:
    """A policy under test: every answer is checked against the snapshot it answers."""

    def __init__(self, inner: Policy) -> None:
        self.inner = inner
        self.name = inner.name
        self.decisions = 0
        # What the simulator looks for on a policy: the micro level and the clairvoyant hook.
        for attr in ("micro", "plan_episode"):
            if hasattr(inner, attr):
                setattr(self, attr, getattr(inner, attr))

    def reset(self, seed: int) -> None:
        self.inner.reset(seed)

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        actions = self.inner.decide(snapshot)
        free = {snapshot.fleet.ids[i] for i, f in enumerate(snapshot.fleet.free) if f}
        assert set(actions) <= free, f"actions for busy vehicles: {set(actions) - free}"
        served = [a.task_id for a in actions.values() if isinstance(a, Serve)]
        assert len(served) == len(set(served)), f"one task to two vehicles: {served}"
        for vid, action in actions.items():
            if isinstance(action, Serve):
                owner = snapshot.task(action.task_id).assigned_to
                assert owner in (None, vid), f"{vid} sent to {action.task_id}, which {owner} holds"
        self.decisions += 1
        return actions


def truncated(scenario: Scenario, n: int) -> Scenario:
    tasks = [t for t in scenario.tasks if t.release_s <= RELEASED_BY_S[n]]
    return scenario.model_copy(update={"tasks": tasks})


def _cases() -> list[Any]:
    cases = []
    for name in NAMES:
        for scenario in builtin_scenario_names():
            for n in (3, 10, 50):
                marks = [pytest.mark.slow] if n == 50 or name in ("oracle", "ga", "ga-replan") else []
                cases.append(pytest.param(name, scenario, n, marks=marks, id=f"{name}-{scenario}-{n}"))
    return cases


@pytest.mark.parametrize(("name", "scenario", "n"), _cases())
def test_plays_without_invalid_actions(name: str, scenario: str, n: int) -> None:
    seed = 905  # a validation seed
    policy = Checked(registry.load(FAST_OPTIONS.get(name, name)))
    world = truncated(generate(scenario, n, seed), n)
    metrics = EventSimulator(world, policy, seed).run()
    assert policy.decisions > 0
    assert metrics.invalid_actions == 0
