"""The `uavsched` command line: scenario listing and export, one simulated episode, usage errors."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest
import yaml
from typer.testing import CliRunner, Result

from mock_vehicle.scenarios import (
    MAX_FLEET_SIZE,
    MIN_FLEET_SIZE,
    generate,
    sample_instance_path,
    save_scenario,
    scenario_from_text,
)
from policies.registry import load
from policies.sim import EventSimulator
from policies.sim.metrics import TIMING_FIELDS
from scheduler.cli import app

BUILTINS = ("baseline", "multi_constraint", "temporal")
METRIC_KEYS = {
    "makespan_s",
    "completion_rate",
    "energy_wh",
    "failure_rate",
    "vehicles_lost",
    "tasks_total",
    "tasks_completed",
    "decisions",
    "wall_s",
}

# typer 0.29's CliRunner (vendored click) always keeps stderr apart: `.stdout` and `.stderr` hold each stream,
# `.output` both interleaved as a terminal would show them.
runner = CliRunner()


def _invoke(args: Sequence[str]) -> Result:
    return runner.invoke(app, list(args))


def _ok(args: Sequence[str]) -> Result:
    result = _invoke(args)
    assert result.exit_code == 0, (result.output, result.exception)
    return result


def _metrics(args: Sequence[str]) -> dict[str, Any]:
    """Run `simulate … --json` and return the JSON object on the last line of its output."""
    result = _ok([*args, "--json"])
    last = result.output.strip().splitlines()[-1]
    payload = json.loads(last)
    assert isinstance(payload, dict)
    assert result.stdout.strip().splitlines()[-1] == last
    return payload


def _without_wall(metrics: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in metrics.items() if k not in TIMING_FIELDS}


def _usage_error(args: Sequence[str]) -> str:
    """Run a command that must fail with status 2 and return its message (stderr)."""
    result = _invoke(args)
    assert result.exit_code == 2, (result.output, result.exception)
    assert result.stdout == ""
    message = result.stderr
    assert message.startswith("error: ")
    return message


# --- scenario list / show --------------------------------------------------------------------------------


def test_scenario_list_names_the_builtins() -> None:
    result = _ok(["scenario", "list"])
    names = [line.split(":", 1)[0] for line in result.stdout.splitlines()]
    assert names == [*sorted(BUILTINS), "evrptw_like"]
    assert result.stderr == ""


def test_scenario_show_prints_yaml_that_parses_back() -> None:
    result = _ok(["scenario", "show", "multi_constraint", "--n", "10", "--seed", "3"])
    assert not result.stdout.lstrip().startswith("{")
    assert scenario_from_text(result.stdout) == generate("multi_constraint", 10, 3)


def test_scenario_show_json_parses_back() -> None:
    result = _ok(["scenario", "show", "multi_constraint", "--n", "10", "--seed", "3", "--format", "json"])
    json.loads(result.stdout)
    assert scenario_from_text(result.stdout, "json") == generate("multi_constraint", 10, 3)


def test_scenario_show_defaults() -> None:
    result = _ok(["scenario", "show", "temporal"])
    assert scenario_from_text(result.stdout) == generate("temporal", 10, 0)


def test_scenario_import_evrptw_writes_a_loadable_file(tmp_path: Path) -> None:
    out = tmp_path / "sample.yaml"
    result = _ok(["scenario", "import-evrptw", str(sample_instance_path()), "--out", str(out), "--n", "3"])
    assert f"wrote {out}" in result.stdout
    scenario = scenario_from_text(out.read_text(encoding="utf-8"))
    assert scenario.n_vehicles == 3


# --- simulate ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def baseline_run() -> dict[str, Any]:
    return _metrics(["simulate", "--scenario", "baseline", "--n", "10", "--seed", "1"])


def test_simulate_json_has_sane_metrics(baseline_run: dict[str, Any]) -> None:
    m = baseline_run
    assert m.keys() >= METRIC_KEYS
    assert (m["scenario"], m["n"], m["seed"], m["policy"], m["engine"]) == (
        "baseline",
        10,
        1,
        "greedy",
        "event",
    )
    assert m["tasks_total"] == 40
    # The numbers are the simulator's for that scenario, policy and seed, run here directly.
    direct = _without_wall(EventSimulator(generate("baseline", 10, 1), load("greedy"), 1).run().as_dict())
    assert {k: m[k] for k in direct} == direct
    assert m["completion_rate"] == pytest.approx(m["tasks_completed"] / m["tasks_total"])
    # Greedy on baseline does real work: a run that completed nothing or spent no energy would
    # match a broken simulator as well.
    assert m["tasks_completed"] > 0
    assert m["energy_wh"] > 0.0
    assert m["decisions"] >= m["tasks_completed"]
    assert isinstance(m["wall_s"], float)
    assert m["wall_s"] > 0.0
    assert 0.0 < m["decide_cpu_s"] < m["wall_s"]


def test_simulate_is_deterministic(baseline_run: dict[str, Any]) -> None:
    again = _metrics(["simulate", "--scenario", "baseline", "--n", "10", "--seed", "1"])
    assert _without_wall(again) == _without_wall(baseline_run)


def test_simulate_differs_across_seeds(baseline_run: dict[str, Any]) -> None:
    other = _metrics(["simulate", "--scenario", "baseline", "--n", "10", "--seed", "2"])
    assert other["seed"] == 2
    assert _without_wall(other) != _without_wall(baseline_run)


def test_simulate_tick_engine(baseline_run: dict[str, Any]) -> None:
    m = _metrics(["simulate", "--scenario", "baseline", "--n", "10", "--seed", "1", "--engine", "tick"])
    assert m["engine"] == "tick"
    assert m.keys() >= METRIC_KEYS
    assert m["tasks_total"] == baseline_run["tasks_total"]
    assert 0.0 <= m["completion_rate"] <= 1.0
    assert 0.0 <= m["failure_rate"] <= 1.0


@pytest.mark.parametrize("name", ["temporal", "multi_constraint"])
def test_simulate_other_builtins(name: str) -> None:
    m = _metrics(["simulate", "--scenario", name, "--n", "5", "--seed", "0"])
    assert m["tasks_total"] == len(generate(name, 5, 0).tasks)
    assert 0.0 <= m["completion_rate"] <= 1.0


@pytest.mark.parametrize("fmt", ["yaml", "json"])
def test_simulate_scenario_file_reproduces_builtin_run(
    tmp_path: Path, baseline_run: dict[str, Any], fmt: str
) -> None:
    shown = _ok(["scenario", "show", "baseline", "--n", "10", "--seed", "1", "--format", fmt])
    path = tmp_path / f"baseline.{fmt}"
    path.write_text(shown.stdout, encoding="utf-8")
    m = _metrics(["simulate", "--scenario-file", str(path), "--seed", "1"])
    assert _without_wall(m) == _without_wall(baseline_run)


def test_simulate_evrptw_sample() -> None:
    m = _metrics(["simulate", "--scenario-file", str(sample_instance_path()), "--seed", "0"])
    assert m.keys() >= METRIC_KEYS
    assert m["tasks_total"] > 0
    assert 0.0 <= m["completion_rate"] <= 1.0
    sized = _metrics(["simulate", "--scenario-file", str(sample_instance_path()), "--n", "2"])
    assert sized["n"] == 2


def test_simulate_human_output() -> None:
    result = _ok(["simulate", "--scenario", "baseline", "--n", "3", "--seed", "0"])
    assert "completion rate" in result.stdout
    assert "baseline" in result.stdout
    with pytest.raises(json.JSONDecodeError):
        json.loads(result.stdout.strip().splitlines()[-1])


# --- usage errors ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("command", [["simulate", "--scenario"], ["scenario", "show"]])
def test_unknown_scenario(command: list[str]) -> None:
    message = _usage_error([*command, "windy", "--n", "10"])
    assert "unknown scenario 'windy'" in message
    for name in BUILTINS:
        assert name in message


@pytest.mark.parametrize("n", ["0", "1000"])
def test_fleet_size_out_of_range(n: str) -> None:
    message = _usage_error(["simulate", "--scenario", "baseline", "--n", n])
    assert f"[{MIN_FLEET_SIZE}, {MAX_FLEET_SIZE}]" in message
    assert n in message


def test_missing_n() -> None:
    message = _usage_error(["simulate", "--scenario", "baseline"])
    assert "--n is required" in message


@pytest.mark.parametrize(
    "args",
    [
        ["simulate", "--scenario", "baseline", "--n", "3", "--scenario-file", "s.yaml"],
        ["simulate"],
    ],
    ids=["both", "neither"],
)
def test_scenario_xor_scenario_file(args: list[str]) -> None:
    message = _usage_error(args)
    assert "--scenario" in message
    assert "--scenario-file" in message


@pytest.mark.parametrize("suffix", [".yaml", ".json", ".txt"])
def test_missing_scenario_file(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"missing{suffix}"
    message = _usage_error(["simulate", "--scenario-file", str(path)])
    assert str(path) in message
    assert "no such file" in message.lower()


def test_invalid_yaml_syntax(tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text("name: x\n  bad: : :\n", encoding="utf-8")
    message = _usage_error(["simulate", "--scenario-file", str(path)])
    assert f"{path}: not valid YAML" in message


def test_invalid_scenario_file(tmp_path: Path) -> None:
    data = generate("baseline", 2, 0).model_dump(mode="json")
    data["stations"][0]["pads"] = 0
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    message = _usage_error(["simulate", "--scenario-file", str(path)])
    assert str(path) in message
    assert "stations.0.pads" in message


def test_unknown_policy() -> None:
    message = _usage_error(["simulate", "--scenario", "baseline", "--n", "3", "--policy", "clairvoyant"])
    assert "unknown policy 'clairvoyant'" in message
    assert "greedy" in message


def test_unknown_engine_is_a_usage_error() -> None:
    result = _invoke(["simulate", "--scenario", "baseline", "--n", "3", "--engine", "warp"])
    assert result.exit_code == 2
    assert "warp" in result.stderr


def test_messages_are_not_read_as_markup(tmp_path: Path) -> None:
    # User text with square brackets must be printed, not parsed as rich markup (which raised MarkupError).
    message = _usage_error(["simulate", "--scenario", "[/x]", "--n", "3"])
    assert "unknown scenario '[/x]'" in message
    path = tmp_path / "[bold]missing.yaml"
    assert str(path) in _usage_error(["simulate", "--scenario-file", str(path)])
    named = save_scenario(generate("baseline", 2, 0).model_copy(update={"name": "[/x]"}), tmp_path / "n.yaml")
    result = _ok(["simulate", "--scenario-file", str(named)])
    assert "[/x]" in result.stdout


def test_import_evrptw_to_a_missing_folder_is_a_clean_error(tmp_path: Path) -> None:
    target = tmp_path / "no" / "such" / "dir" / "out.yaml"
    result = CliRunner().invoke(
        app, ["scenario", "import-evrptw", str(sample_instance_path()), "--out", str(target)]
    )
    assert result.exit_code == 2
    assert "cannot write scenario file" in result.stderr


def test_yaml_syntax_errors_are_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed\n  tasks: {\n", encoding="utf-8")
    result = CliRunner().invoke(app, ["simulate", "--scenario-file", str(bad)])
    assert result.exit_code == 2
    assert "not valid YAML" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


# --- submit: the broker settings ---------------------------------------------------------------------------


def test_submit_checks_its_tls_and_login_options_before_connecting(tmp_path: Path) -> None:
    task = "submit --id t1 --lat 47.4 --lon 8.55 --deadline-in 600 --fleet demo".split()
    message = _usage_error([*task, "--mqtt", "mqtts://broker.example", "--ca-file", str(tmp_path / "no.crt")])
    assert "broker settings: ca_file: Value error, no such file" in message
    message = _usage_error([*task, "--mqtt", "mqtt://broker.example", "--cert-file", str(tmp_path / "c")])
    assert "cert_file" in message
    empty = tmp_path / "empty.txt"
    empty.write_text("\n", encoding="utf-8")
    message = _usage_error([*task, "--username", "dispatch-demo", "--password-file", str(empty)])
    assert "empty password file" in message
    assert "a password needs a username" in _usage_error([*task, "--password-file", str(empty)])
    assert "give --config or --fleet" in _usage_error(task[:-2])


def test_submit_with_a_config_logs_in_as_itself_and_keeps_the_tls_settings(tmp_path: Path) -> None:
    from scheduler.cli import _submit_broker

    config = {
        "fleet_id": "demo",
        "origin": {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0},
        "area": {"width_m": 2000.0, "height_m": 1500.0},
        "vehicles": [{"id": "v1", "url": "udpin://127.0.0.1:14601"}],
        "stations": [{"id": "s1", "lat_deg": 47.40, "lon_deg": 8.55}],
        "mqtt": {"url": "mqtts://broker.example", "username": "uavsched-demo", "password": "daemon-pw"},
    }
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(config), encoding="utf-8")
    secret = tmp_path / "dispatch.txt"
    secret.write_text("dispatch-pw\n", encoding="utf-8")
    login = {"username": "dispatch-demo", "password_file": secret}
    fleet, mq = _submit_broker(path, None, "mqtt://ignored", login, {"ca_file": None})
    assert fleet == "demo"
    assert (mq.url, mq.tls, mq.username, mq.password_value()) == (
        "mqtts://broker.example",
        True,
        "dispatch-demo",
        "dispatch-pw",
    )
    # No login given: the config's is used as it stands.
    _, as_configured = _submit_broker(path, None, "mqtt://ignored", {"username": None}, {})
    assert (as_configured.username, as_configured.password_value()) == ("uavsched-demo", "daemon-pw")


# --- run: a policy that does not do, named with the file and the field -----------------------------------


@pytest.mark.parametrize(
    ("policy", "reason"),
    [
        ("greedyy", "unknown policy 'greedyy': neither a registered name"),  # refused at load
        ("greedy:bogus=1", "policy 'greedy:bogus=1': greedy: unknown option(s) bogus"),  # when loaded
    ],
)
def test_run_names_the_file_and_the_field_of_a_bad_policy_and_touches_nothing(
    tmp_path: Path, policy: str, reason: str
) -> None:
    store = tmp_path / "uavsched.db"
    config = {
        "fleet_id": "demo",
        "origin": {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0},
        "area": {"width_m": 2000.0, "height_m": 1500.0},
        "vehicles": [{"id": "v1", "url": "udpin://127.0.0.1:14601"}],
        "stations": [{"id": "s1", "lat_deg": 47.40, "lon_deg": 8.55}],
        "mqtt": {"url": "mqtt://127.0.0.1:9"},
        "policy": policy,
        "store_path": str(store),
    }
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(config), encoding="utf-8")
    message = _usage_error(["run", "--config", str(path)])
    assert message.startswith(f"error: {path}: policy: {reason}")
    assert len(message.strip().splitlines()) == 1
    assert not store.exists()  # stopped before the daemon opened anything
