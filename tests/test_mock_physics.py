"""The mock vehicle's world, stepped directly: legs, charging, queues, failsafes, crashes.

These drive `MockVehicle.step` and `run_command` in-process (no sockets), so they
are deterministic and fast; the MAVLink side has its own tests.
"""

from __future__ import annotations

import math
import statistics

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.codec import MavlinkCodec
from mock_vehicle.geo import GeoOrigin
from mock_vehicle.physics import battery_drain_rate_w, fly_leg, forward_power_w, soc_after_charge
from mock_vehicle.physics.leg import J_PER_WH, sample_leg_duration_s
from mock_vehicle.px4 import streams
from mock_vehicle.px4.modes import Px4Mode
from mock_vehicle.px4.stations import StationRegistry
from mock_vehicle.px4.vehicle import LandedState, MockVehicle, VehicleSetup
from mock_vehicle.scenarios import Station, VehicleSpec, Wind

M = mavlink2
ORIGIN = GeoOrigin(47.397742, 8.545594, 488.0)
DT = 0.1


class CaptureTransport:
    """Stands in for the UDP transport: keeps what the vehicle sends."""

    remote = ("127.0.0.1", 9)

    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def send_bytes(self, data: bytes, addr: tuple[str, int]) -> None:
        self.sent.append(data)

    def messages(self) -> list[str]:
        codec = MavlinkCodec(255, 190)
        out: list[str] = []
        for d in self.sent:
            out.extend(m.get_type() for m in codec.decode(d))
        return out

    def statustexts(self) -> list[str]:
        codec = MavlinkCodec(255, 190)
        return [m.text for d in self.sent for m in codec.decode(d) if m.get_type() == "STATUSTEXT"]


def make(
    *,
    east: float = 0.0,
    north: float = 0.0,
    soc: float = 1.0,
    wind: Wind | None = None,
    seed: int = 0,
    stations: StationRegistry | None = None,
    sysid: int = 1,
) -> MockVehicle:
    setup = VehicleSetup(
        system_id=sysid,
        name=f"v{sysid}",
        spec=VehicleSpec(),
        origin=ORIGIN,
        start_east_m=east,
        start_north_m=north,
        soc=soc,
        wind=wind or Wind(),
        seed=seed,
    )
    return MockVehicle(setup, stations)


def run_until(v: MockVehicle, done: object, max_s: float = 3600.0) -> float:
    """Step until `done()` is true; returns the simulated time it took."""
    check = done if callable(done) else None
    if check is None:
        raise TypeError("done must be callable")
    t0 = v.sim_time_s
    while not check():
        v.step(DT)
        if v.sim_time_s - t0 > max_s:
            raise AssertionError("condition not reached in time")
    return v.sim_time_s - t0


def take_off(v: MockVehicle, alt_m: float) -> None:
    assert v.run_command(M.MAV_CMD_COMPONENT_ARM_DISARM, [1]) == M.MAV_RESULT_ACCEPTED
    assert v.run_command(M.MAV_CMD_NAV_TAKEOFF, z_m=ORIGIN.alt_m + alt_m) == M.MAV_RESULT_ACCEPTED
    run_until(v, lambda: v.mode is Px4Mode.HOLD and v.landed_state == LandedState.IN_AIR)
    assert v.up_m == pytest.approx(alt_m, abs=0.05)


def goto(v: MockVehicle, east: float, north: float, alt_m: float) -> int:
    lat, lon, _ = ORIGIN.to_geodetic(east, north)
    return v.run_command(
        M.MAV_CMD_DO_REPOSITION,
        [-1],
        lat_deg=lat,
        lon_deg=lon,
        z_m=alt_m,
        frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    )


def fly_leg_measured(v: MockVehicle, east: float) -> tuple[float, float]:
    """Duration (s) and energy (Wh) of a level leg from where v hovers to `east`."""
    e0 = v.energy_wh
    assert goto(v, east, v.north_m, v.up_m) == M.MAV_RESULT_ACCEPTED
    duration = run_until(v, lambda: math.hypot(east - v.east_m, v.north_m) <= 1.0)
    return duration, v.energy_wh - e0


def closed_form(distance_m: float, wind: Wind) -> tuple[float, float]:
    spec = VehicleSpec()
    leg = fly_leg(
        (0.0, 0.0), (distance_m, 0.0), spec.cruise_airspeed_m_s, (wind.mean_east_m_s, wind.mean_north_m_s)
    )
    drain_w = float(battery_drain_rate_w(leg.power_w, spec.battery))
    return leg.duration_s, drain_w * leg.duration_s / J_PER_WH


def test_a_leg_without_gusts_matches_the_closed_form() -> None:
    wind = Wind(mean_east_m_s=-4.0, mean_north_m_s=2.0)
    v = make(wind=wind)
    take_off(v, 30.0)
    duration, energy = fly_leg_measured(v, 2000.0)
    want_s, want_wh = closed_form(1999.0, wind)  # stops within the 1 m acceptance radius
    assert duration == pytest.approx(want_s, rel=0.005)
    assert energy == pytest.approx(want_wh, rel=0.005)


@pytest.mark.parametrize(
    "wind",
    [
        Wind(mean_east_m_s=-5.0, mean_north_m_s=1.0, gust_std_m_s=1.5, gust_time_constant_s=15.0),
        Wind(mean_east_m_s=0.0, mean_north_m_s=6.0, gust_std_m_s=2.0, gust_time_constant_s=15.0),
    ],
    ids=["headwind", "crosswind"],
)
def test_legs_in_gusts_match_the_fast_simulator_on_average(wind: Wind) -> None:
    # Winds and gusts like a multi_constraint episode's, on a 2 km leg. Gusts
    # lengthen legs on average in both models; the means must agree.
    durations, energies = [], []
    for seed in range(24):
        v = make(wind=wind, seed=seed)
        take_off(v, 30.0)
        d, e = fly_leg_measured(v, 2000.0)
        durations.append(d)
        energies.append(e)
    spec = VehicleSpec()
    rng = np.random.default_rng(0)
    fast = [
        sample_leg_duration_s(1999.0, 1.0, 0.0, spec.cruise_airspeed_m_s, wind.params, rng)
        for _ in range(4000)
    ]
    drain_w = float(battery_drain_rate_w(float(forward_power_w(spec.cruise_airspeed_m_s)), spec.battery))
    assert statistics.fmean(durations) == pytest.approx(statistics.fmean(fast), rel=0.02)
    assert statistics.fmean(energies) == pytest.approx(drain_w * statistics.fmean(fast) / J_PER_WH, rel=0.02)
    assert statistics.pstdev(durations) > 0.0  # the gusts really vary the legs


def test_charging_on_a_free_pad_follows_the_charger() -> None:
    station = Station(id="pad", east_m=100.0, north_m=100.0, pads=1, charge_power_w=400.0)
    v = make(east=100.0, north=100.0, soc=0.5, stations=StationRegistry([station]))
    for _ in range(600):
        v.step(DT)
    expected = soc_after_charge(0.5, 60.0, v.capacity_wh, station.charger)
    assert v.charging
    assert v.soc == pytest.approx(expected, rel=1e-6)


def test_a_full_station_makes_the_second_vehicle_wait_its_turn() -> None:
    station = Station(id="pad", east_m=0.0, north_m=0.0, pads=1, charge_power_w=2000.0)
    registry = StationRegistry([station])
    first = make(soc=0.6, stations=registry, sysid=1)
    second = make(soc=0.6, stations=registry, sysid=2)
    first.step(DT)
    second.step(DT)
    assert first.charging
    assert second.queued
    soc_waiting = second.soc
    while first.charging:
        first.step(DT)
        second.step(DT)
        if first.charging:
            assert second.soc == soc_waiting  # no charge while queued
    assert first.soc >= 0.99
    second.step(DT)
    assert second.charging
    assert second.soc > soc_waiting


def test_landing_on_the_home_station_starts_a_charge() -> None:
    station = Station(id="home", east_m=0.0, north_m=0.0, pads=2)
    v = make(stations=StationRegistry([station]))
    take_off(v, 20.0)
    assert goto(v, 400.0, 0.0, 20.0) == M.MAV_RESULT_ACCEPTED
    run_until(v, lambda: v.east_m > 398.9)
    assert v.run_command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_ACCEPTED
    run_until(v, lambda: not v.armed)
    v.step(DT)
    assert math.hypot(v.east_m, v.north_m) < 1.0
    assert v.charging


@pytest.mark.parametrize(("action", "expected"), [(3, Px4Mode.RTL), (2, Px4Mode.LAND)])
def test_critical_battery_triggers_the_configured_failsafe(action: int, expected: Px4Mode) -> None:
    v = make()
    capture = CaptureTransport()
    v._transport = capture  # type: ignore[assignment]
    v.params.set("COM_LOW_BAT_ACT", action)
    take_off(v, 20.0)
    assert goto(v, 300.0, 0.0, 20.0) == M.MAV_RESULT_ACCEPTED
    run_until(v, lambda: v.east_m > 298.9)
    v.set_soc(v.params["BAT_CRIT_THR"] - 0.005)
    v.step(DT)
    assert v.mode is expected
    assert any("Critical battery" in t for t in capture.statustexts())
    run_until(v, lambda: not v.airborne)
    assert not v.crashed


def test_low_battery_only_warns() -> None:
    v = make()
    capture = CaptureTransport()
    v._transport = capture  # type: ignore[assignment]
    take_off(v, 10.0)
    v.set_soc(v.params["BAT_LOW_THR"] - 0.01)
    v.step(DT)
    assert v.mode is Px4Mode.HOLD
    assert any("Low battery" in t for t in capture.statustexts())


def test_zero_charge_in_the_air_is_a_crash_and_the_vehicle_goes_silent() -> None:
    v = make()
    capture = CaptureTransport()
    v._transport = capture  # type: ignore[assignment]
    v.params.set("COM_LOW_BAT_ACT", 0)  # no failsafe: let it run dry
    take_off(v, 10.0)
    v.set_soc(0.002)
    run_until(v, lambda: v.crashed, max_s=120.0)
    assert not v.armed
    assert any("crashed" in t for t in capture.statustexts())
    sent = len(capture.sent)
    v.step(DT)
    v.statustext(M.MAV_SEVERITY_INFO, "anyone there?")
    v._send(streams.heartbeat(v))
    assert len(capture.sent) == sent  # silent


def test_arming_is_refused_below_the_low_threshold() -> None:
    v = make(soc=0.1)
    assert v.run_command(M.MAV_CMD_COMPONENT_ARM_DISARM, [1]) == M.MAV_RESULT_DENIED
    v.set_soc(0.5)
    assert v.run_command(M.MAV_CMD_COMPONENT_ARM_DISARM, [1]) == M.MAV_RESULT_ACCEPTED


def test_gps_loss_refuses_arming_and_stops_position_reports() -> None:
    v = make()
    v.faults.gps_loss = [(0.0, 100.0)]
    assert v.run_command(M.MAV_CMD_COMPONENT_ARM_DISARM, [1]) == M.MAV_RESULT_DENIED
    assert streams.build(v, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT) is None
    gps = streams.build(v, M.MAVLINK_MSG_ID_GPS_RAW_INT)
    assert gps is not None
    assert gps.fix_type == M.GPS_FIX_TYPE_NO_FIX


def test_battery_sag_drops_the_charge_at_its_time() -> None:
    v = make(soc=0.9)
    v.faults.battery_sag = [(5.0, 0.3)]
    run_until(v, lambda: v.sim_time_s >= 4.9)
    assert v.soc == pytest.approx(0.9)
    run_until(v, lambda: v.sim_time_s >= 5.1)
    assert v.soc == pytest.approx(0.6)
