"""Scenario model, YAML/JSON files and the built-in generators (paper §4.1)."""

from __future__ import annotations

import functools
import json
import re
import statistics
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml

from mock_vehicle.scenarios import (
    MAX_FLEET_SIZE,
    MIN_FLEET_SIZE,
    PROFILES,
    Scenario,
    ScenarioError,
    UnknownScenarioError,
    builtin_scenario_names,
    generate,
    load_scenario,
    save_scenario,
    scenario_from_text,
    scenario_to_text,
)
from mock_vehicle.scenarios.io import ScenarioFormat

BUILTINS = ("baseline", "multi_constraint", "temporal")
SIZES = (2, 12)
PROFILE_SEEDS = (0, 1, 2, 3, 4)


@functools.cache
def _generated(name: str, n: int, seed: int) -> Scenario:
    """`generate`, memoised for the tests that only read profiles (scenarios are frozen)."""
    return generate(name, n, seed)


def _mean_over_seeds(name: str, n: int, stat: Callable[[Scenario], float]) -> float:
    return statistics.fmean(stat(_generated(name, n, seed)) for seed in PROFILE_SEEDS)


def _mean_slack_s(s: Scenario) -> float:
    return statistics.fmean(t.deadline_s - t.release_s - t.service_s for t in s.tasks)


def _mean_wind_m_s(s: Scenario) -> float:
    return float(abs(complex(s.wind.mean_east_m_s, s.wind.mean_north_m_s)))


def _pads_per_vehicle(s: Scenario) -> float:
    return sum(st.pads for st in s.stations) / s.n_vehicles


def test_builtin_names() -> None:
    assert builtin_scenario_names() == sorted(BUILTINS)
    assert set(PROFILES) == set(BUILTINS)


# --- round trips -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", BUILTINS)
@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("fmt", ["yaml", "json"])
def test_text_round_trip_is_exact(name: str, n: int, fmt: ScenarioFormat) -> None:
    scenario = generate(name, n, seed=7)
    text = scenario_to_text(scenario, fmt)
    back = scenario_from_text(text, fmt)
    assert back == scenario
    assert back.model_dump() == scenario.model_dump()
    assert scenario_to_text(back, fmt) == text


@pytest.mark.parametrize("name", BUILTINS)
@pytest.mark.parametrize("suffix", [".yaml", ".yml", ".json"])
def test_file_round_trip_is_exact(tmp_path: Path, name: str, suffix: str) -> None:
    scenario = generate(name, 10, seed=3)
    path = save_scenario(scenario, tmp_path / f"s{suffix}")
    assert path == tmp_path / f"s{suffix}"
    fmt: ScenarioFormat = "json" if suffix == ".json" else "yaml"
    text = path.read_text(encoding="utf-8")
    assert text == scenario_to_text(scenario, fmt)
    back = load_scenario(path)
    assert back == scenario
    # A second save writes the same bytes.
    again = save_scenario(back, tmp_path / f"again{suffix}")
    assert again.read_text(encoding="utf-8") == text


def test_json_file_is_json_and_yaml_file_is_yaml(tmp_path: Path) -> None:
    scenario = generate("baseline", 2, seed=0)
    json_text = save_scenario(scenario, tmp_path / "s.json").read_text(encoding="utf-8")
    yaml_text = save_scenario(scenario, tmp_path / "s.yaml").read_text(encoding="utf-8")
    assert json_text.lstrip().startswith("{")
    assert not yaml_text.lstrip().startswith("{")
    assert yaml.safe_load(yaml_text) == yaml.safe_load(json_text)


def test_equality_ignores_cached_properties() -> None:
    # Simulators touch the cached physics parameters; that must not break comparisons with a reload.
    scenario = generate("multi_constraint", 5, seed=1)
    _ = scenario.fleet.spec.battery, scenario.fleet.spec.rotorcraft, scenario.wind.params
    _ = [st.charger for st in scenario.stations]
    assert scenario_from_text(scenario_to_text(scenario)) == scenario


# --- generators ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", BUILTINS)
def test_generator_is_deterministic(name: str) -> None:
    a = generate(name, 12, seed=5)
    b = generate(name, 12, seed=5)
    assert a == b
    assert scenario_to_text(a) == scenario_to_text(b)
    assert a.seed == 5
    assert a.name == name


@pytest.mark.parametrize("name", BUILTINS)
def test_generator_differs_across_seeds(name: str) -> None:
    texts = {scenario_to_text(generate(name, 12, seed)) for seed in range(4)}
    assert len(texts) == 4
    a, b = generate(name, 12, 0), generate(name, 12, 1)
    assert [(t.east_m, t.north_m) for t in a.tasks] != [(t.east_m, t.north_m) for t in b.tasks]


@pytest.mark.parametrize("name", BUILTINS)
def test_task_count_grows_in_proportion_to_fleet_size(name: str) -> None:
    per_vehicle = PROFILES[name].tasks_per_vehicle
    areas = set()
    for n in (1, 5, 10, 20, 50, 100):
        scenario = generate(name, n, seed=0)
        assert scenario.n_vehicles == n
        assert len(scenario.tasks) == round(per_vehicle * n)
        areas.add((scenario.area.width_m, scenario.area.height_m))
    assert len(generate(name, 40, 0).tasks) == 2 * len(generate(name, 20, 0).tasks)
    # The area stays fixed, so the task density grows with N.
    assert len(areas) == 1


@pytest.mark.parametrize("name", BUILTINS)
@pytest.mark.parametrize("n", [MIN_FLEET_SIZE - 1, -3, MAX_FLEET_SIZE + 1, 1000])
def test_fleet_size_out_of_range_raises(name: str, n: int) -> None:
    with pytest.raises(ValueError, match=re.escape(f"[{MIN_FLEET_SIZE}, {MAX_FLEET_SIZE}]")) as info:
        generate(name, n, seed=0)
    assert str(n) in str(info.value)


@pytest.mark.parametrize("n", [MIN_FLEET_SIZE, MAX_FLEET_SIZE])
def test_fleet_size_limits_are_inclusive(n: int) -> None:
    assert generate("baseline", n, seed=0).n_vehicles == n


def test_unknown_scenario_lists_builtins() -> None:
    with pytest.raises(UnknownScenarioError) as info:
        generate("windy", 10, seed=0)
    message = str(info.value)
    assert "'windy'" in message
    for name in BUILTINS:
        assert name in message
    assert info.value.name == "windy"
    assert isinstance(info.value, KeyError)


# --- what binds in each scenario ----------------------------------------------------------------------


@pytest.mark.parametrize("n", [10, 30])
def test_temporal_has_much_tighter_deadlines_than_baseline(n: int) -> None:
    baseline = _mean_over_seeds("baseline", n, _mean_slack_s)
    temporal = _mean_over_seeds("temporal", n, _mean_slack_s)
    assert temporal < 0.3 * baseline
    # Even the loosest temporal deadline is tighter than the tightest baseline one.
    loosest = max(
        t.deadline_s - t.release_s - t.service_s
        for s in PROFILE_SEEDS
        for t in _generated("temporal", n, s).tasks
    )
    tightest = min(
        t.deadline_s - t.release_s - t.service_s
        for s in PROFILE_SEEDS
        for t in _generated("baseline", n, s).tasks
    )
    assert loosest < tightest


@pytest.mark.parametrize("n", [1, 10, 40])
def test_multi_constraint_binds_battery_pads_and_wind(n: int) -> None:
    for seed in PROFILE_SEEDS:
        mc = _generated("multi_constraint", n, seed)
        assert all(v.state_of_health < 1.0 for v in mc.fleet.vehicles)
        assert mc.wind.gust_std_m_s > 0.0
    mean_soh = _mean_over_seeds(
        "multi_constraint", n, lambda s: statistics.fmean(v.state_of_health for v in s.fleet.vehicles)
    )
    assert mean_soh < 1.0
    assert _mean_over_seeds("multi_constraint", n, _pads_per_vehicle) < _mean_over_seeds(
        "baseline", n, _pads_per_vehicle
    )
    assert _mean_over_seeds("multi_constraint", n, _mean_wind_m_s) > _mean_over_seeds(
        "baseline", n, _mean_wind_m_s
    )
    assert _mean_over_seeds("multi_constraint", n, lambda s: s.wind.gust_std_m_s) > _mean_over_seeds(
        "baseline", n, lambda s: s.wind.gust_std_m_s
    )


@pytest.mark.parametrize("name", ["baseline", "temporal"])
def test_baseline_and_temporal_have_healthy_full_packs(name: str) -> None:
    for seed in PROFILE_SEEDS:
        scenario = _generated(name, 10, seed)
        assert all(v.state_of_health == 1.0 and v.soc == 1.0 for v in scenario.fleet.vehicles)


@pytest.mark.parametrize("n", [1, 10, 24, 25, 100])
def test_baseline_has_a_pad_per_vehicle(n: int) -> None:
    for seed in PROFILE_SEEDS[:2]:  # the pad count depends on N only; two seeds check that
        scenario = _generated("baseline", n, seed)
        assert sum(st.pads for st in scenario.stations) >= n
        assert all(st.pads >= 1 for st in scenario.stations)


# --- generated scenarios are well formed ---------------------------------------------------------------


@pytest.mark.parametrize("name", BUILTINS)
@pytest.mark.parametrize("n", SIZES)
def test_generated_scenarios_are_well_formed(name: str, n: int) -> None:
    for seed in (0, 11):
        scenario = generate(name, n, seed)
        for task in scenario.tasks:
            assert scenario.area.contains(task.east_m, task.north_m)
            assert task.deadline_s >= task.release_s + task.service_s
            assert task.deadline_s <= scenario.horizon_s
        positions = [(st.east_m, st.north_m) for st in scenario.stations]
        positions += [(v.east_m, v.north_m) for v in scenario.fleet.vehicles]
        assert all(scenario.area.contains(e, n) for e, n in positions)
        for ids in (
            [t.id for t in scenario.tasks],
            [s.id for s in scenario.stations],
            [v.id for v in scenario.fleet.vehicles],
        ):
            assert len(set(ids)) == len(ids)
        assert max(t.deadline_s for t in scenario.tasks) <= scenario.horizon_s


# --- validation errors name the file and the field ---------------------------------------------------------


def _base_data() -> dict[str, Any]:
    data: dict[str, Any] = generate("baseline", 2, seed=0).model_dump(mode="json")
    return data


def _write_yaml(path: Path, data: Any) -> Path:
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


def _late_deadline(d: dict[str, Any]) -> None:
    t = d["tasks"][0]
    t["deadline_s"] = t["release_s"] + t["service_s"] - 1.0


def _negative_pads(d: dict[str, Any]) -> None:
    d["stations"][0]["pads"] = -1


def _unknown_top_key(d: dict[str, Any]) -> None:
    d["colour"] = "blue"


def _unknown_nested_key(d: dict[str, Any]) -> None:
    d["fleet"]["vehicles"][1]["paint"] = "red"


def _duplicate_task(d: dict[str, Any]) -> None:
    d["tasks"][1]["id"] = d["tasks"][0]["id"]


def _task_outside(d: dict[str, Any]) -> None:
    d["tasks"][2]["east_m"] = d["area"]["width_m"] + 10.0


def _missing_area(d: dict[str, Any]) -> None:
    del d["area"]


def _bad_type(d: dict[str, Any]) -> None:
    d["horizon_s"] = "soon"


def _no_stations(d: dict[str, Any]) -> None:
    d["stations"] = []


def _cruise_over_max(d: dict[str, Any]) -> None:
    d["fleet"]["spec"]["cruise_airspeed_m_s"] = 30.0


@pytest.mark.parametrize(
    ("mutate", "expected"),
    [
        (_late_deadline, ["tasks.0", "deadline_s", "before release_s + service_s"]),
        (_negative_pads, ["stations.0.pads", "greater than or equal to 1"]),
        (_unknown_top_key, ["colour", "Extra inputs are not permitted"]),
        (_unknown_nested_key, ["fleet.vehicles.1.paint", "Extra inputs are not permitted"]),
        (_duplicate_task, ["duplicate task id 't000'"]),
        (_task_outside, ["task 't002'", "outside the area"]),
        (_missing_area, ["area", "Field required"]),
        (_bad_type, ["horizon_s", "valid number"]),
        (_no_stations, ["stations", "at least 1 item"]),
        (_cruise_over_max, ["fleet.spec", "cruise_airspeed_m_s must not exceed max_airspeed_m_s"]),
    ],
    ids=[
        "late-deadline",
        "negative-pads",
        "unknown-key",
        "unknown-nested-key",
        "duplicate-task-id",
        "task-outside-area",
        "missing-field",
        "wrong-type",
        "no-stations",
        "cruise-over-max",
    ],
)
def test_invalid_scenario_file_names_file_and_field(
    tmp_path: Path, mutate: Callable[[dict[str, Any]], None], expected: list[str]
) -> None:
    data = _base_data()
    mutate(data)
    path = _write_yaml(tmp_path / "bad.yaml", data)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert message.startswith(f"{path}: invalid scenario: ")
    for fragment in expected:
        assert fragment in message


def test_invalid_json_file_names_file_and_field(tmp_path: Path) -> None:
    data = _base_data()
    _negative_pads(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data), encoding="utf-8")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert str(info.value).startswith(f"{path}: invalid scenario: ")
    assert "stations.0.pads" in str(info.value)


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("- 1\n- 2\n", "expected a mapping at the top level, got list"),
        ("just a string\n", "expected a mapping at the top level, got str"),
        ("", "expected a mapping at the top level, got NoneType"),
        ("name: x\n  bad: : :\n", "not valid YAML"),
        ("tasks: [1, 2\n", "not valid YAML"),
    ],
    ids=["list", "scalar", "empty", "syntax", "unclosed"],
)
def test_unreadable_yaml_names_file_and_reason(tmp_path: Path, text: str, reason: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert str(info.value).startswith(f"{path}: ")
    assert reason in str(info.value)


def test_invalid_json_syntax_names_file(tmp_path: Path) -> None:
    path = tmp_path / "bad.json"
    path.write_text('{"name": ', encoding="utf-8")
    with pytest.raises(ScenarioError, match=r"not valid JSON") as info:
        load_scenario(path)
    assert str(info.value).startswith(f"{path}: ")


def test_missing_file_names_file(tmp_path: Path) -> None:
    path = tmp_path / "nowhere" / "s.yaml"
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert str(info.value).startswith(f"{path}: cannot read scenario file")
    assert "No such file" in str(info.value)


def test_scenario_error_is_a_value_error() -> None:
    with pytest.raises(ValueError, match="<text>"):
        scenario_from_text("[]")
