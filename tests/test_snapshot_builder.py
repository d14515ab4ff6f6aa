"""The one snapshot builder (policies/snapshot.py): the world's snapshots through it are the
ones the world built itself before, field by field; what it derives for a station."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mock_vehicle.physics.charging import ChargerParams, charge_time_s, soc_after_charge
from mock_vehicle.scenarios import VehicleSpec, generate
from policies.greedy import GreedyPolicy
from policies.interface import FleetArrays, FleetSnapshot, StationView, TaskView, VehicleStatus
from policies.sim import EventSimulator, TickSimulator
from policies.sim.world import FleetWorld
from policies.snapshot import (
    PadCharge,
    SnapshotInputError,
    StationState,
    VehicleState,
    WindEstimate,
    build_snapshot,
    fleet_arrays,
    pad_free_at_s,
    snapshot_from_fleet,
)


def old_world_snapshot(world: FleetWorld, t: float) -> FleetSnapshot:
    """`FleetWorld.snapshot` as it was before the builder (kept here as the reference)."""
    vs = world.vehicles
    n = len(vs)
    east, north, alt, soc = world._fleet_now(t)
    station_ids = world.view.station_ids
    fleet = FleetArrays(
        ids=world.view.vehicle_ids,
        east_m=east,
        north_m=north,
        alt_m=alt,
        vel_east_m_s=np.fromiter((v.vel_e for v in vs), np.float64, n),
        vel_north_m_s=np.fromiter((v.vel_n for v in vs), np.float64, n),
        soc=soc,
        state_of_health=world.view.soh,
        usable_capacity_wh=world.view.cap_wh,
        free=np.fromiter((v.free for v in vs), np.bool_, n),
        status=tuple(v.status for v in vs),
        task_id=tuple(world.tasks[v.task].spec.id if v.task >= 0 else None for v in vs),
        station_id=tuple(station_ids[v.station] if v.station >= 0 else None for v in vs),
    )
    stations = tuple(
        StationView(
            s.spec.id,
            s.spec.east_m,
            s.spec.north_m,
            s.spec.pads,
            len(s.busy),
            len(s.queue),
            s.spec.charge_power_w,
            s.spec.swap_time_s,
            s.spec.cv_knee_soc,
            tuple(sorted(s.busy.values())),
        )
        for s in world.stations
    )
    return FleetSnapshot(
        time_s=t,
        fleet=fleet,
        tasks=tuple(task.view for task in world.open_tasks.values()),
        stations=stations,
        spec=world.spec,
        wind_east_m_s=world.wind_e,
        wind_north_m_s=world.wind_n,
        gust_std_m_s=world.wind.gust_std_m_s,
    )


ARRAY_FIELDS = (
    "east_m",
    "north_m",
    "alt_m",
    "vel_east_m_s",
    "vel_north_m_s",
    "soc",
    "state_of_health",
    "usable_capacity_wh",
    "free",
)


def assert_same_snapshot(new: FleetSnapshot, old: FleetSnapshot) -> None:
    assert new.time_s == old.time_s
    for name in ARRAY_FIELDS:
        a, b = getattr(new.fleet, name), getattr(old.fleet, name)
        assert a.dtype == b.dtype, name
        assert np.array_equal(a, b), name
    for name in ("ids", "status", "task_id", "station_id"):
        assert getattr(new.fleet, name) == getattr(old.fleet, name), name
    assert new.tasks == old.tasks
    assert new.stations == old.stations
    assert new.spec is old.spec
    wind_new = (new.wind_east_m_s, new.wind_north_m_s, new.gust_std_m_s)
    assert wind_new == (old.wind_east_m_s, old.wind_north_m_s, old.gust_std_m_s)


class CheckedEvent(EventSimulator):
    """Builds the old snapshot beside every new one and compares them at once."""

    checked = 0
    pads_seen = 0
    queues_seen = 0

    def snapshot(self, t: float) -> FleetSnapshot:
        new = super().snapshot(t)
        assert_same_snapshot(new, old_world_snapshot(self, t))
        CheckedEvent.checked += 1
        CheckedEvent.pads_seen += sum(1 for s in new.stations if s.pad_free_at_s)
        CheckedEvent.queues_seen += sum(1 for s in new.stations if s.queue_length)
        return new


class CheckedTick(TickSimulator):
    checked = 0

    def snapshot(self, t: float) -> FleetSnapshot:
        new = super().snapshot(t)
        assert_same_snapshot(new, old_world_snapshot(self, t))
        CheckedTick.checked += 1
        return new


@pytest.mark.parametrize(
    ("scenario", "n", "seed"), [("multi_constraint", 10, 1), ("multi_constraint", 20, 0)]
)
def test_world_snapshots_through_the_builder_equal_the_old_ones(scenario: str, n: int, seed: int) -> None:
    # Few pads on multi_constraint: vehicles charge, queue and wait for one.
    CheckedEvent.checked = CheckedEvent.pads_seen = CheckedEvent.queues_seen = 0
    CheckedEvent(generate(scenario, n, seed), GreedyPolicy(), seed).run()
    assert CheckedEvent.checked > 20
    assert CheckedEvent.pads_seen > 0
    assert CheckedEvent.queues_seen > 0


def test_tick_world_snapshots_through_the_builder_equal_the_old_ones() -> None:
    CheckedTick.checked = 0
    CheckedTick(generate("multi_constraint", 10, 2), GreedyPolicy(), 2).run()
    assert CheckedTick.checked > 20


# ---- the builder on its own ----

CHARGER = ChargerParams(charge_power_w=300.0, swap_time_s=None, cv_knee_soc=0.6)
SPEC = VehicleSpec()


def vehicle(vid: str, soc: float, status: VehicleStatus, charge: PadCharge | None = None) -> VehicleState:
    return VehicleState(
        vid,
        10.0,
        20.0,
        0.0,
        soc,
        0.9,
        50.0,
        status,
        status is VehicleStatus.LANDED,
        None,
        "s0",
        charge=charge,
    )


def test_station_fields_are_derived_from_its_vehicles_and_its_own_charger() -> None:
    fleet = [
        vehicle("a", 0.3, VehicleStatus.CHARGING, PadCharge(0.9)),
        vehicle("b", 0.5, VehicleStatus.CHARGING, PadCharge(0.85, started_s=40.0, soc_at_start=0.2)),
        vehicle("c", 0.2, VehicleStatus.QUEUED),
        vehicle("d", 0.8, VehicleStatus.LANDED),
    ]
    station = StationState("s0", 10.0, 20.0, 2, CHARGER, charging=("a", "b"), queued=("c",))
    snap = build_snapshot(100.0, fleet, [station], [], SPEC, WindEstimate(1.0, -2.0, 0.5))
    view = snap.station("s0")
    assert (view.pads, view.pads_busy, view.queue_length) == (2, 2, 1)
    # The knee is the station's own (0.6), not a literal 0.8.
    assert view.cv_knee_soc == 0.6
    assert view.charger == CHARGER
    a_end = 100.0 + charge_time_s(0.3, 0.9, 50.0, CHARGER)  # from its charge now
    b_end = 40.0 + charge_time_s(0.2, 0.85, 50.0, CHARGER)  # from when it got the pad
    assert view.pad_free_at_s == tuple(sorted((a_end, b_end)))
    assert (snap.wind_east_m_s, snap.wind_north_m_s, snap.gust_std_m_s) == (1.0, -2.0, 0.5)
    assert [v.id for v in snap.free_vehicles] == ["d"]


@pytest.mark.parametrize("after_s", [100.0, 600.0])  # below the knee (300 s), in the CV tail
def test_a_cc_cv_charge_ends_at_the_same_time_counted_from_its_start_or_from_now(after_s: float) -> None:
    start = PadCharge(0.95, started_s=0.0, soc_at_start=0.1)
    soc_then = soc_after_charge(0.1, after_s, 50.0, CHARGER)
    from_start = pad_free_at_s(start, soc_then, 50.0, CHARGER, after_s)
    from_now = pad_free_at_s(PadCharge(0.95), soc_then, 50.0, CHARGER, after_s)
    assert from_now == pytest.approx(from_start, rel=1e-9)


def test_a_swap_counts_from_its_start_when_known() -> None:
    swap = ChargerParams(swap_time_s=120.0)
    assert pad_free_at_s(PadCharge(0.95, 30.0, 0.2), 0.2, 50.0, swap, 100.0) == 150.0
    assert pad_free_at_s(PadCharge(0.95), 0.2, 50.0, swap, 100.0) == 220.0


def test_the_record_and_the_column_paths_agree() -> None:
    fleet = [
        vehicle("a", 0.3, VehicleStatus.CHARGING, PadCharge(0.9)),
        vehicle("b", 0.7, VehicleStatus.LANDED),
    ]
    station = StationState("s0", 10.0, 20.0, 1, CHARGER, charging=("a",))
    task = TaskView("t", 1.0, 2.0, 0.0, 100.0, 10.0, 1)
    a = build_snapshot(5.0, fleet, [station], [task], SPEC, WindEstimate())
    b = snapshot_from_fleet(
        5.0, fleet_arrays(fleet), {"a": PadCharge(0.9)}, [station], [task], SPEC, WindEstimate()
    )
    assert_same_snapshot(a, b)
    assert a.vehicle("a") == b.vehicle("a")
    assert math.isfinite(a.station("s0").pad_free_at_s[0])


def test_a_pad_vehicle_without_its_charge_or_outside_the_fleet_is_refused() -> None:
    fleet = [vehicle("a", 0.3, VehicleStatus.CHARGING)]
    no_charge = StationState("s0", 0.0, 0.0, 1, CHARGER, charging=("a",))
    with pytest.raises(SnapshotInputError, match="without a pad charge"):
        build_snapshot(0.0, fleet, [no_charge], [], SPEC, WindEstimate())
    stranger = StationState("s0", 0.0, 0.0, 1, CHARGER, charging=("zz",))
    with pytest.raises(SnapshotInputError, match="not in the fleet"):
        build_snapshot(0.0, fleet, [stranger], [], SPEC, WindEstimate())
