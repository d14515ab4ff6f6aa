"""`ga` / `ga-replan`: the DEAP genetic algorithm over the known tasks, its plan flown."""

from __future__ import annotations

import random
from collections.abc import Mapping
from dataclasses import replace

import numpy as np
import pytest

from mock_vehicle.scenarios import Scenario, generate, import_evrptw, parse_evrptw
from policies.baselines.ga import GaConfig, GaPolicy, decode, evolve, make_policy, plan_keys
from policies.baselines.oracle import scenario_snapshot
from policies.interface import FleetSnapshot, MacroAction, Serve
from policies.planning.routing import build_instance, schedule_route
from policies.registry import load
from policies.sim.event_sim import EventSimulator

SMALL = {"population": "8", "generations": "6", "replan_generations": "3"}


def _static(n: int, seed: int) -> Scenario:
    """A built-in scenario with every task released at t = 0 (the GA then plans them all)."""
    sc = generate("multi_constraint", n, seed)
    return sc.model_copy(update={"tasks": [t.model_copy(update={"release_s": 0.0}) for t in sc.tasks]})


class Recorder:
    """Wraps a policy; records every snapshot's open task ids and the actions returned."""

    def __init__(self, inner: GaPolicy) -> None:
        self.inner = inner
        self.name = inner.name
        self.log: list[tuple[set[str], dict[str, MacroAction]]] = []

    def reset(self, seed: int) -> None:
        self.inner.reset(seed)
        self.log.clear()

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        actions = dict(self.inner.decide(snapshot))
        free = {snapshot.fleet.ids[i] for i in np.flatnonzero(snapshot.fleet.free)}
        assert set(actions) <= free  # only free vehicles are told anything
        self.log.append(({t.id for t in snapshot.tasks if t.assigned_to is None}, actions))
        return actions


def test_registry_names_and_options() -> None:
    ga = load("ga:population=12,generations=3,seed=7")
    assert isinstance(ga, GaPolicy)
    assert ga.name == "ga"
    assert (ga.config.population, ga.config.generations, ga.config.seed, ga.config.replan) == (
        12,
        3,
        7,
        False,
    )
    replan = load("ga-replan")
    assert isinstance(replan, GaPolicy)
    assert replan.name == "ga-replan"
    assert replan.config.replan
    for bad, what in [
        ({"pop": "3"}, "unknown option"),
        ({"population": "1"}, "at least 2"),
        ({"generations": "-1"}, "at least 0"),
        ({"seed": "x"}, "not an integer"),
        ({"replan": "maybe"}, "not a boolean"),
    ]:
        with pytest.raises(ValueError, match=what):
            make_policy(bad)


@pytest.mark.parametrize("scenario", ["baseline", "temporal", "multi_constraint"])
@pytest.mark.parametrize("n", [3, 10])
@pytest.mark.parametrize("replan", ["false", "true"])
def test_valid_actions_and_one_vehicle_per_task(scenario: str, n: int, replan: str) -> None:
    policy = Recorder(make_policy({**SMALL, "replan": replan}))
    metrics = EventSimulator(generate(scenario, n, 100), policy, 100).run()
    assert metrics.invalid_actions == 0
    assert metrics.vehicles_lost == 0
    served_by: dict[str, str] = {}
    for open_ids, actions in policy.log:
        serves = [(vid, a.task_id) for vid, a in actions.items() if isinstance(a, Serve)]
        assert len({t for _, t in serves}) == len(serves)  # never one task to two vehicles at once
        for vid, task in serves:
            assert task in open_ids  # only open, unassigned tasks
            assert served_by.setdefault(task, vid) == vid  # nor to a second vehicle later
    if replan == "true":
        assert metrics.tasks_completed > 0


def test_plan_respects_windows_and_energy() -> None:
    snap = scenario_snapshot(_static(10, 3))
    inst = build_instance(snap, GaConfig().routing)
    best = evolve(inst, GaConfig(population=16), generations=15, rng_seed=1)
    assert best.served > 0
    assert best.served == sum(1 for r in best.routes for x in r if inst.is_task(x))
    for k, route in enumerate(best.routes):
        sched = schedule_route(inst, k, route)
        assert sched.feasible, sched.violations
    # Any individual decodes to feasible routes, whatever its keys.
    rng = random.Random(5)
    for _ in range(30):
        keys = [rng.uniform(0.0, inst.n_vehicles) for _ in inst.tasks]
        for k, route in enumerate(decode(inst, keys).routes):
            assert schedule_route(inst, k, route).feasible


def test_charging_rule_inserts_a_station_when_energy_stops_a_task() -> None:
    snap = scenario_snapshot(_static(3, 4))
    tired = replace(snap.fleet, soc=np.full(len(snap.fleet), 0.2))
    snap = FleetSnapshot(snap.time_s, tired, snap.tasks, snap.stations, snap.spec)
    inst = build_instance(snap, GaConfig().routing)
    best = evolve(inst, GaConfig(population=16), generations=10, rng_seed=2)
    assert any(inst.is_station(x) for r in best.routes for x in r)
    for k, route in enumerate(best.routes):
        assert schedule_route(inst, k, route).feasible


def test_evolution_keeps_the_greedy_seed_or_better() -> None:
    snap = scenario_snapshot(_static(10, 5))
    inst = build_instance(snap, GaConfig().routing)
    seed_only = evolve(inst, GaConfig(population=2), generations=0, rng_seed=0)
    evolved = evolve(inst, GaConfig(population=20), generations=20, rng_seed=0)
    assert (evolved.served, -evolved.energy_j) >= (seed_only.served, -seed_only.energy_j)


def test_reproducible_for_a_seed() -> None:
    scenario = generate("multi_constraint", 10, 101)

    def run(seed_option: int, episode_seed: int) -> tuple[float, float, list[str]]:
        policy = Recorder(make_policy({**SMALL, "replan": "true", "seed": str(seed_option)}))
        m = EventSimulator(scenario, policy, episode_seed).run()
        serves = [
            f"{v}:{a.task_id}" for _, acts in policy.log for v, a in acts.items() if isinstance(a, Serve)
        ]
        return m.completion_rate, m.energy_wh, serves

    assert run(3, 101) == run(3, 101)
    state = random.getstate()
    run(3, 101)
    assert random.getstate() == state  # the global random stream is left as it was


def test_warm_start_keys_reproduce_a_plan() -> None:
    snap = scenario_snapshot(_static(10, 6))
    inst = build_instance(snap, GaConfig().routing)
    best = evolve(inst, GaConfig(population=10), generations=5, rng_seed=3)
    ids = {k: [inst.task_of(x).id for x in r if inst.is_task(x)] for k, r in enumerate(best.routes)}
    keys = plan_keys(inst, ids)
    planned = [k for k in keys if k is not None]
    assert len(planned) == best.served
    filled = [k if k is not None else inst.n_vehicles - 1e-6 for k in keys]
    again = decode(inst, filled)
    for k, route in enumerate(best.routes):
        tasks = [x for x in route if inst.is_task(x)]
        assert [x for x in again.routes[k] if inst.is_task(x)][: len(tasks)] == tasks


def test_ga_flies_only_its_first_plan_and_ga_replan_takes_new_tasks() -> None:
    scenario = generate("temporal", 3, 102)
    once = Recorder(make_policy(SMALL))
    EventSimulator(scenario, once, 102).run()
    first_open = next(ids for ids, _ in once.log if ids)
    served_once = {a.task_id for _, acts in once.log for a in acts.values() if isinstance(a, Serve)}
    assert served_once <= first_open
    again = Recorder(make_policy({**SMALL, "replan": "true"}))
    EventSimulator(scenario, again, 102).run()
    served_again = {a.task_id for _, acts in again.log for a in acts.values() if isinstance(a, Serve)}
    assert served_again - first_open


HEADER = "StringID   Type  x   y   demand ReadyTime DueDate ServiceTime"


def test_static_evrptw_instance_is_planned_whole() -> None:
    """Release zero: every customer known at t = 0, the plan covers the instance."""
    rows = [f"C{i} c {10 + 8 * i} {30 + (i % 3) * 15} 10 0 900 10" for i in range(1, 8)]
    text = "\n".join(
        [
            HEADER,
            "D0 d 50 50 0 0 1000 0",
            "S0 f 50 50 0 0 1000 0",
            *rows,
            "",
            "Q Vehicle fuel tank capacity /200/",
            "C Vehicle load capacity /100/",
            "r fuel consumption rate /1.0/",
            "g inverse refueling rate /1.0/",
            "v average Velocity /1.0/",
            "",
        ]
    )
    scenario = import_evrptw(parse_evrptw(text), release="zero", n_vehicles=2)
    policy = make_policy({"population": "16", "generations": "20"})
    metrics = EventSimulator(scenario, policy, 0).run()
    assert policy.last is not None
    assert policy.last.served == 7
    assert metrics.tasks_completed == 7
