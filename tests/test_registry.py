"""The policy registry: spec parsing, one test per registered name, lazy imports, clear errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mock_vehicle.scenarios import generate
from policies import registry
from policies.baselines.greedy_variants import GreedyFastPolicy, GreedyMicroPolicy
from policies.greedy import GreedyPolicy
from policies.interface import Charge, Policy, Serve, SpeedLevel
from policies.registry import (
    PRETRAINED_POLICY,
    REGISTRY,
    PolicyOptionError,
    PolicyUnavailableError,
    UnknownPolicyError,
    load,
    parse_spec,
)
from policies.sim import EventSimulator
from scheduler.cli import app

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()
EXPECTED = {
    "greedy",
    "greedy-fast",
    "greedy+micro",
    "ortools",
    "pyvrp",
    "oracle",
    "ga",
    "ga-replan",
    "mappo",
    "ippo",
    "smdp",
    "distilled",
    "pretrained",
}


def test_the_registry_lists_every_baseline_with_a_one_line_help() -> None:
    assert set(REGISTRY) == EXPECTED
    for name, help_text in registry.describe():
        assert help_text.strip()
        assert "\n" not in help_text, name
        assert len(help_text) <= 100, name


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_each_name_loads_or_says_what_is_missing(name: str) -> None:
    if not registry.is_available(name):
        with pytest.raises(PolicyUnavailableError, match=name) as info:
            load(name)
        assert info.value.reason  # says which module or checkpoint is missing
        return
    if name in ("oracle", "ga", "ga-replan", "ortools", "pyvrp"):
        # Solver baselines are played in tests/test_baselines_all.py; here: the name builds one.
        assert isinstance(load(name), Policy)
        return
    policy = load(name)
    assert isinstance(policy, Policy)
    metrics = EventSimulator(generate("baseline", 3, 7), policy, 7).run()
    assert metrics.invalid_actions == 0
    assert metrics.tasks_completed > 0


def test_spec_forms() -> None:
    assert parse_spec("greedy").name == "greedy"
    spec = parse_spec("greedy:reserve_soc=0.1, time_margin=1.2")
    assert spec.name == "greedy"
    assert dict(spec.options) == {"reserve_soc": "0.1", "time_margin": "1.2"}
    # greedy+micro takes its checkpoint as a bare argument, whole (commas and '=' included).
    assert dict(parse_spec("greedy+micro:pretrained").options) == {"checkpoint": "pretrained"}
    assert dict(parse_spec("greedy+micro:runs/a,b=c").options) == {"checkpoint": "runs/a,b=c"}
    assert dict(parse_spec("greedy+micro:checkpoint=runs/x").options) == {"checkpoint": "runs/x"}
    # A checkpoint path is a checkpoint, whatever its name.
    assert parse_spec(PRETRAINED_POLICY).path == PRETRAINED_POLICY
    assert parse_spec(PRETRAINED_POLICY / "manifest.json").path is not None


def test_options_reach_the_policy() -> None:
    policy = load("greedy:reserve_soc=0.2,charge_target_soc=0.9")
    assert isinstance(policy, GreedyPolicy)
    assert policy.config.reserve_soc == pytest.approx(0.2)
    assert policy.config.charge_target_soc == pytest.approx(0.9)


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("greedy:no_such=1", "unknown option"),
        ("greedy:reserve_soc=abc", "reserve_soc='abc' is not a number"),
        ("greedy:reserve_soc", "not key=value"),
        ("greedy:reserve_soc=0.1,reserve_soc=0.2", "given twice"),
        ("pretrained:x=1", "takes no options"),
        ("greedy+micro:/no/such/dir", "no manifest.json"),
    ],
)
def test_bad_options_are_named(spec: str, message: str) -> None:
    with pytest.raises(PolicyOptionError, match=message):
        load(spec)


def test_an_unknown_name_lists_the_registry(tmp_path: Path) -> None:
    with pytest.raises(UnknownPolicyError) as info:
        load("nonesuch")
    assert "greedy-fast" in str(info.value)
    assert "pyvrp" in str(info.value)
    with pytest.raises(UnknownPolicyError):
        load(tmp_path / "no-checkpoint-here")


def test_a_missing_module_is_unavailable_not_unknown(monkeypatch: pytest.MonkeyPatch) -> None:
    entry = registry.PolicyEntry("future", "a policy nobody wrote yet", "policies.baselines.not_written")
    monkeypatch.setitem(REGISTRY, "future", entry)
    assert not registry.is_available("future")
    with pytest.raises(PolicyUnavailableError, match="not built yet"):
        load("future")


def test_loading_the_heuristics_imports_no_solver_or_torch() -> None:
    code = (
        "import sys; from policies import load; load('greedy'); load('greedy-fast'); "
        "print([m for m in ('torch', 'ortools', 'pyvrp', 'deap') if m in sys.modules])"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True, timeout=60
    )
    assert done.stdout.strip() == "[]"


def test_greedy_fast_flies_fast_to_tasks_and_eco_to_stations() -> None:
    policy = load("greedy-fast")
    assert isinstance(policy, GreedyFastPolicy)
    seen: list[object] = []

    class Spy:
        name = "spy"

        def reset(self, seed: int) -> None:
            policy.reset(seed)

        def decide(self, snapshot):  # type: ignore[no-untyped-def]
            actions = policy.decide(snapshot)
            seen.extend(actions.values())
            return actions

    EventSimulator(generate("multi_constraint", 10, 3), Spy(), 3).run()
    serves = [a for a in seen if isinstance(a, Serve)]
    charges = [a for a in seen if isinstance(a, Charge)]
    assert serves
    assert charges
    assert all(a.speed is SpeedLevel.FAST for a in serves)
    assert all(a.speed is SpeedLevel.ECO for a in charges)


def test_greedy_micro_is_greedys_allocation_with_the_checkpoints_micro_hook() -> None:
    policy = load("greedy+micro:pretrained")
    assert isinstance(policy, GreedyMicroPolicy)
    shipped = load("pretrained")
    assert policy.micro is not None
    # The same micro network as the checkpoint's (the world flies legs with `policy.micro`).
    assert type(policy.micro) is type(getattr(shipped, "micro", None))
    greedy = GreedyPolicy()
    hook = policy.micro

    class Compare:
        name = "compare"
        micro = hook
        checked = 0

        def reset(self, seed: int) -> None:
            policy.reset(seed)

        def decide(self, snapshot):  # type: ignore[no-untyped-def]
            ours, plain = policy.decide(snapshot), greedy.decide(snapshot)
            assert {k: getattr(a, "task_id", a) for k, a in ours.items()} == {
                k: getattr(a, "task_id", a) for k, a in plain.items()
            }
            Compare.checked += 1
            return ours

    metrics = EventSimulator(generate("multi_constraint", 5, 11), Compare(), 11).run()
    assert Compare.checked > 0
    assert metrics.invalid_actions == 0


@pytest.mark.parametrize("command", ["simulate", "evaluate"])
def test_cli_commands_use_the_registry(command: str) -> None:
    args = [command, "--policy", "greedy-fast", "--scenario", "baseline", "--n", "3", "--json"]
    args += ["--seed", "5"] if command == "simulate" else ["--seeds", "5"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout.strip().splitlines()[-1])
    assert payload["policy"] == "greedy-fast"
    bad = runner.invoke(app, [command, "--policy", "greedy:bogus=1", "--scenario", "baseline", "--n", "3"])
    assert bad.exit_code == 2
    assert "bogus" in bad.stderr
