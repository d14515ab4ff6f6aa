"""The mock's flight record: what each vehicle actually flew, for tests to check a scheduler against."""

from __future__ import annotations

import asyncio
import itertools
import math
import threading

import pytest
from px4_support import DT, ORIGIN, CaptureTransport, run_until, take_off
from pymavlink.dialects.v20 import common as mavlink2

from mock_vehicle.px4.fleet import MockFleet
from mock_vehicle.px4.flight_record import TRACK_INTERVAL_S, FlightRecord, MissionItemFlown, TrackPoint
from mock_vehicle.px4.mission import StoredItem
from mock_vehicle.px4.modes import Px4Mode
from mock_vehicle.px4.stations import StationRegistry
from mock_vehicle.px4.vehicle import MockVehicle, VehicleSetup
from mock_vehicle.scenarios import VehicleSpec, generate
from mock_vehicle.scenarios.model import Station

MAV = mavlink2
STATION = Station(id="pad-a", east_m=400.0, north_m=0.0)


def _vehicle(*, soc: float = 1.0) -> MockVehicle:
    setup = VehicleSetup(1, "v1", VehicleSpec(), ORIGIN, soc=soc)
    v = MockVehicle(setup, StationRegistry([STATION]))
    v._transport = CaptureTransport()  # type: ignore[assignment]
    return v


def _waypoint(east_m: float, north_m: float, up_m: float, hold_s: float) -> StoredItem:
    lat, lon, _ = ORIGIN.to_geodetic(east_m, north_m, 0.0)
    return StoredItem(
        0,
        MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        MAV.MAV_CMD_NAV_WAYPOINT,
        0,
        1,
        hold_s,
        2.0,
        0.0,
        math.nan,
        round(lat * 1e7),
        round(lon * 1e7),
        up_m,
        0,
    )


def _fly_to(v: MockVehicle, east_m: float, north_m: float, up_m: float = 20.0) -> None:
    lat, lon, _ = ORIGIN.to_geodetic(east_m, north_m, 0.0)
    v.run_command(MAV.MAV_CMD_DO_REPOSITION, [-1], lat_deg=lat, lon_deg=lon, z_m=up_m, frame=3)
    run_until(v, lambda: math.hypot(v.east_m - east_m, v.north_m - north_m) <= 1.0 + 1e-6)  # its radius


def _land_and_disarm(v: MockVehicle) -> None:
    v.run_command(MAV.MAV_CMD_NAV_LAND)
    run_until(v, lambda: not v.armed)


def test_a_mission_upload_is_recorded_with_its_waypoints_in_the_local_frame() -> None:
    v = _vehicle()
    v.step(DT)
    v.missions.replace_items([_waypoint(120.0, -40.0, 25.0, 30.0)])
    (received,) = v.record.missions
    assert received.at_s == pytest.approx(v.sim_time_s)
    (item,) = received.items
    assert item.command == MAV.MAV_CMD_NAV_WAYPOINT
    assert (item.east_m, item.north_m, item.up_m, item.hold_s) == pytest.approx(
        (120.0, -40.0, 25.0, 30.0), abs=0.05
    )
    v.missions.replace_items([])  # a clear is a plan too: nothing to fly
    assert v.record.missions[-1].items == ()


def test_the_track_is_sampled_every_mission_second_and_on_every_change() -> None:
    v = _vehicle()
    take_off(v, 20.0)
    _fly_to(v, 300.0, 0.0)
    track = v.record.track
    assert all(b.at_s - a.at_s <= TRACK_INTERVAL_S + DT + 1e-9 for a, b in itertools.pairwise(track))
    states = [(p.mode, p.armed, p.airborne) for p in track]
    # Each change shows up in the sample of the step it happened in.
    assert states[0] == ("HOLD", False, False)
    assert ("HOLD", True, False) in states  # armed, not yet up
    assert ("TAKEOFF", True, False) in states  # the mode, then the climb
    assert ("TAKEOFF", True, True) in states
    first_up = next(p for p in track if p.airborne)
    assert first_up.at_s - next(p.at_s for p in track if p.mode == "TAKEOFF") <= DT + 1e-9
    last = track[-1]
    assert (last.east_m, last.up_m) == pytest.approx((v.east_m, 20.0), abs=TRACK_INTERVAL_S * 16.0)


def test_time_within_measures_the_hold_at_a_waypoint_to_its_edges() -> None:
    v = _vehicle()
    v.missions.replace_items([_waypoint(250.0, 100.0, 20.0, 30.0), _waypoint(0.0, 0.0, 20.0, 0.0)])
    assert v.run_command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, [1]) == MAV.MAV_RESULT_ACCEPTED
    assert v.run_command(MAV.MAV_CMD_MISSION_START) == MAV.MAV_RESULT_ACCEPTED
    run_until(v, lambda: v.mission_state == MAV.MISSION_STATE_COMPLETE)
    rec = v.record
    stay = rec.time_within_s(250.0, 100.0, 8.0)
    # Held 30 s within the 2 m acceptance radius; inside 8 m a little longer (coming and going).
    assert 30.0 <= stay <= 33.0
    assert rec.time_within_s(250.0, 100.0, 8.0, airborne=False) == pytest.approx(stay)
    assert rec.visited(250.0, 100.0, 8.0)
    assert not rec.visited(250.0, -100.0, 8.0)
    assert rec.time_within_s(250.0, -100.0, 8.0) == 0.0


def test_time_on_the_ground_counts_only_when_asked_for() -> None:
    v = _vehicle()
    run_until(v, lambda: v.sim_time_s >= 10.0)
    assert v.record.time_within_s(0.0, 0.0, 1.0) == 0.0
    assert v.record.time_within_s(0.0, 0.0, 1.0, airborne=False) == pytest.approx(10.0, abs=TRACK_INTERVAL_S)


def test_each_touchdown_is_a_landing_with_the_station_under_it() -> None:
    v = _vehicle()
    take_off(v, 20.0)
    _fly_to(v, 150.0, 60.0)
    _land_and_disarm(v)
    take_off(v, 20.0)
    _fly_to(v, STATION.east_m + 2.0, STATION.north_m)
    _land_and_disarm(v)
    field, pad = v.record.landings
    assert (field.east_m, field.north_m, field.station_id) == pytest.approx((150.0, 60.0, None), abs=1.0)
    assert pad.station_id == "pad-a"
    assert 0.0 < pad.soc < field.soc < 1.0
    assert field.at_s < pad.at_s


def test_down_in_a_field_below_the_arming_floor_is_stranded() -> None:
    v = _vehicle(soc=0.5)
    take_off(v, 20.0)
    _fly_to(v, 150.0, 60.0)
    v.set_soc(v.params["BAT_LOW_THR"] - 0.02)  # low, not yet critical: no failsafe of its own
    v.step(DT)
    assert not v.record.stranded  # still in the air
    _land_and_disarm(v)
    v.step(DT)
    assert v.record.stranded
    assert v.arm(True, False) == MAV.MAV_RESULT_DENIED  # the reason: it cannot leave by itself
    assert not v.record.crashed


@pytest.mark.parametrize("case", ["above the floor", "on a station", "still armed"])
def test_down_is_not_stranded_when_it_can_still_leave(case: str) -> None:
    v = _vehicle(soc=0.5)
    take_off(v, 20.0)
    _fly_to(v, STATION.east_m if case == "on a station" else 150.0, 0.0)
    if case != "above the floor":
        v.set_soc(v.params["BAT_LOW_THR"] - 0.02)
    v.step(DT)
    if case == "still armed":
        v.run_command(MAV.MAV_CMD_NAV_LAND)
        run_until(v, lambda: not v.airborne)
        assert v.armed
    else:
        _land_and_disarm(v)
        v.step(DT)
    assert not v.record.stranded


def test_a_crash_is_recorded_apart_from_stranded() -> None:
    v = _vehicle()
    take_off(v, 20.0)
    v.set_soc(0.0)
    v.step(DT)
    assert v.crashed
    (crash,) = v.record.crashes
    assert crash.up_m == pytest.approx(20.0)
    assert crash.why == "battery depleted in the air"
    assert v.record.crashed
    assert not v.record.stranded


def test_the_fleet_gives_every_record_by_system_id_readable_from_another_thread_after_it_stopped() -> None:
    scenario = generate("baseline", 2, 0)
    first, second = scenario.fleet.vehicles
    # The second starts in a field, below its arming floor: stranded from the start.
    second = second.model_copy(update={"east_m": second.east_m + 500.0, "soc": 0.1})
    fleet_spec = scenario.fleet.model_copy(update={"vehicles": [first, second]})
    scenario = scenario.model_copy(update={"fleet": fleet_spec})
    records: dict[int, FlightRecord] = {}
    stranded: list[int] = []

    async def fly() -> None:
        async with MockFleet(scenario, ("127.0.0.1", 9), speedup=50.0, base_sysid=7) as fleet:
            await asyncio.sleep(0.3)
            records.update(fleet.records())
            stranded.extend(fleet.stranded())

    thread = threading.Thread(target=asyncio.run, args=(fly(),))
    thread.start()
    thread.join(10.0)
    assert set(records) == {7, 8}
    assert stranded == [8]
    assert records[8].stranded
    assert not records[7].stranded
    track = records[7].track
    assert isinstance(track[-1], TrackPoint)
    assert track[-1].at_s >= 10.0  # 0.3 s at 50×: it kept sampling while it ran
    assert all(isinstance(i, MissionItemFlown) for m in records[7].missions for i in m.items)
    last = records[7].last
    assert last is not None
    assert last.mode == Px4Mode.HOLD.name
