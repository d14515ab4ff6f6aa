"""E-VRPTW import with a landed service: routes feasible in the instance stay feasible as scenarios.

Small instances (5, 10, 15 customers) are generated here in the Schneider
format; feasible routes are built in the instance's own model
(`check_route`) and flown, one vehicle per route, in the event simulator by
a policy that follows them step by step.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mock_vehicle.physics.battery import battery_drain_rate_w
from mock_vehicle.physics.charging import DEFAULT_CV_KNEE_SOC
from mock_vehicle.physics.leg import fly_leg
from mock_vehicle.physics.vertical import landing, takeoff
from mock_vehicle.scenarios import (
    EvrptwInstance,
    ScenarioError,
    VehicleSpec,
    import_evrptw,
    load_scenario,
    parse_evrptw,
)
from mock_vehicle.scenarios.evrptw import (
    DEPOT_STATION_ID,
    evrptw_scaling,
    segment_customer_bound,
)
from mock_vehicle.scenarios.evrptw_routes import check_route
from mock_vehicle.scenarios.model import Scenario, ServiceMode, Task
from policies.greedy import GreedyPolicy
from policies.interface import Charge, FleetSnapshot, MacroAction, Serve
from policies.planning.margins import RoutingConfig, landed_floor_j
from policies.sim.event_sim import EventSimulator
from policies.sim.world import TaskState
from scheduler.cli import app

HEADER = "StringID   Type  x   y   demand ReadyTime DueDate ServiceTime"


def _instance_text(n_customers: int, seed: int) -> str:
    """A random instance in the Schneider format: depot in the middle, a station on it and three
    more, every customer within a round trip of its nearest station."""
    rng = np.random.default_rng(seed)
    horizon = 1500.0
    stations = [(50.0, 50.0), *[tuple(xy) for xy in rng.uniform(10.0, 90.0, (3, 2)).round(1)]]
    rows = [f"D0 d 50.0 50.0 0.0 0.0 {horizon} 0.0"]
    rows += [f"S{i} f {x} {y} 0.0 0.0 {horizon} 0.0" for i, (x, y) in enumerate(stations)]
    reach = 0.0
    for i in range(1, n_customers + 1):
        x, y = rng.uniform(0.0, 100.0, 2).round(1)
        reach = max(reach, min(math.hypot(x - sx, y - sy) for sx, sy in stations))
        ready = round(float(rng.uniform(0.0, 600.0)))
        due = ready + round(float(rng.uniform(150.0, 700.0)))
        service = float(rng.choice([10.0, 30.0, 90.0]))
        demand = float(rng.integers(1, 5) * 10)
        rows.append(f"C{i} c {x} {y} {demand} {ready} {due} {service}")
    q = round(2.0 * reach * 1.6 + 5.0, 2)
    g = float(rng.choice([0.5, 1.5, 3.4]))
    params = (
        f"Q Vehicle fuel tank capacity /{q}/\nC Vehicle load capacity /120.0/\n"
        f"r fuel consumption rate /1.0/\ng inverse refueling rate /{g}/\nv average Velocity /1.0/"
    )
    return "\n".join([HEADER, *rows, "", params, ""])


def _close(instance: EvrptwInstance, route: list[str]) -> list[str] | None:
    """`route` back to the depot, straight or through one station, if that is feasible."""
    depot = instance.depot.id
    for tail in ([depot], *([s.id, depot] for s in instance.stations)):
        if check_route(instance, [*route, *tail]).feasible:
            return [*route, *tail]
    return None


def _routes(instance: EvrptwInstance, seed: int) -> list[list[str]]:
    """Feasible routes covering the customers that fit, built by insertion in a random order:
    each customer goes to the open route straight or through one station."""
    rng = np.random.default_rng(seed)
    left = [c.id for c in instance.customers]
    rng.shuffle(left)
    routes: list[list[str]] = []
    while left:
        route = [instance.depot.id]
        for cid in list(left):
            options = ([cid], *([s.id, cid] for s in instance.stations))
            for extra in options:
                if _close(instance, [*route, *extra]) is not None:
                    route = [*route, *extra]
                    left.remove(cid)
                    break
        if len(route) == 1:
            break  # what is left cannot be served at all
        closed = _close(instance, route)
        assert closed is not None
        routes.append(closed)
    return routes


def _tightened(instance: EvrptwInstance, routes: Sequence[Sequence[str]]) -> EvrptwInstance:
    """The instance with every routed customer's DueDate at its start of service along its route
    and the tank just big enough for the hungriest segment: the routes are feasible with no
    slack in time or energy but 1e-6 (relative), so that an end of service and a deadline are
    not one float apart."""
    checks = [check_route(instance, r) for r in routes]
    starts = {cid: t for c in checks for cid, t in c.service_start.items()}
    q = max(e for c in checks for e in c.segment_energy) * (1.0 + 1e-6)
    nodes = tuple(
        replace(n, due_date=starts[n.id] * (1.0 + 1e-6)) if n.id in starts else n for n in instance.nodes
    )
    return replace(instance, nodes=nodes, tank_capacity=q)


def _station_id(instance: EvrptwInstance, node_id: str) -> str:
    depot = instance.depot
    node = next(n for n in instance.nodes if n.id == node_id)
    return DEPOT_STATION_ID if (node.x, node.y) == (depot.x, depot.y) else node_id


class RoutePolicy:
    """Flies each vehicle through its route: a customer is a Serve, a station a Charge to the
    CC–CV knee (the end of linear charging, as in the instance)."""

    name = "route"

    def __init__(self, plans: Mapping[str, Sequence[MacroAction]]) -> None:
        self.plans = plans
        self.next: dict[str, int] = {}

    def reset(self, seed: int) -> None:
        self.next = dict.fromkeys(self.plans, 0)

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        out: dict[str, MacroAction] = {}
        open_ids = {t.id for t in snapshot.tasks}
        for v in snapshot.free_vehicles:
            k = self.next.get(v.id, 0)
            plan = self.plans.get(v.id, ())
            if k < len(plan):
                action = plan[k]
                if isinstance(action, Serve) and action.task_id not in open_ids:
                    continue  # not released yet: hold
                out[v.id] = action
                self.next[v.id] = k + 1
        return out


def _fly(instance: EvrptwInstance, routes: Sequence[Sequence[str]], **kwargs: object) -> EventSimulator:
    scenario = import_evrptw(instance, n_vehicles=len(routes), release="zero", **kwargs)  # type: ignore[arg-type]
    customers = {c.id for c in instance.customers}
    plans = {
        f"uav{i}": [
            Serve(n) if n in customers else Charge(_station_id(instance, n), DEFAULT_CV_KNEE_SOC)
            for n in route[1:]
        ]
        for i, route in enumerate(routes)
    }
    # The instance's own model knows no PX4 battery failsafe (a feasible route may run the pack
    # to 0 %): what is checked here is the import's mapping, so it is flown without one.
    sim = EventSimulator(scenario, RoutePolicy(plans), seed=0, failsafe=None)
    sim.run()
    return sim


def _assert_flown(sim: EventSimulator, routes: Sequence[Sequence[str]]) -> None:
    routed = {n for r in routes for n in r if n.startswith("C")}
    states = {t.spec.id: t.state for t in sim.tasks}
    missed = {cid: states[cid].name for cid in routed if states[cid] is not TaskState.COMPLETED}
    assert not missed, f"routed tasks not completed: {missed}"
    metrics = sim.metrics(0.0, 0.0)
    assert metrics.vehicles_lost == 0
    assert metrics.invalid_actions == 0


@pytest.mark.parametrize("n_customers", [5, 10, 15])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_feasible_routes_stay_feasible(n_customers: int, seed: int) -> None:
    instance = parse_evrptw(_instance_text(n_customers, seed))
    routes = _routes(instance, seed)
    assert routes
    assert all(check_route(instance, r).feasible for r in routes)
    assert sum(len(r) for r in routes) > n_customers  # most customers are routed
    _assert_flown(_fly(instance, routes), routes)


@pytest.mark.parametrize("n_customers", [5, 10, 15])
@pytest.mark.parametrize("seed", [4, 5, 6])
def test_routes_without_slack_stay_feasible(n_customers: int, seed: int) -> None:
    loose = parse_evrptw(_instance_text(n_customers, seed))
    routes = _routes(loose, seed)
    tight = _tightened(loose, routes)
    assert all(check_route(tight, r).feasible for r in routes)
    # No slack: 0.01 % slower or 0.01 % less tank and some route breaks.
    for worse in (
        replace(tight, velocity=tight.velocity * 0.9999),
        replace(tight, tank_capacity=tight.tank_capacity * 0.9999),
    ):
        assert not all(check_route(worse, r).feasible for r in routes)
    _assert_flown(_fly(tight, routes), routes)


def test_hover_service_loses_tight_routes() -> None:
    """The reason for the landed default: hovering through long services (90 units here)
    drains more than the instance's range allows, so tight routes fail in hover mode."""
    text = _instance_text(10, 7).replace(" 10.0\n", " 90.0\n").replace(" 30.0\n", " 90.0\n")
    loose = parse_evrptw(text)
    routes = _routes(loose, 7)
    tight = _tightened(loose, routes)
    _assert_flown(_fly(tight, routes), routes)
    hover = _fly(tight, routes, service="hover")
    states = [t.state for t in hover.tasks]
    assert states.count(TaskState.COMPLETED) < sum(1 for r in routes for n in r if n.startswith("C"))


def test_check_route_by_hand() -> None:
    # Depot (10, 20), station S1 (30, 0), C1 (0, 40) window [20, 120] service 15, C2 (50, 10)
    # window [0, 300] service 5; Q 110, r 1.25 (a range of 88 units), g 2, v 2, C 120.
    text = f"""{HEADER}
D0 d 10.0 20.0 0.0 0.0 500.0 0.0
S1 f 30.0 0.0 0.0 0.0 500.0 0.0
C1 c 0.0 40.0 30.0 20.0 120.0 15.0
C2 c 50.0 10.0 80.0 0.0 300.0 5.0

Q Vehicle fuel tank capacity /110.0/
C Vehicle load capacity /120.0/
r fuel consumption rate /1.25/
g inverse refueling rate /2.0/
v average Velocity /2.0/
"""
    instance = parse_evrptw(text)
    d01 = math.hypot(10.0, 20.0)
    check = check_route(instance, ["D0", "C1", "D0"])
    assert check.feasible
    assert check.distance == pytest.approx(2 * d01)
    assert check.service_start["C1"] == pytest.approx(20.0)  # arrives at d01 / 2 ≈ 11.2, waits
    assert check.end_time == pytest.approx(20.0 + 15.0 + d01 / 2.0)
    assert check.segment_energy == pytest.approx((1.25 * 2 * d01,))
    assert check.segment_customers == (1,)
    # 22.4 + 58.3 + 41.2 units is beyond the range; through S1 the tank is refilled halfway.
    far = check_route(instance, ["D0", "C1", "C2", "D0"])
    assert not far.feasible
    assert "energy" in str(far.reason)
    via = check_route(instance, ["D0", "C1", "S1", "C2", "D0"])
    assert via.feasible
    assert via.segment_customers == (1, 1)
    recharge = 2.0 * 1.25 * (d01 + 50.0)  # g · the energy used before S1
    s1_to_c2, c2_to_d0 = math.hypot(20.0, 10.0) / 2, math.hypot(40.0, 10.0) / 2
    assert via.end_time == pytest.approx(35.0 + 25.0 + recharge + s1_to_c2 + 5.0 + c2_to_d0)
    small_load = check_route(replace(instance, load_capacity=50.0), ["D0", "C2", "D0"])
    assert not small_load.feasible
    assert "load capacity" in str(small_load.reason)
    late = check_route(replace(instance, velocity=0.1), ["D0", "C1", "D0"])
    assert not late.feasible
    assert "DueDate" in str(late.reason)
    with pytest.raises(ValueError, match="unknown node"):
        check_route(instance, ["D0", "C9", "D0"])
    with pytest.raises(ValueError, match="starts and ends at the depot"):
        check_route(instance, ["C1", "D0"])


def test_landed_mapping() -> None:
    instance = parse_evrptw(_instance_text(10, 1))
    spec = VehicleSpec()
    scale = evrptw_scaling(instance, spec)
    scenario = import_evrptw(instance)
    up = takeoff(spec.cruise_alt_m, spec.climb_rate_m_s, spec.rotorcraft)
    down = landing(spec.cruise_alt_m, spec.descent_rate_m_s, spec.rotorcraft)
    spu = scale.seconds_per_unit
    assert scale.service_mode == "landed"
    assert scale.start_slack_s == pytest.approx(up.duration_s + down.duration_s)
    assert scale.segment_customers == segment_customer_bound(instance)
    shortest = min(c.service_time for c in instance.customers)
    # The default scale is the smallest that lets the shortest service hold the overheads.
    assert shortest * spu >= scale.stop_overhead_s - 1e-6
    for node, task in zip(instance.customers, scenario.tasks, strict=True):
        assert task.service_mode == "landed"
        assert task.service_s == pytest.approx(node.service_time * spu - scale.stop_overhead_s, abs=1e-6)
        assert task.deadline_s == pytest.approx(node.due_date * spu + scale.start_slack_s + task.service_s)
    assert scenario.horizon_s == pytest.approx(instance.depot.due_date * spu + scale.start_slack_s)
    assert all(s.charge_power_w == scale.charge_power_w for s in scenario.stations)
    assert all(s.pads == scenario.n_vehicles for s in scenario.stations)


def test_segment_customer_bound() -> None:
    instance = parse_evrptw(_instance_text(15, 2))
    services = sorted(c.service_time for c in instance.customers)
    demands = sorted(c.demand for c in instance.customers)
    by_time = max(k for k in range(len(services) + 1) if sum(services[:k]) <= instance.depot.due_date)
    by_load = max(k for k in range(len(demands) + 1) if sum(demands[:k]) <= 120.0)
    assert segment_customer_bound(instance) == min(by_time, by_load)
    assert segment_customer_bound(replace(instance, load_capacity=None)) == by_time


def test_a_given_scale_too_small_charges_faster_or_fails() -> None:
    instance = parse_evrptw(_instance_text(5, 1))
    spec = VehicleSpec()
    auto = evrptw_scaling(instance, spec)
    shortest = min(c.service_time for c in instance.customers)
    # Just above two landings and take-offs per shortest service: the charger speeds up to fit.
    k = 1.2 * 2 * 50.0 * spec.cruise_airspeed_m_s / (instance.velocity * shortest)
    assert k < auto.metres_per_unit
    given = evrptw_scaling(instance, spec, metres_per_unit=k)
    assert given.charge_power_w > auto.charge_power_w
    assert shortest * given.seconds_per_unit == pytest.approx(given.stop_overhead_s)
    _assert_flown(*_fly_at(instance, k))
    with pytest.raises(ScenarioError, match="too small for a landed service"):
        import_evrptw(instance, metres_per_unit=0.5 * k)


def _fly_at(instance: EvrptwInstance, k: float) -> tuple[EventSimulator, list[list[str]]]:
    routes = _routes(instance, 1)
    return _fly(_tightened(instance, routes), routes, metres_per_unit=k), routes


def _one_task(service_mode: ServiceMode, service_s: float, battery_wh: float = 80.0) -> Scenario:
    task = Task(
        id="t",
        east_m=600.0,
        north_m=100.0,
        release_s=0.0,
        deadline_s=2000.0,
        service_s=service_s,
        service_mode=service_mode,
    )
    return Scenario.model_validate(
        {
            "name": "one-task",
            "area": {"width_m": 1000.0, "height_m": 1000.0},
            "fleet": {
                "spec": VehicleSpec(battery_capacity_wh=battery_wh).model_dump(),
                "vehicles": [{"id": "uav0", "east_m": 100.0, "north_m": 100.0}],
            },
            "stations": [{"id": "home", "east_m": 100.0, "north_m": 100.0}],
            "tasks": [task.model_dump()],
            "horizon_s": 3000.0,
        }
    )


def test_simulator_lands_for_a_landed_service() -> None:
    scenario = _one_task("landed", 120.0)
    spec = scenario.fleet.spec
    sim = EventSimulator(scenario, RoutePolicy({"uav0": [Serve("t")]}), seed=0)
    metrics = sim.run()
    assert metrics.tasks_completed == 1
    v = sim.vehicles[0]
    assert v.alt == 0.0  # on the ground at the task
    assert (v.east, v.north) == pytest.approx((600.0, 100.0))
    up = takeoff(spec.cruise_alt_m, spec.climb_rate_m_s, spec.rotorcraft)
    down = landing(spec.cruise_alt_m, spec.descent_rate_m_s, spec.rotorcraft)
    cruise = fly_leg((100.0, 100.0), (600.0, 100.0), spec.cruise_airspeed_m_s, (0.0, 0.0), spec.rotorcraft)
    drained_j = sum(
        float(battery_drain_rate_w(leg.power_w, spec.battery)) * leg.duration_s for leg in (up, cruise, down)
    )
    # No energy for the 120 s on the ground; the service ends after take-off, cruise, landing, service.
    assert metrics.energy_wh == pytest.approx(drained_j / 3600.0)
    assert metrics.makespan_s == pytest.approx(up.duration_s + cruise.duration_s + down.duration_s + 120.0)


def test_greedy_costs_a_landed_service_as_landing_and_take_off() -> None:
    # 600 s of hovering would draw ~29 Wh, twice the 15 Wh pack; landed, the trip needs ~8 Wh.
    landed = _one_task("landed", 600.0, battery_wh=15.0)
    hover = _one_task("hover", 600.0, battery_wh=15.0)
    assert EventSimulator(landed, GreedyPolicy(), 0).run().tasks_completed == 1
    assert EventSimulator(hover, GreedyPolicy(), 0).run().tasks_completed == 0


@pytest.mark.parametrize(
    ("args", "service_mode", "zero"),
    [([], "landed", True), (["--service", "hover", "--release", "ready"], "hover", False)],
)
def test_cli_import_options(tmp_path: Path, args: list[str], service_mode: str, zero: bool) -> None:
    source = tmp_path / "c5.txt"
    source.write_text(_instance_text(5, 1), encoding="utf-8")
    out = tmp_path / "c5.json"
    result = CliRunner().invoke(app, ["scenario", "import-evrptw", str(source), "--out", str(out), *args])
    assert result.exit_code == 0, result.output
    scenario = load_scenario(out)
    assert scenario == import_evrptw(source, service=service_mode, release="zero" if zero else "ready")  # type: ignore[arg-type]
    assert {t.service_mode for t in scenario.tasks} == {service_mode}
    assert any(t.release_s > 0.0 for t in scenario.tasks) is not zero


def test_cli_import_rejects_a_bad_service(tmp_path: Path) -> None:
    source = tmp_path / "c5.txt"
    source.write_text(_instance_text(5, 1), encoding="utf-8")
    result = CliRunner().invoke(
        app, ["scenario", "import-evrptw", str(source), "--out", str(tmp_path / "x.yaml"), "--service", "fly"]
    )
    assert result.exit_code == 2
    assert "--service" in result.output


def test_the_solver_instance_costs_a_landed_service() -> None:
    """The baselines' routing instance: a landed task's stay holds the landing, the leg out of it
    climbs, the way home takes off; a hovering one is as before."""
    from policies.baselines.oracle import scenario_snapshot
    from policies.estimates import spec_costs
    from policies.planning.routing import build_instance

    # The raw costs, without the arming floor (the next test holds the floor).
    raw = RoutingConfig(arm_floor_soc=0.0)
    landed = build_instance(scenario_snapshot(_one_task("landed", 120.0)), raw, tasks=None)
    hover = build_instance(scenario_snapshot(_one_task("hover", 120.0)), raw, tasks=None)
    c = spec_costs(VehicleSpec())
    t, s, end = landed.task_nodes.start, landed.station_nodes.start, landed.end_node
    assert landed.service_s[t] == pytest.approx(120.0 + c.landing_s)
    assert hover.service_s[t] == pytest.approx(120.0)
    assert landed.window_close_s[t] == pytest.approx(2000.0 - 120.0 - c.landing_s)
    climb_s = c.cruise_alt_m / c.climb_rate_m_s
    assert landed.travel_s[t, s] == pytest.approx(hover.travel_s[t, s] + climb_s)
    margin = landed.config.energy_margin
    assert landed.energy_j[t, s] == pytest.approx(
        hover.energy_j[t, s] + (climb_s * c.climb_w + c.landing_j - 120.0 * c.hover_w) * margin
    )
    assert landed.energy_j[t, end] == pytest.approx(
        hover.energy_j[t, end] + (c.takeoff_j + c.landing_j - 120.0 * c.hover_w) * margin
    )


def test_every_arc_out_of_a_landed_task_keeps_the_arming_floor() -> None:
    """PX4 refuses to arm below BAT_LOW_THR, so a plan must leave a landed vehicle above it:
    every arc out of a landed task carries at least the landing and the charge from the
    reserve to the floor; a hovering task's arcs are untouched by the floor."""
    from policies.baselines.oracle import scenario_snapshot
    from policies.estimates import spec_costs
    from policies.planning.routing import build_instance

    c = spec_costs(VehicleSpec())
    on, off = RoutingConfig(), RoutingConfig(arm_floor_soc=0.0)
    floor_j = landed_floor_j(on, c.landing_j, 80.0)
    assert floor_j == pytest.approx(c.landing_j * on.energy_margin + (0.15 - 0.08) * 80.0 * 3600.0)
    landed = _one_task("landed", 120.0)
    floored = build_instance(scenario_snapshot(landed), on, tasks=None)
    raw = build_instance(scenario_snapshot(landed), off, tasks=None)
    t = floored.task_nodes.start
    out_of_t = [j for j in range(floored.energy_j.shape[1]) if j != t]
    assert all(floored.energy_j[t, j] == max(raw.energy_j[t, j], floor_j) for j in out_of_t)
    assert floored.energy_j[t, floored.end_node] > raw.energy_j[t, floored.end_node]  # it binds here
    hover = _one_task("hover", 120.0)
    assert np.array_equal(
        build_instance(scenario_snapshot(hover), on, tasks=None).energy_j,
        build_instance(scenario_snapshot(hover), off, tasks=None).energy_j,
    )


def _floor_scenario() -> Scenario:
    """One vehicle on the ground in the field at 20 % charge, a landed task 1 km away and 50 m
    from the only station: enough charge to serve it and reach the station by the reserve
    alone, but it would land at about 14 %, below the arming floor."""
    task = Task(id="t", east_m=1100.0, north_m=100.0, release_s=0.0, deadline_s=20000.0,
                service_s=60.0, service_mode="landed")  # fmt: skip
    return Scenario.model_validate(
        {
            "name": "arming-floor",
            "area": {"width_m": 2000.0, "height_m": 1000.0},
            "fleet": {
                "spec": VehicleSpec().model_dump(),
                "vehicles": [{"id": "uav0", "east_m": 100.0, "north_m": 100.0, "soc": 0.2}],
            },
            "stations": [{"id": "home", "east_m": 1150.0, "north_m": 100.0}],
            "tasks": [task.model_dump()],
            "horizon_s": 30000.0,
        }
    )


@pytest.mark.parametrize(
    "policy", ["greedy", "ortools", "distilled:micro=pretrained", "distilled:path=instance"]
)
def test_no_planner_lands_a_vehicle_for_a_service_below_the_arming_floor(policy: str) -> None:
    """Without the floor every planner sent the vehicle straight to the task, served it and
    left it stranded on the ground (the simulator's PX4 failsafe would not let it take off);
    with it, the vehicle charges first and then serves."""
    from policies.registry import load

    metrics = EventSimulator(_floor_scenario(), load(policy), 0).run()
    assert metrics.vehicles_stranded == 0
    assert metrics.tasks_completed == 1
    assert metrics.charges == 1
