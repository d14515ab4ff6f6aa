"""The shared routing instance: starts of busy vehicles, costs, windows, schedules, actions."""

from __future__ import annotations

import math

import pytest

from mock_vehicle.physics.charging import charge_time_s
from mock_vehicle.physics.leg import J_PER_WH
from mock_vehicle.scenarios.model import VehicleSpec
from policies.estimates import spec_costs
from policies.interface import (
    Charge,
    FleetArrays,
    FleetSnapshot,
    Hold,
    Serve,
    SpeedLevel,
    StationView,
    TaskView,
    VehicleStatus,
    VehicleView,
)
from policies.planning.margins import RoutingConfig
from policies.planning.routing import build_instance, first_action, schedule_route
from policies.planning.starts import Commitment

SPEC = VehicleSpec(battery_capacity_wh=60.0)
CAP_WH = 60.0


def station(sid: str, east: float, north: float, pads: int = 1) -> StationView:
    return StationView(sid, east, north, pads, 0, 0, 400.0, None, 0.8)


def vehicle(vid: str, east: float, north: float, **kw: object) -> VehicleView:
    fields: dict[str, object] = {
        "alt_m": 0.0,
        "soc": 0.9,
        "state_of_health": 1.0,
        "usable_capacity_wh": CAP_WH,
        "status": VehicleStatus.LANDED,
        "free": True,
    }
    fields.update(kw)
    return VehicleView(vid, east, north, **fields)  # type: ignore[arg-type]


def task(tid: str, east: float, north: float, release: float = 0.0, deadline: float = 3000.0) -> TaskView:
    return TaskView(tid, east, north, release, deadline, 60.0, 1)


def snapshot(
    vehicles: list[VehicleView], tasks: list[TaskView], stations: list[StationView], time_s: float = 100.0
) -> FleetSnapshot:
    return FleetSnapshot(
        time_s=time_s,
        fleet=FleetArrays.from_views(vehicles),
        tasks=tuple(tasks),
        stations=tuple(stations),
        spec=SPEC,
    )


def hand_made() -> FleetSnapshot:
    """Two stations, a free vehicle at the depot, one charging, one serving; three open tasks."""
    depot, far = station("depot", 0.0, 0.0), station("st1", 3000.0, 0.0)
    fleet = [
        vehicle("a", 0.0, 0.0, station_id="depot"),
        vehicle("b", 3000.0, 0.0, soc=0.4, status=VehicleStatus.CHARGING, free=False, station_id="st1"),
        vehicle(
            "c", 1000.0, 1000.0, alt_m=30.0, soc=0.7, status=VehicleStatus.SERVING, free=False, task_id="tc"
        ),
    ]
    tasks = [
        task("t1", 1000.0, 0.0),
        task("t2", 2000.0, 500.0, deadline=400.0),
        task("t3", 500.0, 1500.0),
        TaskView("tc", 1000.0, 1000.0, 0.0, 3000.0, 120.0, 1, assigned_to="c"),
    ]
    return snapshot(fleet, tasks, [depot, far])


def test_nodes_are_starts_open_unassigned_tasks_stations_then_end() -> None:
    inst = build_instance(hand_made())
    assert [s.vehicle_id for s in inst.starts] == ["a", "b", "c"]
    assert [t.id for t in inst.tasks] == ["t1", "t2", "t3"]  # tc is assigned: not in the plan
    assert list(inst.task_nodes) == [3, 4, 5]
    assert list(inst.station_nodes) == [6, 7]
    assert inst.end_node == 8 == inst.n_nodes - 1
    assert inst.node_of_task("t2") == 4


def test_busy_vehicles_enter_when_they_free_up() -> None:
    snap = hand_made()
    inst = build_instance(snap)
    a, b, c = inst.starts
    assert a.free
    assert (a.time_s, a.station_id) == (snap.time_s, "depot")
    # b charges at st1 to greedy's target, then starts there, landed, with that charge.
    target = RoutingConfig().charge_target_soc
    assert not b.free
    assert b.time_s == pytest.approx(
        snap.time_s + charge_time_s(0.4, target, CAP_WH, snap.stations[1].charger)
    )
    assert (b.east_m, b.north_m, b.alt_m, b.soc, b.station_id) == (3000.0, 0.0, 0.0, target, "st1")
    # c serves tc: without a record, the whole service is left; at the task, airborne.
    assert c.time_s == pytest.approx(snap.time_s + 120.0)
    assert (c.east_m, c.north_m) == (1000.0, 1000.0)
    assert c.alt_m > 0.0
    hover_j = 120.0 * spec_costs(SPEC).hover_w
    assert c.soc == pytest.approx(0.7 - hover_j / (CAP_WH * J_PER_WH))


def test_a_commitment_tells_when_a_service_ends() -> None:
    snap = hand_made()
    hint = Commitment(Serve("tc"), issued_s=0.0, free_at_s=snap.time_s + 30.0)
    inst = build_instance(snap, commitments={"c": hint})
    assert inst.starts[2].time_s == pytest.approx(snap.time_s + 30.0)


def test_costs_include_climb_service_and_the_way_home() -> None:
    inst = build_instance(hand_made())
    cfg, c = inst.config, spec_costs(SPEC)
    t1 = inst.node_of_task("t1")
    climb_s = c.cruise_alt_m / c.climb_rate_m_s
    leg_s = 1000.0 / c.cruise_airspeed_m_s  # no wind
    assert inst.travel_s[0, t1] == pytest.approx(leg_s * cfg.time_margin + climb_s)
    assert inst.energy_j[0, t1] == pytest.approx(
        (climb_s * c.climb_w + leg_s * c.cruise_w) * cfg.energy_margin
    )
    home_j = leg_s * c.cruise_w + c.landing_j  # t1 is 1 km from the depot, 2 km from st1
    service_j = 60.0 * c.hover_w
    assert inst.energy_j[t1, inst.end_node] == pytest.approx((service_j + home_j) * cfg.energy_margin)
    assert inst.energy_j[0, inst.end_node] == 0.0  # an empty route asks nothing
    assert inst.window_close_s[inst.node_of_task("t2")] == 400.0 - 60.0
    assert inst.energy_budget_j[0] == pytest.approx((0.9 - cfg.reserve_soc) * CAP_WH * J_PER_WH)


def test_schedule_route_checks_windows_and_energy() -> None:
    inst = build_instance(hand_made())
    t1, t2, t3 = (inst.node_of_task(x) for x in ("t1", "t2", "t3"))
    ok = schedule_route(inst, 0, [t1, t3])
    assert ok.feasible, ok.violations
    assert ok.arrival_s[0] == pytest.approx(inst.time_s + inst.travel_s[0, t1])
    assert ok.arrival_s[1] == pytest.approx(ok.arrival_s[0] + 60.0 + inst.travel_s[t1, t3])
    late = schedule_route(inst, 0, [t3, t2])
    assert not late.feasible
    assert "window" in late.violations[0]
    weak = build_instance(hand_made(), RoutingConfig(reserve_soc=0.8))
    short = schedule_route(weak, 0, [t1])
    assert not short.feasible
    assert any("energy" in v or "home" in v for v in short.violations)


def test_a_station_visit_refills_the_budget() -> None:
    low = [vehicle("a", 0.0, 0.0, soc=0.3, station_id="depot")]
    snap = snapshot(low, [task("t1", 2500.0, 2500.0), task("t2", 0.0, 2500.0)], [station("depot", 0.0, 0.0)])
    inst = build_instance(snap)
    t1, t2 = inst.node_of_task("t1"), inst.node_of_task("t2")
    depot = inst.station_nodes[0]
    assert not schedule_route(inst, 0, [t1, t2]).feasible
    charged = schedule_route(inst, 0, [depot, t1, t2])
    assert charged.feasible, charged.violations
    assert charged.energy_left_j[0] == inst.charge_budget_j[0]


def test_first_action_of_a_route() -> None:
    snap = hand_made()
    later = snapshot(
        list(snap.vehicles), [*snap.tasks, task("t9", 0.0, 100.0, release=500.0)], list(snap.stations)
    )
    inst = build_instance(later)
    assert first_action(inst, [inst.node_of_task("t1")], SpeedLevel.FAST) == Serve("t1", SpeedLevel.FAST)
    assert first_action(inst, [inst.node_of_task("t9")], SpeedLevel.CRUISE) == Hold(until_s=500.0)
    st1 = inst.station_nodes[1]
    assert first_action(inst, [st1], SpeedLevel.CRUISE) == Charge("st1", 0.85, SpeedLevel.CRUISE)
    assert first_action(inst, [], SpeedLevel.CRUISE) is None
    with pytest.raises(ValueError, match="neither a task nor a station"):
        first_action(inst, [inst.end_node], SpeedLevel.CRUISE)


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="speed"):
        RoutingConfig(speed=SpeedLevel.ECO)
    with pytest.raises(ValueError, match="reserve_soc"):
        RoutingConfig(reserve_soc=1.5)
    with pytest.raises(ValueError, match="margins"):
        RoutingConfig(energy_margin=0.5)


def test_unflyable_legs_are_infinite() -> None:
    gale = FleetSnapshot(
        time_s=0.0,
        fleet=FleetArrays.from_views([vehicle("a", 0.0, 0.0)]),
        tasks=(task("t1", -2000.0, 0.0),),
        stations=(station("depot", 0.0, 0.0),),
        spec=SPEC,
        wind_east_m_s=30.0,  # stronger than the maximum airspeed: nothing flies west
    )
    inst = build_instance(gale)
    assert math.isinf(inst.travel_s[0, inst.node_of_task("t1")])
    assert not schedule_route(inst, 0, [inst.node_of_task("t1")]).feasible
