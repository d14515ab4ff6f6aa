"""PX4's battery failsafe in both simulator engines: return home at the critical charge,
land in place at the emergency charge, no take-off below the low charge, stranded vehicles."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

import pytest

from mock_vehicle.physics import battery_drain_rate_w, forward_power_w, vertical_power_w
from mock_vehicle.physics.failsafe import (
    BatteryFailsafe,
    FailsafeConfigError,
    FailsafeResponse,
    LowBatteryAction,
)
from mock_vehicle.physics.leg import J_PER_WH
from mock_vehicle.px4.params import ParamTable, default_params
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
from policies.interface import Charge, FleetSnapshot, MacroAction, Serve, VehicleStatus
from policies.sim import EventSimulator, TickSimulator
from policies.sim.world import FleetWorld

Engine = type[EventSimulator] | type[TickSimulator]
ENGINES: list[Engine] = [EventSimulator, TickSimulator]
HOME = (100.0, 100.0)
# A big pack: PX4's 2 % between the critical and emergency levels then buys a return of ~1 km.
SPEC = VehicleSpec(battery_capacity_wh=200.0)
FS = BatteryFailsafe.px4_default()


class Once:
    """Acts once, at the first decision that sees a task (by default: serve it), then holds
    ever after; records every snapshot."""

    name = "once"

    def __init__(self, first: Callable[[FleetSnapshot], Mapping[str, MacroAction]] | None = None) -> None:
        self.first = first
        self.seen: list[FleetSnapshot] = []
        self.acted = False

    def reset(self, seed: int) -> None:
        self.seen.clear()
        self.acted = False

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        self.seen.append(snapshot)
        if self.acted or not snapshot.tasks:
            return {}
        self.acted = True
        if self.first is not None:
            return self.first(snapshot)
        return {v.id: Serve(snapshot.tasks[0].id) for v in snapshot.free_vehicles[:1]}


def one_vehicle(tasks: list[Task], soc: float, spec: VehicleSpec = SPEC) -> Scenario:
    return Scenario(
        name="failsafe",
        area=Area(width_m=5000.0, height_m=5000.0),
        fleet=Fleet(spec=spec, vehicles=[VehicleConfig(id="v0", east_m=HOME[0], north_m=HOME[1], soc=soc)]),
        stations=[Station(id="home", east_m=HOME[0], north_m=HOME[1], pads=1)],
        wind=Wind(),
        tasks=tasks,
        horizon_s=6000.0,
    )


def soc_per_s(power_w: float, spec: VehicleSpec = SPEC) -> float:
    return float(battery_drain_rate_w(power_w, spec.battery)) / (spec.battery_capacity_wh * J_PER_WH)


def cruise_soc_per_s(spec: VehicleSpec = SPEC) -> float:
    return soc_per_s(float(forward_power_w(spec.cruise_airspeed_m_s, spec.rotorcraft)), spec)


def climb_soc(spec: VehicleSpec = SPEC) -> float:
    """The charge a climb from the ground to cruise altitude costs."""
    rate = soc_per_s(float(vertical_power_w(spec.climb_rate_m_s, spec.rotorcraft)), spec)
    return spec.cruise_alt_m / spec.climb_rate_m_s * rate


def landing_soc(spec: VehicleSpec = SPEC) -> float:
    """The charge a landing from cruise altitude costs."""
    rate = soc_per_s(float(vertical_power_w(-spec.descent_rate_m_s, spec.rotorcraft)), spec)
    return spec.cruise_alt_m / spec.descent_rate_m_s * rate


def hover_task(east: float, service_s: float = 3000.0) -> Task:
    return Task(id="t", east_m=east, north_m=HOME[1], release_s=0.0, deadline_s=5000.0, service_s=service_s)


def test_px4_default_is_the_mock_airframes_parameters() -> None:
    table = ParamTable(default_params(15.0, 23.0, 1.5, 1.0))
    assert BatteryFailsafe.from_params(table) == BatteryFailsafe.px4_default()
    assert BatteryFailsafe.px4_default() == BatteryFailsafe(
        table["BAT_LOW_THR"],
        table["BAT_CRIT_THR"],
        table["BAT_EMERGEN_THR"],
        LowBatteryAction(int(table["COM_LOW_BAT_ACT"])),
        table["RTL_RETURN_ALT"],
    )


def test_failsafe_levels_follow_the_action() -> None:
    assert FS.next_response(None) == (FS.critical_soc, FailsafeResponse.RETURN)
    assert FS.next_response(FailsafeResponse.RETURN) == (FS.emergency_soc, FailsafeResponse.LAND)
    assert FS.next_response(FailsafeResponse.LAND) is None
    land = BatteryFailsafe(0.15, 0.07, 0.05, LowBatteryAction.LAND)
    assert land.next_response(None) == (0.07, FailsafeResponse.LAND)
    params = {"BAT_LOW_THR": 0.15, "BAT_CRIT_THR": 0.07, "BAT_EMERGEN_THR": 0.05, "RTL_RETURN_ALT": 30.0}
    warn = BatteryFailsafe.from_params({**params, "COM_LOW_BAT_ACT": 1.0})
    assert warn.action is LowBatteryAction.WARNING
    assert warn.next_response(None) is None
    assert not FS.can_arm(0.149)
    assert FS.can_arm(0.15)
    with pytest.raises(FailsafeConfigError):
        BatteryFailsafe(0.05, 0.07, 0.05, LowBatteryAction.LAND)


@pytest.mark.parametrize("engine", ENGINES)
def test_critical_charge_returns_home_lands_and_gives_the_task_back(engine: Engine) -> None:
    # Hovering on a long service 500 m out, the pack reaches 7 %: PX4 returns home and lands.
    policy = Once()
    sim = engine(one_vehicle([hover_task(HOME[0] + 500.0)], soc=0.3), policy, seed=0)
    m = sim.run()
    v = sim.vehicles[0]
    assert (v.east, v.north) == pytest.approx(HOME)
    assert v.alt == 0.0
    assert v.status is VehicleStatus.LANDED
    # The return (33 s across, 30 s down) costs less than the 2 % to the emergency level.
    back_soc = 500.0 / SPEC.cruise_airspeed_m_s * cruise_soc_per_s()
    assert v.soc == pytest.approx(FS.critical_soc - back_soc - landing_soc(), abs=1e-6)
    assert (sim.failsafe_returns, sim.failsafe_landings) == (1, 0)
    # The task went back to the pool (the daemon releases it) and, untaken, expired.
    assert (m.tasks_completed, m.tasks_failed, m.tasks_expired) == (0, 0, 1)
    after = [s for s in policy.seen if s.time_s > 0.0]
    assert after
    assert all(t.assigned_to is None for s in after for t in s.tasks)
    assert (m.vehicles_lost, m.vehicles_stranded) == (0, 0)


def _emergency_point(task_east: float) -> float:
    """Where a vehicle returning from a hover at `task_east` reaches the emergency level."""
    flown_m = (FS.critical_soc - FS.emergency_soc) / cruise_soc_per_s() * SPEC.cruise_airspeed_m_s
    return task_east - flown_m


@pytest.mark.parametrize("engine", ENGINES)
def test_emergency_charge_lands_in_place_and_strands_the_vehicle(engine: Engine) -> None:
    # 3 km out the return cannot make it: at 5 % PX4 lands where it is, in the field.
    task_east = HOME[0] + 3000.0
    late = Task(
        id="late", east_m=HOME[0], north_m=HOME[1], release_s=3000.0, deadline_s=5900.0, service_s=10.0
    )
    policy = Once()
    sim = engine(one_vehicle([hover_task(task_east), late], soc=0.5), policy, seed=0)
    m = sim.run()
    v = sim.vehicles[0]
    assert v.east == pytest.approx(_emergency_point(task_east), abs=1e-6)
    assert v.north == pytest.approx(HOME[1])
    assert v.alt == 0.0
    assert (sim.failsafe_returns, sim.failsafe_landings) == (1, 1)
    # Down in the field below the arming floor: stranded, lost, never offered again.
    assert v.soc < FS.low_soc
    assert v.status is VehicleStatus.LOST
    assert not v.free
    assert (m.vehicles_stranded, m.vehicles_lost) == (1, 1)
    # The late task's release asks nobody: the only vehicle is no longer free.
    assert max(s.time_s for s in policy.seen) < late.release_s
    assert m.tasks_completed == 0
    assert m.tasks_expired == 2  # both tasks, the released one and the late one


@pytest.mark.parametrize("engine", ENGINES)
def test_landed_in_the_field_below_the_low_level_is_stranded(engine: Engine) -> None:
    # A landed service 1 km out, reached with the pack just above the low level: the landing
    # takes it below, so once served it can neither fly nor charge.
    spec = VehicleSpec()
    landed = Task(
        id="field",
        east_m=HOME[0] + 1000.0,
        north_m=HOME[1],
        release_s=0.0,
        deadline_s=4000.0,
        service_s=60.0,
        service_mode="landed",
    )
    leg_soc = 1000.0 / spec.cruise_airspeed_m_s * cruise_soc_per_s(spec)
    flight_soc = climb_soc(spec) + leg_soc + landing_soc(spec)
    sim = engine(one_vehicle([landed], soc=FS.low_soc + flight_soc - 0.005, spec=spec), Once(), seed=0)
    m = sim.run()
    assert m.tasks_completed == 1  # the service itself ran, motors idle
    assert (m.vehicles_stranded, m.vehicles_lost) == (1, 1)
    assert sim.vehicles[0].status is VehicleStatus.LOST
    assert (sim.failsafe_returns, sim.failsafe_landings) == (0, 0)


@pytest.mark.parametrize("engine", ENGINES)
def test_below_the_low_level_a_landed_vehicle_cannot_take_off_but_charges(engine: Engine) -> None:
    # At its home station with 10 %: a Serve is refused (PX4 will not arm); a Charge there runs.
    tasks = [hover_task(HOME[0] + 500.0, service_s=30.0)]
    refused = engine(one_vehicle(tasks, soc=0.10), Once(), seed=0).run()
    assert refused.invalid_actions == 1
    assert refused.energy_wh == 0.0
    assert refused.tasks_completed == 0
    charged = engine(one_vehicle(tasks, soc=0.10), Once(lambda s: {"v0": Charge("home", 0.9)}), seed=0).run()
    assert charged.invalid_actions == 0
    assert charged.charges == 1
    assert (refused.vehicles_stranded, charged.vehicles_stranded) == (0, 0)


def test_without_the_failsafe_the_vehicle_hovers_on_until_the_task_is_done() -> None:
    # The switch the before/after measurement uses: failsafe=None is the simulator without it.
    sc = one_vehicle([hover_task(HOME[0] + 500.0, service_s=1000.0)], soc=0.3)
    sim = EventSimulator(sc, Once(), seed=0, failsafe=None)
    m = sim.run()
    assert m.tasks_completed == 1
    assert sim.vehicles[0].soc < FS.critical_soc
    assert (sim.failsafe_returns, sim.failsafe_landings) == (0, 0)


def _final_states(world: FleetWorld) -> list[tuple[float, float, float, float, VehicleStatus]]:
    return [(v.east, v.north, v.alt, v.soc, v.status) for v in world.vehicles]


@pytest.mark.parametrize("task_east", [HOME[0] + 500.0, HOME[0] + 3000.0])
def test_engines_agree_on_the_failsafe(task_east: float) -> None:
    sc = one_vehicle([hover_task(task_east)], soc=0.4)
    a = EventSimulator(sc, Once(), seed=0)
    b = TickSimulator(sc, Once(), seed=0, tick_s=1.0)
    ma, mb = a.run(), b.run()
    for (*xa, st_a), (*xb, st_b) in zip(_final_states(a), _final_states(b), strict=True):
        assert xb == pytest.approx(xa, abs=1e-6)
        assert st_a is st_b
    assert mb.energy_wh == pytest.approx(ma.energy_wh, rel=1e-9)
    assert (a.failsafe_returns, a.failsafe_landings) == (b.failsafe_returns, b.failsafe_landings)
    assert ma.vehicles_stranded == mb.vehicles_stranded


def test_engines_agree_on_failsafes_in_a_generated_episode_without_gusts() -> None:
    # Greedy plans to an 8 % reserve, so on multi_constraint some vehicles meet PX4's 7 %.
    base = generate("multi_constraint", 20, 0)
    sc = base.model_copy(update={"wind": Wind(mean_east_m_s=4.0, mean_north_m_s=-2.0)})
    a = EventSimulator(sc, GreedyPolicy(), seed=0)
    b = TickSimulator(sc, GreedyPolicy(), seed=0, tick_s=0.1)
    ma, mb = a.run(), b.run()
    assert a.failsafe_returns > 0
    assert (a.failsafe_returns, a.failsafe_landings) == (b.failsafe_returns, b.failsafe_landings)
    assert (ma.vehicles_stranded, ma.tasks_completed) == (mb.vehicles_stranded, mb.tasks_completed)
    assert mb.energy_wh == pytest.approx(ma.energy_wh, rel=0.002)
    assert math.isclose(mb.makespan_s, ma.makespan_s, rel_tol=0.002)


@pytest.mark.parametrize("engine", ENGINES)
def test_a_vehicle_reaching_the_critical_level_while_landing_at_a_pad_lands_on(engine: Engine) -> None:
    """The daemon lands at a pad in PX4's Land mode, which the battery failsafe does not turn
    into a return: crossing 7 % half-way down onto a pad 2.8 km from home, the vehicle lands
    there and charges — it does not climb back for home and strand on the way."""
    spec = VehicleSpec(battery_capacity_wh=80.0)
    pad_east = HOME[0] + 2800.0
    soc0 = (
        FS.critical_soc
        + climb_soc(spec)
        + 2800.0 / spec.cruise_airspeed_m_s * cruise_soc_per_s(spec)
        + 0.5 * landing_soc(spec)
    )
    assert soc0 > FS.low_soc  # it may take off
    scenario = one_vehicle([hover_task(HOME[0] + 100.0, service_s=10.0)], soc=soc0, spec=spec)
    scenario = scenario.model_copy(
        update={"stations": [*scenario.stations, Station(id="pad", east_m=pad_east, north_m=HOME[1], pads=1)]}
    )
    policy = Once(lambda snap: {v.id: Charge("pad", 0.5) for v in snap.free_vehicles})
    sim = engine(scenario, policy, seed=0)
    m = sim.run()
    v = sim.vehicles[0]
    assert (v.east, v.north) == pytest.approx((pad_east, HOME[1]), abs=1e-6)
    assert v.alt == 0.0
    assert sim.failsafe_returns == 0
    assert (m.vehicles_lost, m.vehicles_stranded) == (0, 0)
    assert v.soc > FS.critical_soc  # it charged there
