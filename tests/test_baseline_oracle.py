"""The clairvoyant baseline and the simulator hook that shows it the episode."""

from __future__ import annotations

from collections.abc import Mapping

import pytest

from mock_vehicle.scenarios import generate
from mock_vehicle.scenarios.model import Scenario
from policies.baselines.oracle import make_policy, repair_route, scenario_snapshot
from policies.baselines.ortools_policy import RoutingModel
from policies.greedy import GreedyPolicy
from policies.interface import ClairvoyantPolicy, FleetSnapshot, MacroAction
from policies.planning.routing import build_instance, schedule_route
from policies.sim.event_sim import EventSimulator
from policies.sim.tick_sim import TickSimulator


class Spy(GreedyPolicy):
    """Greedy with a `plan_episode` that records when it is called."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[tuple[int, int]] = []  # (tasks shown, decisions so far)
        self.decisions = 0

    def plan_episode(self, scenario: Scenario) -> None:
        self.calls.append((len(scenario.tasks), self.decisions))

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        self.decisions += 1
        return super().decide(snapshot)


@pytest.mark.parametrize("engine", [EventSimulator, TickSimulator])
def test_the_hook_is_called_once_before_the_first_decision(engine: type[EventSimulator]) -> None:
    scenario = generate("baseline", 3, 5)
    spy = Spy()
    assert isinstance(spy, ClairvoyantPolicy)
    engine(scenario, spy, 5).run()
    assert spy.calls == [(len(scenario.tasks), 0)]
    assert spy.decisions > 0


def test_online_policies_are_not_clairvoyant() -> None:
    assert not isinstance(GreedyPolicy(), ClairvoyantPolicy)


def test_the_snapshot_of_a_scenario_holds_every_task() -> None:
    scenario = generate("multi_constraint", 3, 5)
    snap = scenario_snapshot(scenario)
    assert {t.id for t in snap.tasks} == {t.id for t in scenario.tasks}
    assert snap.fleet.free.all()
    assert set(snap.fleet.station_id) == {"depot"}


def test_the_one_shot_plan_is_feasible_and_leaves_only_after_release() -> None:
    scenario = generate("baseline", 3, 5)
    snap = scenario_snapshot(scenario)
    inst = build_instance(snap, tasks=snap.tasks)
    plan = RoutingModel(inst, "time", 2, depart_after_release=True).solve(3.0)
    assert plan is not None
    visits = [x for r in plan.routes for x in r if inst.is_task(x)]
    assert len(visits) == len(set(visits))
    assert len(visits) > len(inst.tasks) // 2
    for k, route in enumerate(plan.routes):
        kept = repair_route(inst, k, route)
        assert schedule_route(inst, k, kept).feasible
        # The model's arrival rule is the schedule's (leave no earlier than the release),
        # so repair drops (almost) nothing.
        assert len([x for x in kept if inst.is_task(x)]) >= len([x for x in route if inst.is_task(x)]) - 1


@pytest.mark.parametrize(
    "options",
    [{"method": "trips"}, {"method": "visits"}, {"method": "rolling", "replan_limit": "5"}],
)
def test_the_oracle_flies_its_plan_without_invalid_actions(options: dict[str, str]) -> None:
    policy = make_policy({"limit": "3", **options})  # a first solution comes well within it
    metrics = EventSimulator(generate("baseline", 3, 5), policy, 5).run()
    assert policy.planned is not None
    assert 0 < policy.planned.tasks_planned <= policy.planned.tasks_total == metrics.tasks_total
    assert metrics.invalid_actions == 0
    assert metrics.vehicles_lost == 0
    assert metrics.tasks_completed > 0


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"limits": "1"}, "unknown option"),
        ({"limit": "-1"}, "limit"),
        ({"method": "magic"}, "method"),
        ({"trip": "10"}, "trip"),
    ],
)
def test_bad_options_are_named(options: dict[str, str], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        make_policy(options)


def test_options_reach_the_config() -> None:
    cfg = make_policy(
        {
            "limit": "30",
            "method": "rolling",
            "trip": "600",
            "copies": "2",
            "replan_limit": "0.3",
            "lookahead": "120",
            "reserve": "0.1",
            "energy_margin": "1.3",
            "time_margin": "1.1",
        }
    ).config
    assert (cfg.limit_s, cfg.method, cfg.trip_s, cfg.station_copies) == (30.0, "rolling", 600.0, 2)
    assert (cfg.replan_limit_s, cfg.lookahead_s) == (0.3, 120.0)
    assert (cfg.routing.reserve_soc, cfg.routing.energy_margin, cfg.routing.time_margin) == (0.1, 1.3, 1.1)


@pytest.mark.parametrize("release", ["zero", "ready"])
def test_the_trip_plan_serves_tasks_released_at_the_start_and_tasks_released_long_after(release: str) -> None:
    # c101C5 (Schneider et al. 2014) with its best-known fleet of 2: "zero" releases all five at
    # t = 0, before the world's first epoch sees them; "ready" releases the first at 795 s,
    # more than half a 900 s trip after the start. Before the fix the trips served none of either.
    from experiments.evrptw_bench import instance_path, play_instance
    from mock_vehicle.scenarios import read_evrptw

    played = play_instance(read_evrptw(instance_path("c101C5")), "oracle:limit=2", release, 2, 0)  # type: ignore[arg-type]
    assert played.metrics.tasks_completed == 5
    assert played.metrics.vehicles_lost == 0
