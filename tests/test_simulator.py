"""The fleet simulators: determinism, task lifecycle, energy, charging queues, agreement."""

from __future__ import annotations

from collections.abc import Callable, Mapping

import pytest

from mock_vehicle.physics import battery_drain_rate_w, forward_power_w, vertical_power_w
from mock_vehicle.physics.leg import J_PER_WH
from mock_vehicle.scenarios import (
    Area,
    Fleet,
    Scenario,
    Station,
    Task,
    VehicleConfig,
    VehicleSpec,
    Wind,
    generate,
)
from policies.greedy import GreedyPolicy
from policies.interface import Charge, FleetSnapshot, Hold, MacroAction, Serve, VehicleStatus
from policies.sim import EventSimulator, FleetWorld, TickSimulator
from policies.sim.metrics import TIMING_FIELDS

Engine = type[EventSimulator] | type[TickSimulator]
ENGINES: list[Engine] = [EventSimulator, TickSimulator]


def tiny(
    tasks: list[Task],
    n_vehicles: int = 1,
    stations: list[Station] | None = None,
    wind: Wind | None = None,
    soc: float = 1.0,
    spec: VehicleSpec | None = None,
    horizon_s: float = 5000.0,
) -> Scenario:
    return Scenario(
        name="tiny",
        area=Area(width_m=5000.0, height_m=5000.0),
        fleet=Fleet(
            spec=spec or VehicleSpec(),
            vehicles=[
                VehicleConfig(id=f"v{i}", east_m=100.0, north_m=100.0, soc=soc) for i in range(n_vehicles)
            ],
        ),
        stations=stations or [Station(id="home", east_m=100.0, north_m=100.0, pads=2)],
        wind=wind or Wind(),
        tasks=tasks,
        horizon_s=horizon_s,
    )


def task(
    tid: str, east: float, north: float, release: float = 0.0, deadline: float = 4000.0, service: float = 60.0
) -> Task:
    return Task(id=tid, east_m=east, north_m=north, release_s=release, deadline_s=deadline, service_s=service)


class Scripted:
    """A policy from a function of the snapshot; records every snapshot it saw."""

    name = "scripted"

    def __init__(self, fn: Callable[[FleetSnapshot], Mapping[str, MacroAction]]) -> None:
        self.fn = fn
        self.seen: list[FleetSnapshot] = []

    def reset(self, seed: int) -> None:
        self.seen.clear()

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        self.seen.append(snapshot)
        return self.fn(snapshot)


def serve_first_open(snap: FleetSnapshot) -> dict[str, MacroAction]:
    free_tasks = [t.id for t in snap.tasks if t.assigned_to is None]
    out: dict[str, MacroAction] = {}
    for v in snap.free_vehicles:
        if free_tasks:
            out[v.id] = Serve(free_tasks.pop(0))
    return out


@pytest.mark.parametrize("engine", ENGINES)
def test_single_task_time_and_energy_match_the_physics(engine: Engine) -> None:
    spec = VehicleSpec()
    sc = tiny([task("t0", 1600.0, 100.0, service=60.0)], spec=spec)
    m = engine(sc, Scripted(serve_first_open), seed=0).run()
    climb_s = spec.cruise_alt_m / spec.climb_rate_m_s
    leg_s = 1500.0 / spec.cruise_airspeed_m_s
    assert m.tasks_completed == 1
    # The tick engine decides at tick boundaries only: within a tick of the exact time.
    tol = 1e-6 if engine is EventSimulator else 1.0
    assert m.makespan_s == pytest.approx(climb_s + leg_s + 60.0, abs=tol)
    bat = spec.battery
    rotor = spec.rotorcraft
    energy_j = (
        float(battery_drain_rate_w(vertical_power_w(spec.climb_rate_m_s, rotor), bat)) * climb_s
        + float(battery_drain_rate_w(forward_power_w(spec.cruise_airspeed_m_s, rotor), bat)) * leg_s
        + float(battery_drain_rate_w(rotor.hover_power_w, bat)) * 60.0
    )
    assert m.energy_wh == pytest.approx(energy_j / J_PER_WH, rel=1e-6)
    assert m.completion_rate == 1.0
    assert m.failure_rate == 0.0


@pytest.mark.parametrize("engine", ENGINES)
def test_same_seed_same_metrics_and_seeds_differ(engine: Engine) -> None:
    sc = generate("multi_constraint", 10, 4)
    a = engine(sc, GreedyPolicy(), seed=7).run()
    b = engine(sc, GreedyPolicy(), seed=7).run()
    c = engine(sc, GreedyPolicy(), seed=8).run()
    strip = set(TIMING_FIELDS)
    da = {k: v for k, v in a.as_dict().items() if k not in strip}
    db = {k: v for k, v in b.as_dict().items() if k not in strip}
    dc = {k: v for k, v in c.as_dict().items() if k not in strip}
    assert da == db
    assert da != dc  # gusts differ, so durations and energy differ


def test_different_scenario_seeds_give_different_episodes() -> None:
    a = EventSimulator(generate("temporal", 10, 1), GreedyPolicy(), seed=1).run()
    b = EventSimulator(generate("temporal", 10, 2), GreedyPolicy(), seed=2).run()
    assert (a.energy_wh, a.makespan_s) != (b.energy_wh, b.makespan_s)


@pytest.mark.parametrize("engine", ENGINES)
def test_holding_everyone_expires_every_task_and_spends_nothing(engine: Engine) -> None:
    sc = tiny(
        [task("a", 500.0, 500.0, deadline=600.0), task("b", 900.0, 900.0, release=100.0, deadline=900.0)]
    )
    m = engine(sc, Scripted(lambda s: {}), seed=0).run()
    assert m.tasks_expired == 2
    assert m.completion_rate == 0.0
    assert m.energy_wh == 0.0
    assert m.makespan_s == 0.0


@pytest.mark.parametrize("engine", ENGINES)
def test_one_task_never_goes_to_two_vehicles(engine: Engine) -> None:
    sc = tiny([task("only", 1000.0, 1000.0)], n_vehicles=2)

    def both_on_it(snap: FleetSnapshot) -> dict[str, MacroAction]:
        return {v.id: Serve("only") for v in snap.free_vehicles if snap.tasks}

    policy = Scripted(both_on_it)
    m = engine(sc, policy, seed=0).run()
    assert m.tasks_completed == 1
    assert m.invalid_actions >= 1
    for snap in policy.seen:
        assert sum(1 for tid in snap.fleet.task_id if tid == "only") <= 1


@pytest.mark.parametrize("engine", ENGINES)
def test_late_arrival_fails_the_task(engine: Engine) -> None:
    # 3 km at 15 m/s takes 200 s: a 150 s deadline cannot be met.
    sc = tiny([task("far", 3100.0, 100.0, deadline=150.0, service=10.0)])
    m = engine(sc, Scripted(serve_first_open), seed=0).run()
    assert m.tasks_failed == 1
    assert m.failure_rate == 1.0
    assert m.tasks_completed == 0


@pytest.mark.parametrize("engine", ENGINES)
def test_arriving_too_late_to_finish_service_fails_on_arrival(engine: Engine) -> None:
    # Arrives at 120 s; 200 s of service would end past the 300 s deadline: aborted on arrival.
    sc = tiny([task("t", 1600.0, 100.0, deadline=300.0, service=200.0)])
    m = engine(sc, Scripted(serve_first_open), seed=0).run()
    assert m.tasks_failed == 1
    assert m.end_time_s == pytest.approx(120.0, abs=1.0)  # failed at arrival, not at the deadline


@pytest.mark.parametrize("engine", ENGINES)
def test_battery_depletion_in_the_air_loses_the_vehicle_and_its_task(engine: Engine) -> None:
    # 5 % of a small pack cannot carry a 4 km leg. Without PX4's failsafe (which would
    # refuse to arm below 15 %, tests/test_sim_failsafe.py) the vehicle flies until empty.
    spec = VehicleSpec(battery_capacity_wh=20.0)
    sc = tiny([task("t", 4100.0, 4100.0)], soc=0.05, spec=spec)
    m = engine(sc, Scripted(serve_first_open), seed=0, failsafe=None).run()
    assert m.vehicles_lost == 1
    assert m.tasks_failed == 1
    usable_wh = 20.0 * 0.05
    assert m.energy_wh == pytest.approx(usable_wh, rel=1e-6)


@pytest.mark.parametrize("engine", ENGINES)
def test_a_full_station_queues_the_second_vehicle(engine: Engine) -> None:
    station = Station(id="pad", east_m=2000.0, north_m=100.0, pads=1, charge_power_w=100.0)
    home = Station(id="home", east_m=100.0, north_m=100.0, pads=2)
    # v2 stays home, so a task released while the others charge makes a decision epoch.
    sc = tiny(
        [task("late", 300.0, 300.0, release=600.0, deadline=4500.0)],
        n_vehicles=3,
        stations=[home, station],
        soc=0.5,
    )

    def go_charge(snap: FleetSnapshot) -> dict[str, MacroAction]:
        return {v.id: Charge("pad", 0.9) for v in snap.free_vehicles if v.id != "v2" and snap.time_s < 10}

    policy = Scripted(go_charge)
    engine(sc, policy, seed=0).run()
    # Both fly the same leg and arrive together: one charges, the other waits its turn.
    states = {(snap.fleet.status[0], snap.fleet.status[1]) for snap in policy.seen}
    queued_seen = any(VehicleStatus.QUEUED in pair for pair in states)
    charging_seen = any(VehicleStatus.CHARGING in pair for pair in states)
    assert charging_seen
    assert queued_seen
    station_views = [s for snap in policy.seen for s in snap.stations if s.id == "pad"]
    assert max(s.pads_busy for s in station_views) == 1
    assert max(s.queue_length for s in station_views) == 1


@pytest.mark.parametrize("engine", ENGINES)
def test_charging_restores_the_charge_and_frees_the_pad(engine: Engine) -> None:
    home = Station(id="home", east_m=100.0, north_m=100.0, pads=1, charge_power_w=400.0)
    sc = tiny([task("later", 600.0, 600.0, release=2000.0, deadline=4000.0)], stations=[home], soc=0.4)
    socs: list[float] = []

    def charge_then_serve(snap: FleetSnapshot) -> dict[str, MacroAction]:
        v = snap.free_vehicles[0]
        socs.append(v.soc)
        if v.soc < 0.9:
            return {v.id: Charge("home", 0.95)}
        return serve_first_open(snap)

    m = engine(sc, Scripted(charge_then_serve), seed=0).run()
    assert m.charges == 1
    assert max(socs) == pytest.approx(0.95, abs=1e-6)
    assert m.tasks_completed == 1


@pytest.mark.parametrize("engine", ENGINES)
def test_hold_until_wakes_the_vehicle(engine: Engine) -> None:
    sc = tiny([task("t", 500.0, 500.0, deadline=4000.0)])
    times: list[float] = []

    def wait_then_go(snap: FleetSnapshot) -> dict[str, MacroAction]:
        times.append(snap.time_s)
        if snap.time_s < 300.0:
            return {"v0": Hold(until_s=300.0)}
        return serve_first_open(snap)

    m = engine(sc, Scripted(wait_then_go), seed=0).run()
    assert 300.0 in times
    assert m.tasks_completed == 1
    assert m.makespan_s > 300.0


def test_snapshot_interpolates_a_vehicle_in_flight() -> None:
    sc = tiny([task("a", 3100.0, 100.0), task("b", 150.0, 150.0, release=100.0)], n_vehicles=2)
    policy = Scripted(serve_first_open)
    EventSimulator(sc, policy, seed=0).run()
    at_100 = next(s for s in policy.seen if s.time_s == pytest.approx(100.0))
    v0 = at_100.vehicle("v0")
    spec = sc.fleet.spec
    climb_s = spec.cruise_alt_m / spec.climb_rate_m_s
    expected_east = 100.0 + spec.cruise_airspeed_m_s * (100.0 - climb_s)
    assert v0.status is VehicleStatus.CRUISING
    assert not v0.free
    assert v0.east_m == pytest.approx(expected_east, rel=1e-9)
    assert v0.vel_east_m_s == pytest.approx(spec.cruise_airspeed_m_s)
    assert v0.soc < 1.0


@pytest.mark.parametrize("n", [10, 20, 30, 50])
def test_greedy_crashes_no_vehicle_in_multi_constraint(n: int) -> None:
    # Greedy's energy model keeps every pack above empty. It plans down to an 8 % reserve,
    # right on PX4's 7 % critical level, so the failsafe does take some vehicles home and
    # strands a few (counted in vehicles_lost): only the crashes are held to zero here.
    for seed in range(5):
        m = EventSimulator(generate("multi_constraint", n, seed), GreedyPolicy(), seed).run()
        assert m.vehicles_lost - m.vehicles_stranded == 0, f"N={n} seed={seed}"
        assert m.invalid_actions == 0
        assert m.completion_rate > 0.6


def test_event_and_fine_tick_agree_without_gusts() -> None:
    # Steady wind, no gusts: the engines differ only by tick quantisation, which a
    # 0.1 s tick makes small; the closed-form legs must then match the integration.
    base = generate("baseline", 10, 0)
    sc = base.model_copy(update={"wind": Wind(mean_east_m_s=2.0, mean_north_m_s=-1.0)})
    a = EventSimulator(sc, GreedyPolicy(), seed=0).run()
    b = TickSimulator(sc, GreedyPolicy(), seed=0, tick_s=0.1).run()
    assert a.tasks_completed == b.tasks_completed
    assert a.charges == b.charges
    assert b.energy_wh == pytest.approx(a.energy_wh, rel=0.002)
    assert b.makespan_s == pytest.approx(a.makespan_s, rel=0.002)


def test_tick_engine_rejects_a_bad_tick() -> None:
    with pytest.raises(ValueError, match="tick_s"):
        TickSimulator(tiny([]), GreedyPolicy(), seed=0, tick_s=0.0)


def test_world_is_abstract() -> None:
    with pytest.raises(TypeError):
        FleetWorld(tiny([]), GreedyPolicy(), 0)  # type: ignore[abstract]
