"""The PyVRP rolling horizon: the instance it hands PyVRP, feasible routes, options, determinism."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace

import numpy as np
import pytest
from pyvrp.stop import MaxIterations

from mock_vehicle.scenarios import generate
from policies.baselines.pyvrp_policy import (
    ENERGY_UNIT_J,
    PRIZE,
    PyvrpPolicy,
    build_pyvrp_data,
    make_policy,
    solve_pyvrp,
)
from policies.greedy import GreedyPolicy
from policies.interface import FleetSnapshot, MacroAction
from policies.planning.routing import build_instance, schedule_route
from policies.registry import PolicyOptionError, load
from policies.sim import EventSimulator


class Recorder:
    name = "recorder"

    def __init__(self) -> None:
        self.inner = GreedyPolicy()
        self.snapshots: list[FleetSnapshot] = []

    def reset(self, seed: int) -> None:
        return None

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        self.snapshots.append(snapshot)
        return self.inner.decide(snapshot)


@pytest.fixture(scope="module")
def snapshots() -> list[FleetSnapshot]:
    rec = Recorder()
    EventSimulator(generate("multi_constraint", 6, 900), rec, 900).run()
    return [s for s in rec.snapshots if sum(t.assigned_to is None for t in s.tasks) >= 3]


def test_energy_is_the_distance_and_the_budget_its_limit(snapshots: list[FleetSnapshot]) -> None:
    inst = build_instance(snapshots[0])
    pd = build_pyvrp_data(inst)
    data = pd.data
    nv = inst.n_vehicles
    assert data.num_depots == nv + 1  # a start per vehicle, and the end
    assert data.num_clients == len(pd.task_nodes)
    dist = np.asarray(data.distance_matrix(0))
    nodes = [*range(nv), *pd.task_nodes, inst.end_node]
    for a, i in enumerate(nodes):
        for b, j in enumerate(nodes):
            if a != b and np.isfinite(inst.energy_j[i, j]):
                assert dist[a, b] == int(np.ceil(inst.energy_j[i, j] / ENERGY_UNIT_J))
    for k, vt in enumerate(data.vehicle_types()):
        assert vt.max_distance == int(inst.energy_budget_j[k] // ENERGY_UNIT_J)
        assert vt.start_depot == k
        assert vt.end_depot == nv
    for c, client in enumerate(data.clients()):
        j = pd.task_nodes[c]
        assert client.prize == PRIZE
        assert not client.required
        assert client.tw_late == int(np.floor(inst.window_close_s[j] - inst.time_s))


def test_routes_are_feasible_and_no_task_is_planned_twice(snapshots: list[FleetSnapshot]) -> None:
    for snap in snapshots[:4]:
        inst = build_instance(snap)
        plan = solve_pyvrp(inst, MaxIterations(200), seed=1)
        visits = [x for r in plan.routes for x in r]
        assert len(visits) == len(set(visits))
        assert all(inst.is_task(x) for x in visits)
        for k, route in enumerate(plan.routes):
            assert schedule_route(inst, k, route).feasible, (k, route)
        assert set(visits) | set(plan.dropped) == set(inst.task_nodes)


def test_a_task_whose_window_closed_is_left_out(snapshots: list[FleetSnapshot]) -> None:
    snap = snapshots[0]
    inst = build_instance(snap)
    late = inst.tasks[0]
    inst = build_instance(snap, tasks=[*inst.tasks[1:], replace(late, deadline_s=0.0)])
    pd = build_pyvrp_data(inst)
    assert len(pd.unservable) == 1
    assert inst.task_of(pd.unservable[0]).deadline_s == 0.0
    plan = solve_pyvrp(inst, MaxIterations(50))
    assert pd.unservable[0] in plan.dropped


def test_a_fixed_iteration_count_is_deterministic() -> None:
    def run() -> list[float]:
        m = EventSimulator(generate("temporal", 4, 901), load("pyvrp:iters=30"), 901).run()
        return [m.completion_rate, m.energy_wh, m.decisions]

    first = run()
    assert first == run()


def test_options() -> None:
    policy = make_policy({"limit": "0.3", "cost": "time", "speed": "fast"})
    assert isinstance(policy, PyvrpPolicy)
    assert policy.pyvrp_config.limit_s == pytest.approx(0.3)
    assert policy.pyvrp_config.cost == "time"
    assert policy.config.speed == "fast"
    with pytest.raises(PolicyOptionError, match="unknown option"):
        load("pyvrp:charge=visits")
    with pytest.raises(PolicyOptionError, match="cost='money'"):
        load("pyvrp:cost=money")


def test_pyvrp_flies_with_the_same_speed_rule_as_ortools_by_default() -> None:
    # A fair comparison gives both solvers the same speed control: with cruise on every leg
    # (the old default) pyvrp lost 0.12 of temporal's completion to ortools' slack rule.
    from policies.baselines.ortools_policy import OrtoolsConfig

    policy = make_policy({})
    assert policy.config.speed == OrtoolsConfig().speed == "slack"
    assert make_policy({"speed": "cruise"}).config.speed == "cruise"
