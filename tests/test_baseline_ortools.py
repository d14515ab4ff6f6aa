"""The OR-Tools rolling-horizon baseline: feasible plans, valid actions, options."""

from __future__ import annotations

from collections.abc import Mapping

import pytest
from test_baseline_routing import hand_made, snapshot, station, task, vehicle

from experiments.evrptw_bench import DATA_DIR
from mock_vehicle.scenarios import builtin_scenario_names, generate
from mock_vehicle.scenarios.evrptw import import_evrptw
from policies.baselines.ortools_policy import OrtoolsPolicy, make_policy, solve_instance
from policies.interface import FleetSnapshot, MacroAction, Serve, SpeedLevel
from policies.planning.routing import build_instance, schedule_route
from policies.sim.event_sim import EventSimulator


def test_the_plan_meets_windows_and_energy_and_serves_each_task_once() -> None:
    inst = build_instance(hand_made())
    plan = solve_instance(inst, limit_s=10.0, search="descent")  # the limit is a cap
    assert plan is not None
    visits = [x for r in plan.routes for x in r]
    assert len(visits) == len(set(visits))
    for k, route in enumerate(plan.routes):
        assert schedule_route(inst, k, route).feasible, (k, route)
    # t2 (deadline 400 s, 2 km out) is only reachable in time by the free vehicle a.
    t2 = inst.node_of_task("t2")
    assert t2 in plan.routes[0]
    assert set(visits) | set(plan.dropped) == set(inst.task_nodes)


def test_station_visits_let_a_low_vehicle_serve_what_one_charge_cannot() -> None:
    low = [vehicle("a", 0.0, 0.0, soc=0.3, station_id="depot")]
    far = [task("t1", 2500.0, 2500.0, deadline=9000.0), task("t2", 0.0, 2500.0, deadline=9000.0)]
    inst = build_instance(snapshot(low, far, [station("depot", 0.0, 0.0)]))
    without = solve_instance(inst, limit_s=10.0, search="descent")
    with_visits = solve_instance(inst, limit_s=10.0, station_copies=2, search="descent")
    assert without is not None
    assert with_visits is not None
    served = sum(1 for x in with_visits.routes[0] if inst.is_task(x))
    assert served > sum(1 for x in without.routes[0] if inst.is_task(x))
    assert any(inst.is_station(x) for x in with_visits.routes[0])
    assert schedule_route(inst, 0, with_visits.routes[0]).feasible


class Recorder:
    """Wraps a policy; checks every answer against the snapshot it answers."""

    def __init__(self, inner: OrtoolsPolicy) -> None:
        self.inner = inner
        self.name = inner.name
        self.problems: list[str] = []

    def reset(self, seed: int) -> None:
        self.inner.reset(seed)

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        actions = self.inner.decide(snapshot)
        free = {v.id for v in snapshot.free_vehicles}
        open_ids = {t.id for t in snapshot.tasks if t.assigned_to is None}
        served = [a.task_id for a in actions.values() if isinstance(a, Serve)]
        if len(served) != len(set(served)):
            self.problems.append(f"t={snapshot.time_s:.0f}: one task to two vehicles: {served}")
        if not set(served) <= open_ids:
            self.problems.append(f"t={snapshot.time_s:.0f}: serve of a task not open: {served}")
        if not set(actions) <= free:
            self.problems.append(f"t={snapshot.time_s:.0f}: action for a busy vehicle")
        return actions


@pytest.mark.slow
@pytest.mark.parametrize("scenario", builtin_scenario_names())
@pytest.mark.parametrize("options", [{"limit": "5"}, {"limit": "5", "speed": "slack", "charge": "visits"}])
def test_plays_every_scenario_without_invalid_actions(scenario: str, options: dict[str, str]) -> None:
    policy = Recorder(make_policy(options))
    metrics = EventSimulator(generate(scenario, 3, 7), policy, 7).run()
    assert policy.problems == []
    assert metrics.invalid_actions == 0
    assert metrics.vehicles_lost == 0
    assert metrics.tasks_completed > 0


def test_speed_options_choose_the_leg_speed() -> None:
    snap = hand_made()
    fast = make_policy({"speed": "fast", "limit": "5"}).decide(snap)
    assert fast["a"] == Serve(fast["a"].task_id, SpeedLevel.FAST)  # type: ignore[union-attr]
    # t2 closes at 340 s, ~2.1 km out: the route through it is tight, so its first leg is flown fast.
    slack = make_policy({"speed": "slack", "limit": "5", "fast_slack": "600"}).decide(snap)
    assert isinstance(slack["a"], Serve)
    assert slack["a"].speed is SpeedLevel.FAST
    cruise = make_policy({"speed": "cruise", "limit": "5"}).decide(snap)
    assert isinstance(cruise["a"], Serve)
    assert cruise["a"].speed is SpeedLevel.CRUISE


def test_no_resolve_when_nothing_changed() -> None:
    policy = make_policy({"limit": "5"})
    snap = hand_made()
    policy.decide(snap)
    policy.decide(snap)
    assert policy.solves == 1


def test_a_vehicle_freed_by_a_charge_is_planned_with_its_new_charge() -> None:
    # c206C5 with its one vehicle: three customers fit in the first trip, the other two need
    # the charge after it. The vehicle frees up again with the same open tasks and the same
    # free set as before the charge; a plan reused from before (no route: no energy) would
    # leave it idle until both deadlines passed (3 of 5 served, as the policy once did).
    scenario = import_evrptw(DATA_DIR / "c206C5.txt", n_vehicles=1, release="zero")
    policy = make_policy({})
    metrics = EventSimulator(scenario, policy, 0).run()
    assert metrics.charges >= 1
    assert metrics.tasks_completed == 5
    assert policy.solves >= 2


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"limt": "1"}, "unknown option"),
        ({"limit": "fast"}, "limit"),
        ({"limit": "0"}, "limit"),
        ({"speed": "warp"}, "speed"),
        ({"charge": "never"}, "charge"),
        ({"cost": "money"}, "cost"),
        ({"copies": "0"}, "copies"),
    ],
)
def test_bad_options_are_named(options: dict[str, str], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        make_policy(options)


def test_options_reach_the_config() -> None:
    cfg = make_policy(
        {
            "limit": "0.3",
            "search": "gls",
            "speed": "fast",
            "fast_slack": "90",
            "cost": "energy",
            "charge": "visits",
            "copies": "3",
            "reserve": "0.1",
            "energy_margin": "1.3",
            "time_margin": "1.1",
        }
    ).config
    assert (cfg.limit_s, cfg.search, cfg.speed, cfg.fast_slack_s, cfg.cost) == (
        0.3,
        "gls",
        "fast",
        90.0,
        "energy",
    )
    assert (cfg.charge, cfg.station_copies) == ("visits", 3)
    assert (cfg.routing.reserve_soc, cfg.routing.energy_margin, cfg.routing.time_margin) == (0.1, 1.3, 1.1)
    default = make_policy({}).config
    assert (default.limit_s, default.search, default.speed, default.charge) == (
        0.5,
        "descent",
        "slack",
        "rule",
    )
