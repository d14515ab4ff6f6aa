"""E-VRPTW instance import (Schneider, Stenger & Goeke 2014 format) onto the scenario model."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from mock_vehicle.physics.battery import soc_after
from mock_vehicle.physics.charging import charge_time_s
from mock_vehicle.physics.leg import fly_leg
from mock_vehicle.physics.vertical import landing, takeoff
from mock_vehicle.scenarios import (
    EvrptwInstance,
    Scenario,
    ScenarioError,
    VehicleSpec,
    best_known_fleet,
    fleet_size,
    import_evrptw,
    parse_evrptw,
    read_evrptw,
    sample_instance_path,
    scenario_from_text,
    scenario_to_text,
)
from mock_vehicle.scenarios.evrptw import DEFAULT_SIDE_M, evrptw_scaling
from mock_vehicle.scenarios.io import ScenarioFormat

HEADER = "StringID   Type  x   y   demand ReadyTime DueDate ServiceTime"
PARAMS = """Q Vehicle fuel tank capacity /50.0/
C Vehicle load capacity /100.0/
r fuel consumption rate /1.25/
g inverse refueling rate /2.0/
v average Velocity /2.0/"""

# A tiny instance with v ≠ 1 and r ≠ 1, so the scalings cannot hide a missing factor.
SMALL = f"""{HEADER}
D0 d 10.0 20.0 0.0 0.0 500.0 0.0
S0 f 10.0 20.0 0.0 0.0 500.0 0.0
S1 f 30.0 0.0 0.0 0.0 500.0 0.0
C1 c 0.0 40.0 30.0 20.0 120.0 15.0
C2 c 50.0 10.0 80.0 0.0 300.0 5.0

{PARAMS}
"""


@pytest.fixture(scope="module")
def sample() -> EvrptwInstance:
    return read_evrptw(sample_instance_path())


@pytest.fixture(scope="module")
def sample_scenario() -> Scenario:
    return import_evrptw(sample_instance_path(), service="hover")


def _counts(path: Path) -> dict[str, int]:
    """Node types counted straight from the file's rows, independently of the parser."""
    counts = {"d": 0, "f": 0, "c": 0}
    for line in path.read_text(encoding="utf-8").splitlines()[1:]:
        tokens = line.split()
        if len(tokens) == 8 and tokens[1] in counts:
            counts[tokens[1]] += 1
    return counts


def test_sample_reads(sample: EvrptwInstance) -> None:
    assert sample_instance_path().is_file()
    assert sample.depot.id == "D0"
    assert sample.tank_capacity == 80.0
    assert sample.load_capacity == 100.0
    assert sample.consumption_rate == 1.0
    assert sample.inverse_recharge_rate == 3.0
    assert sample.velocity == 1.0
    assert sample.nodes[0].line == 2


def test_counts_match_the_file(sample: EvrptwInstance, sample_scenario: Scenario) -> None:
    counts = _counts(sample_instance_path())
    assert counts["d"] == 1
    assert 2 <= counts["f"] <= 3
    assert len(sample.customers) == counts["c"] == len(sample_scenario.tasks)
    assert [t.id for t in sample_scenario.tasks] == [c.id for c in sample.customers]
    # One station sits on the depot and merges with it; the depot itself is a station.
    assert len(sample_scenario.stations) == counts["f"]
    assert sample_scenario.stations[0].id == "depot"


def test_station_on_the_depot_merges_with_it(sample: EvrptwInstance) -> None:
    scenario = import_evrptw(SMALL)
    assert [s.id for s in scenario.stations] == ["depot", "S1"]
    on_depot = [s for s in sample.stations if (s.x, s.y) == (sample.depot.x, sample.depot.y)]
    assert [s.id for s in on_depot] == ["S0"]
    ids = [s.id for s in import_evrptw(sample_instance_path()).stations]
    assert "S0" not in ids
    assert ids[0] == "depot"
    # Uncapacitated in the instance: by default every vehicle finds a pad.
    assert all(s.pads == scenario.n_vehicles for s in scenario.stations)
    assert all(s.pads == 4 for s in import_evrptw(SMALL, pads=4).stations)


def test_a_station_off_the_depot_is_kept() -> None:
    text = SMALL.replace("S0 f 10.0 20.0", "S0 f 10.5 20.0")
    assert [s.id for s in import_evrptw(text).stations] == ["depot", "S0", "S1"]


def test_positions_are_shifted_and_scaled(sample_scenario: Scenario) -> None:
    # Sample bounding box: x 0..100, y 0..80 → 40 m per unit, 200 m margin.
    assert sample_scenario.area.width_m == pytest.approx(DEFAULT_SIDE_M + 400.0)
    assert sample_scenario.area.height_m == pytest.approx(3200.0 + 400.0)
    depot = sample_scenario.stations[0]
    assert (depot.east_m, depot.north_m) == pytest.approx((200.0 + 40 * 40.0, 200.0 + 50 * 40.0))
    for v in sample_scenario.fleet.vehicles:
        assert (v.east_m, v.north_m) == (depot.east_m, depot.north_m)
        assert v.soc == 1.0
        assert v.state_of_health == 1.0


def test_metres_per_unit_override_and_margin() -> None:
    scenario = import_evrptw(SMALL, metres_per_unit=10.0, service="hover")
    # Box 50 × 40 units = 500 × 400 m; 5 % of 500 m is below the 100 m minimum margin.
    assert scenario.area.width_m == pytest.approx(700.0)
    assert scenario.area.height_m == pytest.approx(600.0)
    task = next(t for t in scenario.tasks if t.id == "C1")
    assert (task.east_m, task.north_m) == pytest.approx((100.0, 100.0 + 40 * 10.0))


@pytest.mark.parametrize("text_source", [True, False], ids=["small-v2", "sample"])
def test_time_scaling_preserves_travel_time_to_window_ratio(text_source: bool) -> None:
    instance = parse_evrptw(SMALL) if text_source else read_evrptw(sample_instance_path())
    scenario = import_evrptw(instance, service="hover", release="ready")
    spec = scenario.fleet.spec
    depot_node = instance.depot
    depot = scenario.stations[0]
    for customer in instance.customers:
        task = next(t for t in scenario.tasks if t.id == customer.id)
        units = math.hypot(customer.x - depot_node.x, customer.y - depot_node.y)
        travel_units = units / instance.velocity
        window_units = customer.due_date - customer.ready_time
        leg = fly_leg(
            (depot.east_m, depot.north_m),
            (task.east_m, task.north_m),
            spec.cruise_airspeed_m_s,
            (0.0, 0.0),
            spec.rotorcraft,
        )
        assert leg.feasible
        window_s = (task.deadline_s - task.service_s) - task.release_s
        assert leg.duration_s / window_s == pytest.approx(travel_units / window_units, rel=1e-9)
        assert leg.duration_s / task.service_s == pytest.approx(
            travel_units / customer.service_time, rel=1e-9
        )


def test_seconds_per_unit_formula() -> None:
    instance = parse_evrptw(SMALL)
    spec = VehicleSpec(cruise_airspeed_m_s=12.0)
    scale = evrptw_scaling(instance, spec, metres_per_unit=25.0, service="hover")
    assert scale.seconds_per_unit == pytest.approx(instance.velocity * 25.0 / 12.0)


def test_deadline_is_due_plus_service() -> None:
    instance = parse_evrptw(SMALL)
    scenario = import_evrptw(instance, service="hover", release="ready")
    spu = evrptw_scaling(instance, scenario.fleet.spec, service="hover").seconds_per_unit
    for customer, task in zip(instance.customers, scenario.tasks, strict=True):
        assert task.deadline_s == pytest.approx((customer.due_date + customer.service_time) * spu)
        assert task.service_s == pytest.approx(customer.service_time * spu)
        assert task.release_s == pytest.approx(customer.ready_time * spu)
        assert task.priority == 1
        assert task.service_mode == "hover"
    assert scenario.horizon_s == pytest.approx(instance.depot.due_date * spu)


def test_release_zero() -> None:
    ready = import_evrptw(SMALL, release="ready")
    zero = import_evrptw(SMALL, release="zero")
    assert [t.release_s for t in import_evrptw(SMALL).tasks] == [0.0, 0.0]  # the default: static
    spu = evrptw_scaling(parse_evrptw(SMALL), VehicleSpec()).seconds_per_unit
    assert [t.release_s for t in ready.tasks] == pytest.approx([20.0 * spu, 0.0])  # the ReadyTimes
    assert all(t.release_s == 0.0 for t in zero.tasks)
    assert [t.deadline_s for t in zero.tasks] == [t.deadline_s for t in ready.tasks]


def test_battery_range_matches_q_over_r() -> None:
    instance = parse_evrptw(SMALL)
    scenario = import_evrptw(instance, metres_per_unit=30.0, service="hover")
    spec = scenario.fleet.spec
    range_m = instance.tank_capacity / instance.consumption_rate * 30.0
    up = takeoff(spec.cruise_alt_m, spec.climb_rate_m_s, spec.rotorcraft)
    down = landing(spec.cruise_alt_m, spec.descent_rate_m_s, spec.rotorcraft)

    def after_trip(distance_m: float) -> float:
        leg = fly_leg((0.0, 0.0), (distance_m, 0.0), spec.cruise_airspeed_m_s, (0.0, 0.0), spec.rotorcraft)
        soc = soc_after(1.0, up.power_w, up.duration_s, spec.battery, 1.0)
        soc = soc_after(soc, leg.power_w, leg.duration_s, spec.battery, 1.0)
        return soc_after(soc, down.power_w, down.duration_s, spec.battery, 1.0)

    # Take off, fly the whole range, land: the pack is exactly empty.
    assert after_trip(range_m) == pytest.approx(0.0, abs=1e-9)
    # A quarter of the range left unflown leaves its share of the charge: linear in distance.
    cruise_share = after_trip(0.0)  # what the take-off and landing leave for cruise
    assert after_trip(0.75 * range_m) == pytest.approx(0.25 * cruise_share)


def test_battery_capacity_replaces_the_given_spec_only() -> None:
    spec = VehicleSpec(battery_capacity_wh=999.0, cruise_airspeed_m_s=10.0)
    _ = spec.battery  # populate the cached property: it must not leak into the imported spec
    scenario = import_evrptw(SMALL, spec=spec)
    out = scenario.fleet.spec
    assert out.battery_capacity_wh != 999.0
    assert out.battery.capacity_wh == out.battery_capacity_wh
    assert out.cruise_airspeed_m_s == 10.0


def test_charge_power_recharges_q_in_q_times_g() -> None:
    instance = parse_evrptw(SMALL)
    scenario = import_evrptw(instance, service="hover")
    spu = evrptw_scaling(instance, scenario.fleet.spec, service="hover").seconds_per_unit
    station = scenario.stations[0]
    capacity = scenario.fleet.spec.battery_capacity_wh
    # Below the CC–CV knee charging is linear, as in the instance: 0 → knee takes knee·Q·g.
    knee = station.cv_knee_soc
    expected = knee * instance.tank_capacity * instance.inverse_recharge_rate * spu
    assert charge_time_s(0.0, knee, capacity, station.charger) == pytest.approx(expected)
    assert len({s.charge_power_w for s in scenario.stations}) == 1


def test_fleet_size() -> None:
    # Sample: total demand 210, C = 100 → 3 vehicles.
    assert import_evrptw(sample_instance_path()).n_vehicles == 3
    # SMALL: 110 / 100 → 2.
    assert import_evrptw(SMALL).n_vehicles == 2
    assert import_evrptw(SMALL, n_vehicles=5).n_vehicles == 5
    no_demand = SMALL.replace(" 30.0 20.0 120.0", " 0.0 20.0 120.0").replace(
        " 80.0 0.0 300.0", " 0.0 0.0 300.0"
    )
    assert import_evrptw(no_demand).n_vehicles == 1
    exact = SMALL.replace(" 80.0 0.0 300.0", " 70.0 0.0 300.0")
    assert import_evrptw(exact).n_vehicles == 1


def test_calm_wind_and_names(sample_scenario: Scenario) -> None:
    assert sample_scenario.wind.mean_east_m_s == 0.0
    assert sample_scenario.wind.mean_north_m_s == 0.0
    assert sample_scenario.wind.gust_std_m_s == 0.0
    assert sample_scenario.name == "evrptw_sample"
    assert import_evrptw(SMALL).name == "evrptw"
    assert import_evrptw(SMALL, name="mine").name == "mine"


@pytest.mark.parametrize("fmt", ["yaml", "json"])
def test_round_trips_through_text(sample_scenario: Scenario, fmt: ScenarioFormat) -> None:
    for scenario in (sample_scenario, import_evrptw(SMALL, release="zero")):
        text = scenario_to_text(scenario, fmt)
        back = scenario_from_text(text, fmt)
        assert back == scenario
        assert back.model_dump() == scenario.model_dump()
        assert scenario_to_text(back, fmt) == text


def _line_of(text: str, prefix: str) -> int:
    return next(i for i, line in enumerate(text.splitlines(), start=1) if line.startswith(prefix))


@pytest.mark.parametrize(
    ("text", "line", "what"),
    [
        (SMALL.replace("20.0 120.0 15.0", "20.0"), 5, "6 column(s), expected 8"),
        (SMALL.replace("C2 c 50.0", "C2 x 50.0"), 6, "unknown node type 'x'"),
        (SMALL.replace("D0 d", "D0 c"), 12, "without a depot"),
        (SMALL.replace("S1 f", "D1 d"), 4, "second depot 'D1'"),
        (SMALL.replace("Q Vehicle fuel tank capacity /50.0/\n", ""), 11, "Q (fuel tank"),
        (SMALL.replace("r fuel consumption rate /1.25/\n", ""), 11, "r (fuel consumption"),
        (SMALL.replace("g inverse refueling rate /2.0/\n", ""), 11, "g (inverse"),
        (SMALL.replace("v average Velocity /2.0/\n", ""), 11, "v (average"),
        (SMALL.replace("C1 c 0.0 40.0", "C1 c 0.0 forty"), 5, "y is not a number: 'forty'"),
        (SMALL.replace("/1.25/", "/abc/"), 10, "parameter r is not a number"),
        (SMALL.replace("/1.25/", "/0.0/"), 10, "must be positive"),
        (SMALL.replace("/1.25/", "1.25/"), 10, "malformed parameter line"),
        (SMALL.replace("r fuel", "z fuel"), 10, "unknown parameter 'z'"),
        (SMALL.replace("S1 f", "C1 f"), 5, "duplicate StringID 'C1' (first on line 4)"),
        (SMALL.replace("20.0 120.0 15.0", "200.0 120.0 15.0"), 5, "before its ReadyTime"),
        (SMALL.replace("0.0 300.0 5.0", "0.0 300.0 -5.0"), 6, "ServiceTime"),
        (SMALL + "C3 c 1 1 1 1 1 1\n", 13, "after the parameter block"),
        (SMALL.replace(HEADER, "Name x y"), 1, "expected the header"),
    ],
    ids=[
        "missing-columns",
        "unknown-type",
        "no-depot",
        "two-depots",
        "missing-Q",
        "missing-r",
        "missing-g",
        "missing-v",
        "bad-number",
        "bad-parameter-value",
        "non-positive-parameter",
        "malformed-parameter",
        "unknown-parameter",
        "duplicate-id",
        "due-before-ready",
        "negative-service",
        "row-after-parameters",
        "bad-header",
    ],
)
def test_malformed_input_names_the_line(text: str, line: int, what: str) -> None:
    with pytest.raises(ScenarioError, match=rf"line {line}: .*{re.escape(what)}"):
        parse_evrptw(text)
    with pytest.raises(ScenarioError, match=rf"line {line}:"):
        import_evrptw(text)


def test_line_numbers_in_the_cases_are_right() -> None:
    # Guards the table above: rows start on line 2, parameters after the blank line 7,
    # and an error found at the end of the file names its last line.
    assert _line_of(SMALL, "C1 ") == 5
    assert _line_of(SMALL, "r ") == 10
    assert len(SMALL.splitlines()) == 12


def test_missing_c_needs_n_vehicles() -> None:
    text = SMALL.replace("C Vehicle load capacity /100.0/\n", "")
    assert parse_evrptw(text).load_capacity is None
    with pytest.raises(ScenarioError, match="pass n_vehicles"):
        import_evrptw(text)
    assert import_evrptw(text, n_vehicles=2).n_vehicles == 2


def test_file_errors_name_the_path(tmp_path: Path) -> None:
    bad = tmp_path / "bad.txt"
    bad.write_text(SMALL.replace("C2 c 50.0", "C2 q 50.0"), encoding="utf-8")
    with pytest.raises(ScenarioError, match=rf"{re.escape(str(bad))}, line 6: unknown node type"):
        import_evrptw(bad)
    with pytest.raises(ScenarioError, match="cannot read"):
        import_evrptw(tmp_path / "absent.txt")
    good = tmp_path / "c101_21.txt"
    good.write_text(SMALL, encoding="utf-8")
    assert import_evrptw(str(good)).name == "c101_21"


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="n_vehicles"):
        import_evrptw(SMALL, n_vehicles=0)
    with pytest.raises(ValueError, match="metres_per_unit"):
        import_evrptw(SMALL, metres_per_unit=0.0)
    with pytest.raises(ValueError, match="pads"):
        import_evrptw(SMALL, pads=0)
    with pytest.raises(ValueError, match="release"):
        import_evrptw(SMALL, release="late")  # type: ignore[arg-type]


def test_all_nodes_at_one_point_needs_a_scale() -> None:
    text = f"{HEADER}\nD0 d 5 5 0 0 100 0\nC1 c 5 5 1 0 50 1\n\n{PARAMS}\n"
    with pytest.raises(ScenarioError, match="metres_per_unit"):
        import_evrptw(text)
    scenario = import_evrptw(text, metres_per_unit=10.0, service="hover")
    assert scenario.area.width_m == pytest.approx(200.0)


def _with_bks(tmp_path: Path, text: str, rows: str) -> Path:
    """`text` as tmp_path/mine.txt, with a bks.csv beside it holding `rows`."""
    path = tmp_path / "mine.txt"
    path.write_text(text, encoding="utf-8")
    (tmp_path / "bks.csv").write_text(
        "instance,vehicles,distance,reference,read_from\n" + rows, encoding="utf-8"
    )
    return path


def test_default_fleet_is_the_best_known_solutions(tmp_path: Path) -> None:
    path = _with_bks(tmp_path, SMALL, "other,9,1.0,x,y\nmine,4,100.0,x,y\n")
    assert best_known_fleet(read_evrptw(path)) == 4
    assert import_evrptw(path).n_vehicles == 4
    assert fleet_size(read_evrptw(path)) == (4, "the best-known solution's fleet (bks.csv)")
    # The demand rule on request, and --n over both.
    assert import_evrptw(path, fleet="demand").n_vehicles == 2
    assert import_evrptw(path, n_vehicles=7).n_vehicles == 7


def test_an_instance_not_in_bks_falls_back_to_the_demand_fleet(tmp_path: Path) -> None:
    path = _with_bks(tmp_path, SMALL, "other,9,1.0,x,y\n")
    assert best_known_fleet(read_evrptw(path)) is None
    assert import_evrptw(path).n_vehicles == 2  # ceil(110 / 100)
    assert best_known_fleet(parse_evrptw(SMALL)) is None  # text: no file, no table


def test_a_bad_bks_row_is_a_scenario_error(tmp_path: Path) -> None:
    path = _with_bks(tmp_path, SMALL, "mine,many,1.0,x,y\n")
    with pytest.raises(ScenarioError, match="whole number"):
        import_evrptw(path)


def test_unknown_fleet_rule() -> None:
    with pytest.raises(ValueError, match="fleet must be"):
        import_evrptw(SMALL, fleet="most")  # type: ignore[arg-type]


def test_shipped_r102_21_defaults_to_the_benchmark() -> None:
    # The case: the best-known solution flies 16 vehicles over the static instance.
    path = Path(__file__).resolve().parents[1] / "experiments" / "data" / "evrptw" / "r102_21.txt"
    scenario = import_evrptw(path)
    assert scenario.n_vehicles == 16
    assert all(t.release_s == 0.0 for t in scenario.tasks)
    dynamic = import_evrptw(path, release="ready", fleet="demand")
    assert dynamic.n_vehicles == 8
    assert any(t.release_s > 0.0 for t in dynamic.tasks)
