"""The distilled allocator that ships in policies/pretrained/distilled: loads by name, was
trained the documented way, beats greedy's allocation with the learned micro level on
validation seeds, runs at every fleet size; and the training script's smoke run works."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from mock_vehicle.scenarios import generate
from policies.distill.policy import DEFAULT_CHECKPOINT, DistilledPolicy
from policies.registry import load
from policies.sim.evaluate import evaluate
from policies.sim.event_sim import EventSimulator
from policies.sim.metrics import EpisodeMetrics

ROOT = Path(__file__).resolve().parents[1]
VALIDATION = range(1000, 1005)  # what training validated on; the test seeds stay unseen


def test_the_shipped_checkpoint_loads_by_name_with_its_tuned_margin() -> None:
    manifest = json.loads((DEFAULT_CHECKPOINT / "manifest.json").read_text())
    assert manifest["kind"] == "distilled-allocator"
    assert manifest["config"]["teacher"] == "ortools"
    assert manifest["stop_margin"] in manifest["config"]["stop_margins"]
    policy = load("distilled")
    assert isinstance(policy, DistilledPolicy)
    assert policy.stop_margin == manifest["stop_margin"]


@pytest.mark.slow
def test_it_completes_more_than_greedy_with_the_learned_micro_level() -> None:
    distilled = evaluate(lambda: load("distilled"), "multi_constraint", 10, VALIDATION)
    greedy_micro = evaluate(lambda: load("greedy+micro:pretrained"), "multi_constraint", 10, VALIDATION)

    def mean(runs: list[EpisodeMetrics]) -> float:
        return sum(r.completion_rate for r in runs) / len(runs)

    assert mean(distilled) >= mean(greedy_micro) + 0.03
    assert all(r.vehicles_lost == 0 and r.invalid_actions == 0 for r in distilled)


@pytest.mark.parametrize(("scenario", "n"), [("baseline", 3), ("temporal", 20), ("multi_constraint", 50)])
def test_it_runs_at_any_fleet_size(scenario: str, n: int) -> None:
    metrics = EventSimulator(generate(scenario, n, 1000), load("distilled"), 1000).run()
    assert metrics.vehicles_lost == 0
    assert metrics.invalid_actions == 0
    assert metrics.completion_rate > 0.8


@pytest.mark.slow
def test_the_training_script_smoke_run_writes_a_loadable_checkpoint(tmp_path: Path) -> None:
    cmd = [
        sys.executable,
        "-m",
        "experiments.train_distilled",
        "--seeds",
        "4",
        "--out",
        str(tmp_path),
        "--quick",
        "--scenarios",
        "baseline",
        "evrptw_like",
        "--val-scenarios",
        "temporal",
        "evrptw_like",
    ]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    manifest = json.loads((tmp_path / "seed-4" / "manifest.json").read_text())
    assert manifest["config"]["seed"] == 4
    assert manifest["config"]["scenarios"] == ["baseline", "evrptw_like"]
    assert len(manifest["history"]) == 1
    assert "evrptw_like.completion" in manifest["history"][0]["validation"]
    policy = load(f"distilled:checkpoint={tmp_path / 'seed-4'}")
    metrics = EventSimulator(generate("baseline", 3, 7), policy, 7).run()
    assert metrics.invalid_actions == 0


def test_micro_option_flies_the_legs_with_the_ahsmdp_micro_level() -> None:
    from policies.micro import CountingMicro

    policy = load("distilled:micro=pretrained")
    assert isinstance(policy, DistilledPolicy)
    assert policy.micro is not None
    counting = CountingMicro(policy.micro)
    policy.micro = counting  # the simulator reads `policy.micro` and asks it at each checkpoint
    metrics = EventSimulator(generate("multi_constraint", 10, 1000), policy, 1000).run()
    assert metrics.vehicles_lost == 0
    assert metrics.invalid_actions == 0
    assert sum(counting.counts.values()) > 20  # asked along the legs, not only at their start


def test_micro_option_names_a_checkpoint_without_one(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="micro='.*nowhere'.*no manifest.json"):
        load(f"distilled:micro={tmp_path / 'nowhere'}")
