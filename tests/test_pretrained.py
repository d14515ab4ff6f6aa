"""The policies that ship in policies/pretrained: the AH-SMDP checkpoint loadable, current, and
at least as good as greedy where it was trained, at any fleet size; the default (the distilled
allocator with that checkpoint's micro level) at least level with greedy's allocation flown by
the same micro level."""

from __future__ import annotations

import json

import pytest

from mock_vehicle.scenarios import generate
from policies.ahsmdp.checkpoint import load_manifest
from policies.distill.policy import DistilledPolicy
from policies.greedy import GreedyPolicy
from policies.observation import OBS_SPEC_VERSION
from policies.registry import DEFAULT_POLICY, PRETRAINED_POLICY, load
from policies.sim.evaluate import evaluate
from policies.sim.event_sim import EventSimulator
from policies.sim.metrics import EpisodeMetrics

HELD_OUT = range(100, 105)


def _mean_completion(runs: list[EpisodeMetrics]) -> float:
    return sum(r.completion_rate for r in runs) / len(runs)


def test_the_shipped_checkpoint_loads_by_name_and_matches_the_observation_spec() -> None:
    manifest = load_manifest(PRETRAINED_POLICY)
    assert manifest.obs_spec_version == OBS_SPEC_VERSION
    assert manifest.scenario == "multi_constraint"
    assert manifest.command.startswith("uavsched train")
    assert load("pretrained").name.startswith("ahsmdp")


def test_the_shipped_policy_completes_at_least_what_greedy_does_and_loses_nothing() -> None:
    learned = evaluate(lambda: load(PRETRAINED_POLICY), "multi_constraint", 10, HELD_OUT)
    greedy = evaluate(GreedyPolicy, "multi_constraint", 10, HELD_OUT)
    assert _mean_completion(learned) >= _mean_completion(greedy)
    assert all(r.vehicles_lost == 0 for r in learned)
    # and the figures written next to the checkpoint are these
    recorded = json.loads((PRETRAINED_POLICY / "evaluation.json").read_text())
    row = next(r for r in recorded["results"] if r["n"] == 10 and r["who"] == "policy")
    assert row["completion_rate"]["mean"] == pytest.approx(_mean_completion(learned), abs=1e-9)


def test_the_default_policy_is_the_distilled_allocator_with_the_shipped_micro_level() -> None:
    policy = load(DEFAULT_POLICY)
    assert isinstance(policy, DistilledPolicy)
    assert policy.micro is not None


def test_the_default_policy_is_at_least_level_with_greedy_and_the_learned_micro_level() -> None:
    # Validation seeds (what training validated on); the test seeds 2000-2029 stay unseen.
    validation = range(1000, 1005)
    default = evaluate(lambda: load(DEFAULT_POLICY), "multi_constraint", 10, validation)
    greedy_micro = evaluate(lambda: load("greedy+micro:pretrained"), "multi_constraint", 10, validation)
    assert _mean_completion(default) >= _mean_completion(greedy_micro)
    assert all(r.vehicles_lost == 0 and r.invalid_actions == 0 for r in default)


@pytest.mark.parametrize("n", [3, 20, 50])
def test_the_shipped_policy_runs_at_any_fleet_size(n: int) -> None:
    metrics = EventSimulator(generate("multi_constraint", n, 100), load(PRETRAINED_POLICY), 100).run()
    assert metrics.vehicles_lost == 0
    assert metrics.completion_rate > 0.5
