"""`uavsched train` and `uavsched evaluate` through the command line: a short run, its files,
evaluation of the checkpoint on held-out seeds as JSON, and usage errors (exit 2, with a reason)."""

from __future__ import annotations

import csv
import json
import shutil
from collections.abc import Sequence
from pathlib import Path

import pytest
from typer.testing import CliRunner, Result

from policies.ahsmdp.checkpoint import load_manifest
from scheduler.cli import app

runner = CliRunner()


def _invoke(args: Sequence[str]) -> Result:
    return runner.invoke(app, list(args))


def _usage_error(args: Sequence[str], reason: str) -> Result:
    result = _invoke(args)
    assert result.exit_code == 2, (result.output, result.exception)
    assert reason in result.stderr, result.output
    return result


@pytest.fixture(scope="module")
def trained_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "ckpt"
    result = _invoke(["train", "--out", str(out), "--episodes", "3", "--scenario", "baseline", "--n", "3"])
    assert result.exit_code == 0, (result.output, result.exception)
    assert "trained 3 episodes" in result.stdout
    return out


def test_train_writes_manifest_weights_and_metrics(trained_dir: Path) -> None:
    for name in ("manifest.json", "model.safetensors", "metrics.csv"):
        assert (trained_dir / name).is_file(), name
    manifest = load_manifest(trained_dir)
    assert manifest.episodes_trained == 3
    assert manifest.scenario == "baseline"
    assert manifest.n_vehicles == 3
    assert manifest.config.env.alignment == "async"
    assert manifest.command.startswith("uavsched ")
    with (trained_dir / "metrics.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["episode"] for r in rows] == ["0", "1", "2"]
    assert all(0.0 <= float(r["completion_rate"]) <= 1.0 for r in rows)


def test_train_again_with_the_same_options_resumes(trained_dir: Path, tmp_path: Path) -> None:
    # A copy, so the module's checkpoint stays as trained.
    out = tmp_path / "again"
    shutil.copytree(trained_dir, out)
    result = _invoke(["train", "--out", str(out), "--episodes", "3", "--scenario", "baseline", "--n", "3"])
    assert result.exit_code == 0, (result.output, result.exception)
    assert "resuming" in result.stdout
    # Already at --episodes: it says it trained none (not "trained 3 episodes").
    assert "trained no episodes" in result.stdout
    assert "trained 3 episodes" not in result.stdout
    assert load_manifest(out).episodes_trained == 3
    # Other options on the same directory: refused with the reason, exit 2.
    _usage_error(
        ["train", "--out", str(out), "--episodes", "3", "--scenario", "baseline", "--n", "3", "--seed", "7"],
        "another configuration",
    )


def test_evaluate_prints_json_last(trained_dir: Path) -> None:
    result = _invoke(
        [
            "evaluate",
            "--policy",
            str(trained_dir),
            "--scenario",
            "baseline",
            "--n",
            "3",
            "--seeds",
            "100-101",
            "--json",
        ]
    )
    assert result.exit_code == 0, (result.output, result.exception)
    last = result.stdout.strip().splitlines()[-1]
    payload = json.loads(last)
    assert isinstance(payload, dict)
    assert payload["seeds"] == [100, 101]
    assert payload["scenario"] == "baseline"
    assert payload["n"] == 3
    assert payload["policy"].startswith("ahsmdp")
    cr = payload["completion_rate"]
    assert set(cr) >= {"mean", "std"}
    assert 0.0 <= cr["mean"] <= 1.0
    assert cr["std"] >= 0.0
    per_seed = [r["completion_rate"] for r in payload["per_seed"]]
    assert len(per_seed) == 2
    assert cr["mean"] == pytest.approx(sum(per_seed) / 2)


def test_evaluate_greedy_table() -> None:
    result = _invoke(
        ["evaluate", "--policy", "greedy", "--scenario", "baseline", "--n", "2", "--seeds", "100"]
    )
    assert result.exit_code == 0, (result.output, result.exception)
    assert "completion_rate" in result.stdout


def test_evaluate_unknown_scenario() -> None:
    _usage_error(["evaluate", "--policy", "greedy", "--scenario", "nowhere", "--n", "3"], "unknown scenario")


def test_evaluate_backwards_seeds() -> None:
    _usage_error(
        ["evaluate", "--policy", "greedy", "--scenario", "baseline", "--n", "3", "--seeds", "5-1"],
        "runs backwards",
    )


def test_evaluate_unknown_policy() -> None:
    _usage_error(
        ["evaluate", "--policy", "no-such-policy", "--scenario", "baseline", "--n", "3"], "unknown policy"
    )


def test_evaluate_bad_fleet_size() -> None:
    _usage_error(["evaluate", "--policy", "greedy", "--scenario", "baseline", "--n", "0"], "fleet size")


def test_train_unknown_algo(tmp_path: Path) -> None:
    out = tmp_path / "never"
    _usage_error(["train", "--out", str(out), "--episodes", "1", "--algo", "other"], "unknown algorithm")
    assert not out.exists()


def test_train_unknown_scenario(tmp_path: Path) -> None:
    out = tmp_path / "never"
    _usage_error(
        ["train", "--out", str(out), "--episodes", "1", "--scenario", "nowhere", "--n", "3"],
        "unknown scenario",
    )
    assert not out.exists()


def test_train_bad_episodes(tmp_path: Path) -> None:
    _usage_error(["train", "--out", str(tmp_path / "never"), "--episodes", "0"], "--episodes")


@pytest.mark.parametrize(
    ("algo", "alignment", "policy_type"),
    [("mappo", "fixed", "PpoPolicy"), ("ippo", "fixed", "PpoPolicy"), ("smdp", "async", "FlatSmdpPolicy")],
)
def test_train_each_learned_baseline_writes_a_loadable_checkpoint(
    algo: str, alignment: str, policy_type: str, tmp_path: Path
) -> None:
    from policies.registry import load

    out = tmp_path / algo
    args = [
        "train",
        "--algo",
        algo,
        "--out",
        str(out),
        "--episodes",
        "4",
        "--scenario",
        "baseline",
        "--n",
        "3",
    ]
    result = _invoke(args)
    assert result.exit_code == 0, (result.output, result.exception)
    assert "trained 4 episodes" in result.stdout
    manifest = load_manifest(out)
    assert manifest.algorithm == algo
    assert manifest.config.algo == algo
    assert manifest.config.env.alignment == alignment
    assert manifest.config.env.micro is False
    assert manifest.episodes_trained == 4
    assert manifest.command.startswith("uavsched ")
    with (out / "metrics.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["episode"] for r in rows] == ["0", "1", "2", "3"]
    assert any(float(r["macro_loss"]) != 0.0 for r in rows)  # it learned something
    policy = load(out)
    assert type(policy).__name__ == policy_type
    assert policy.name.startswith(algo + ":")


@pytest.mark.parametrize(
    ("algo", "option", "reason"),
    [
        ("mappo", ["--no-hierarchy"], "--no-hierarchy does not apply to --algo mappo"),
        ("ippo", ["--no-micro"], "no micro level"),
        ("smdp", ["--demo-episodes", "5"], "--demo-episodes does not apply"),
        ("mappo", ["--updates-per-episode", "3"], "--updates-per-episode"),
    ],
)
def test_train_refuses_options_the_algorithm_has_no_use_for(
    algo: str, option: list[str], reason: str, tmp_path: Path
) -> None:
    out = tmp_path / "never"
    _usage_error(["train", "--algo", algo, "--out", str(out), "--episodes", "1", *option], reason)
    assert not out.exists()
