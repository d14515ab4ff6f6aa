"""The mock streams what PX4 streams unrequested, at PX4's rates, with values its physics agree with."""

from __future__ import annotations

import itertools
import math
import time

import pytest
from px4_support import DT, ORIGIN, Gcs, gcs, make_vehicle, run_until, take_off
from vehicle_thread import VehicleThread

from mavlink_bridge.codec import MavMessage
from mock_vehicle.px4 import streams
from mock_vehicle.px4.modes import Px4Mode
from mock_vehicle.px4.streams import (
    FLOOR_HZ,
    LINK_WALL_BUDGET_HZ,
    MAX_STREAM_HZ,
    RATES_HZ,
    StreamMode,
    StreamSchedule,
    allocate_wall_hz,
    default_rates_hz,
)
from mock_vehicle.px4.vehicle import MockVehicle, VehicleSetup
from mock_vehicle.scenarios import VehicleSpec, Wind

M = streams.M
NORMAL_UNREQUESTED = {
    "HEARTBEAT",
    "SYS_STATUS",
    "EXTENDED_SYS_STATE",
    "HOME_POSITION",
    "LOCAL_POSITION_NED",
    "GLOBAL_POSITION_INT",
    "GPS_RAW_INT",
    "GPS_GLOBAL_ORIGIN",
    "ATTITUDE",
    "ATTITUDE_QUATERNION",
    "ALTITUDE",
    "SCALED_PRESSURE",
    "VFR_HUD",
    "BATTERY_STATUS",
    "WIND_COV",
}
ONBOARD_ONLY = {"ODOMETRY", "HIGHRES_IMU"}


def _setup(port: int, mode: StreamMode) -> VehicleSetup:
    return VehicleSetup(1, "v1", VehicleSpec(), ORIGIN, gcs=("127.0.0.1", port), stream_mode=mode)


def _heard(g: Gcs, mode: StreamMode, wanted: set[str]) -> tuple[set[str], set[str]]:
    """The types of `wanted` heard (within the issue's 6 s), and every type the vehicle streamed."""
    with VehicleThread(_setup(g.port, mode)) as vt:
        seen = g.seen_types(wanted, timeout_s=6.0)
        sent = vt.call(lambda: set(vt.vehicle.counters.telemetry_sent))
        vt.assert_healthy()
    names = {
        msg_id: name[len("MAVLINK_MSG_ID_") :]
        for name, msg_id in vars(M).items()
        if name.startswith("MAVLINK_MSG_ID_")
    }
    return seen, {names[i] for i in sent}


def test_a_gcs_link_hears_pxs_normal_mode_streams_within_6_s_and_no_onboard_ones() -> None:
    with gcs() as g:
        seen, streamed = _heard(g, StreamMode.NORMAL, NORMAL_UNREQUESTED)
    assert seen == NORMAL_UNREQUESTED
    assert not streamed & ONBOARD_ONLY  # ODOMETRY and HIGHRES_IMU only on request, as on PX4's GCS link


def test_an_onboard_link_also_streams_odometry_and_highres_imu() -> None:
    with gcs() as g:
        seen, _ = _heard(g, StreamMode.ONBOARD, ONBOARD_ONLY | {"HOME_POSITION", "LOCAL_POSITION_NED"})
    assert seen == ONBOARD_ONLY | {"HOME_POSITION", "LOCAL_POSITION_NED"}


def _count_sent(schedule: StreamSchedule, seconds: float, step_s: float = 0.001) -> dict[int, int]:
    counts: dict[int, int] = {}
    schedule.start(0.0)
    for i in range(round(seconds / step_s)):
        for msg_id in schedule.due(i * step_s)[0]:
            counts[msg_id] = counts.get(msg_id, 0) + 1
    return counts


@pytest.mark.parametrize("mode", list(StreamMode))
def test_each_stream_goes_at_its_px4_rate(mode: StreamMode) -> None:
    schedule = StreamSchedule(mode)
    counts = _count_sent(schedule, 20.0)
    for msg_id, hz in schedule.rates_hz.items():
        assert abs(counts[msg_id] - hz * 20.0) <= 1.0, msg_id
    normal = RATES_HZ[StreamMode.NORMAL]
    assert normal[M.MAVLINK_MSG_ID_HOME_POSITION] == 0.5  # as the issue measured on PX4
    assert normal[M.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == 1.0


def test_set_message_interval_changes_restores_and_stops_a_stream() -> None:
    schedule = StreamSchedule(StreamMode.NORMAL)
    home = M.MAVLINK_MSG_ID_HOME_POSITION
    schedule.set_interval(home, 100_000, 0.0)  # 10 Hz
    assert _count_sent(schedule, 2.0)[home] in (20, 21)
    schedule.set_interval(home, math.nan, 0.0)  # unset: PX4's default
    assert schedule.rates_hz[home] == 0.5
    schedule.set_interval(home, -1, 0.0)
    assert home not in _count_sent(schedule, 5.0)


def _msg(v: MockVehicle, msg_id: int) -> MavMessage:
    m = streams.build(v, msg_id)
    assert m is not None
    return m


def _fly_east_until_moving(v: MockVehicle) -> None:
    take_off(v, 20.0)
    east0 = v.east_m
    lat, lon, _ = ORIGIN.to_geodetic(east0 + 2000.0, v.north_m)
    v.run_command(M.MAV_CMD_DO_REPOSITION, [-1], lat_deg=lat, lon_deg=lon, z_m=20.0, frame=3)
    run_until(v, lambda: v.east_m > east0 + 50.0)


def test_forward_flight_pitches_nose_down_along_the_track_and_positions_agree() -> None:
    v, _ = make_vehicle(east=300.0, north=-200.0)
    _fly_east_until_moving(v)
    att = _msg(v, M.MAVLINK_MSG_ID_ATTITUDE)
    assert att.pitch < -math.radians(2)  # drag balanced by tilting the thrust forward
    assert abs(att.roll) < 1e-6
    assert att.yaw == pytest.approx(math.pi / 2, abs=1e-3)  # facing east
    q = _msg(v, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION)
    w, x, y, z = q.q1, q.q2, q.q3, q.q4
    assert math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)) == pytest.approx(att.yaw, abs=1e-5)
    assert math.asin(2 * (w * y - z * x)) == pytest.approx(att.pitch, abs=1e-5)
    local = _msg(v, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
    # The local frame starts where the vehicle booted (PX4's EKF origin), not at the scenario origin.
    assert (local.x, local.y, local.z) == pytest.approx(
        (v.north_m + 200.0, v.east_m - 300.0, -v.up_m), abs=1e-3
    )
    assert local.vy == pytest.approx(v.vel_east_m_s, abs=1e-6)
    hud = _msg(v, M.MAVLINK_MSG_ID_VFR_HUD)
    assert hud.airspeed == pytest.approx(hud.groundspeed, rel=1e-3)  # calm air
    assert hud.heading == 90
    odo = _msg(v, M.MAVLINK_MSG_ID_ODOMETRY)
    assert odo.vx == pytest.approx(math.hypot(v.vel_east_m_s, v.vel_north_m_s), rel=0.01)  # body forward
    assert abs(odo.vy) < 0.05


def test_hovering_in_wind_leans_into_it_and_wind_cov_reports_the_wind() -> None:
    v, _ = make_vehicle(wind=Wind(mean_east_m_s=6.0))  # blowing toward the east
    take_off(v, 20.0)
    v.step(DT)
    att = _msg(v, M.MAVLINK_MSG_ID_ATTITUDE)  # facing north, the air comes from the west: lean left
    assert att.roll < -math.radians(0.5)
    assert abs(att.pitch) < 1e-6
    hud = _msg(v, M.MAVLINK_MSG_ID_VFR_HUD)
    assert (hud.airspeed, hud.groundspeed) == pytest.approx((6.0, 0.0), abs=1e-6)
    wind = _msg(v, M.MAVLINK_MSG_ID_WIND_COV)
    assert (wind.wind_x, wind.wind_y, wind.wind_z) == pytest.approx((0.0, 6.0, 0.0), abs=1e-6)  # N, E, D
    assert wind.wind_alt == pytest.approx(ORIGIN.alt_m + 20.0, abs=0.1)


def test_wind_cov_carries_the_gust_the_vehicle_flies_in() -> None:
    v, _ = make_vehicle(wind=Wind(mean_north_m_s=-3.0, gust_std_m_s=2.0))
    readings = set()
    for _ in range(20):
        v.step(1.0)
        north, east = v.wind_ne_m_s()
        wind = _msg(v, M.MAVLINK_MSG_ID_WIND_COV)
        assert (wind.wind_x, wind.wind_y) == pytest.approx((north, east), abs=1e-5)
        assert wind.var_horiz == pytest.approx(4.0)
        readings.add(round(wind.wind_x, 3))
    assert len(readings) > 10  # it moves with the gust


def test_barometer_and_imu_read_the_standard_atmosphere_and_the_thrust() -> None:
    v, _ = make_vehicle()
    ground = _msg(v, M.MAVLINK_MSG_ID_SCALED_PRESSURE)
    assert ground.press_abs == pytest.approx(956.0, abs=0.3)  # ISA at 488 m (954.6 hPa at 500 m)
    assert ground.temperature == pytest.approx(1183, abs=2)  # 11.8 °C
    imu = _msg(v, M.MAVLINK_MSG_ID_HIGHRES_IMU)
    assert imu.zacc == pytest.approx(-9.80665, abs=1e-3)
    assert imu.xmag > 0.0  # facing north: the field's north component is forward
    take_off(v, 100.0)
    up = _msg(v, M.MAVLINK_MSG_ID_SCALED_PRESSURE)
    assert ground.press_abs - up.press_abs == pytest.approx(11.2, abs=0.5)  # about 1 hPa per 9 m
    alt = _msg(v, M.MAVLINK_MSG_ID_ALTITUDE)
    assert (alt.altitude_amsl, alt.altitude_relative) == pytest.approx((588.0, 100.0), abs=0.1)


def test_heading_is_never_unknown_and_holds_the_last_track_when_still() -> None:
    v, _ = make_vehicle()
    assert _msg(v, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT).hdg == 0  # north at boot, not 65535
    _fly_east_until_moving(v)
    v.run_command(M.MAV_CMD_NAV_LOITER_UNLIM)
    v.step(DT)
    assert (v.vel_east_m_s, v.vel_north_m_s) == (0.0, 0.0)
    assert _msg(v, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT).hdg == 9000
    assert _msg(v, M.MAVLINK_MSG_ID_GPS_RAW_INT).cog == 9000


def test_home_position_and_origin_are_where_the_vehicle_booted() -> None:
    v, _ = make_vehicle(east=120.0, north=40.0)
    home = _msg(v, M.MAVLINK_MSG_ID_HOME_POSITION)
    origin = _msg(v, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
    lat, lon, alt = ORIGIN.to_geodetic(120.0, 40.0)
    assert (home.latitude, home.longitude, home.altitude) == (round(lat * 1e7), round(lon * 1e7), 488000)
    assert (origin.latitude, origin.longitude) == (home.latitude, home.longitude)
    assert (home.x, home.y, home.z) == (0.0, 0.0, 0.0)


def test_statustext_on_arming_takeoff_landing_disarm_and_failsafe() -> None:
    v, capture = make_vehicle()
    take_off(v, 15.0)
    v.run_command(M.MAV_CMD_NAV_LAND)
    run_until(v, lambda: not v.armed)  # lands, then auto-disarms
    texts = capture.statustexts()
    for expected in (
        "Armed by external command",
        "Takeoff to 15.0 meters above home",
        "Takeoff detected",
        "Landing at current position",
        "Landing detected",
        "Disarmed by landing",
    ):
        assert expected in texts
    assert (
        texts.index("Armed by external command")
        < texts.index("Takeoff detected")
        < texts.index("Landing detected")
    )

    take_off(v, 15.0)
    v.set_soc(v.params["BAT_CRIT_THR"] - 0.001)
    v.step(DT)
    assert "Failsafe activated: returning to launch" in capture.statustexts()
    assert v.mode is Px4Mode.RTL
    severities = {m.text: m.severity for m in capture.of_type("STATUSTEXT")}
    assert severities["Failsafe activated: returning to launch"] == M.MAV_SEVERITY_CRITICAL


# ---- rates in mission time under --speedup, within the link's wall-clock budget ----

_TIER_1 = (M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_BATTERY_STATUS, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
_TIER_2 = (M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_MISSION_CURRENT, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE)


@pytest.mark.parametrize("mode", list(StreamMode))
def test_at_speedup_1_every_stream_keeps_its_px4_rate(mode: StreamMode) -> None:
    rates = default_rates_hz(mode)
    assert allocate_wall_hz(rates, 1.0) == rates
    assert StreamSchedule(mode, speedup=1.0).wall_hz == rates


def test_below_the_budget_each_stream_goes_speedup_times_faster_in_wall_time() -> None:
    schedule = StreamSchedule(StreamMode.NORMAL, speedup=3.0)
    assert sum(schedule.rates_hz.values()) * 3.0 <= LINK_WALL_BUDGET_HZ  # the budget does not bite
    counts = _count_sent(schedule, 10.0)
    for msg_id, hz in schedule.rates_hz.items():
        assert abs(counts[msg_id] - hz * 3.0 * 10.0) <= 1.0, msg_id  # hz per mission second


def test_at_100x_the_budget_goes_to_battery_and_position_in_equal_shares() -> None:
    schedule = StreamSchedule(StreamMode.NORMAL, speedup=100.0)
    wall, rates = schedule.wall_hz, schedule.rates_hz
    assert sum(wall.values()) == pytest.approx(LINK_WALL_BUDGET_HZ)
    tier_1 = {wall[m] for m in _TIER_1}
    assert len(tier_1) == 1  # SYS_STATUS, BATTERY_STATUS, GLOBAL_POSITION_INT: equal wall Hz
    # PX4's BATTERY_STATUS (0.5 Hz) at least every 2.2 mission seconds: over 45 of the 150 frames/s.
    assert 100.0 / wall[M.MAVLINK_MSG_ID_BATTERY_STATUS] <= 2.2
    floors = {m: min(rates[m], FLOOR_HZ) for m in wall if m not in _TIER_1}
    assert {m: wall[m] for m in floors} == pytest.approx(floors)  # the rest keep their floors
    counts = _count_sent(schedule, 2.0)
    assert abs(counts[M.MAVLINK_MSG_ID_BATTERY_STATUS] - 2.0 * wall[M.MAVLINK_MSG_ID_BATTERY_STATUS]) <= 1


def test_at_20x_battery_position_and_state_messages_have_all_they_want_first() -> None:
    schedule = StreamSchedule(StreamMode.NORMAL, speedup=20.0)
    wall, rates = schedule.wall_hz, schedule.rates_hz
    assert sum(wall.values()) == pytest.approx(LINK_WALL_BUDGET_HZ)
    for msg_id in _TIER_1 + _TIER_2:  # their mission-time rates, within the per-stream ceiling
        assert wall[msg_id] == pytest.approx(min(rates[msg_id] * 20.0, MAX_STREAM_HZ))
    others = [m for m in wall if m not in _TIER_1 + _TIER_2]
    assert all(min(rates[m], FLOOR_HZ) <= wall[m] < rates[m] * 20.0 for m in others)  # shared out
    assert all(wall[m] < wall[M.MAVLINK_MSG_ID_HEARTBEAT] for m in others)


def test_a_short_budget_goes_to_the_first_tier_first_shared_max_min() -> None:
    rates = {
        M.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
        M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
        M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
        M.MAVLINK_MSG_ID_ATTITUDE: 15.0,
    }
    # Speedup 1 needs 21.5 frames/s, so the budget is 30; heartbeat and attitude keep their 1 Hz floors.
    wall = allocate_wall_hz(rates, 100.0, budget_hz=30.0)
    assert wall[M.MAVLINK_MSG_ID_BATTERY_STATUS] == pytest.approx(14.0)  # (30 - 2) / 2: equal wall Hz
    assert wall[M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT] == pytest.approx(14.0)
    assert wall[M.MAVLINK_MSG_ID_HEARTBEAT] == pytest.approx(FLOOR_HZ)
    assert wall[M.MAVLINK_MSG_ID_ATTITUDE] == pytest.approx(FLOOR_HZ)
    # A larger budget: tier 1 is full (BATTERY_STATUS wants only 50), the rest goes to the heartbeat.
    wall = allocate_wall_hz(rates, 100.0, budget_hz=120.0)
    assert wall[M.MAVLINK_MSG_ID_BATTERY_STATUS] == pytest.approx(50.0)
    assert wall[M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT] == pytest.approx(50.0)
    assert wall[M.MAVLINK_MSG_ID_HEARTBEAT] == pytest.approx(19.0)
    assert wall[M.MAVLINK_MSG_ID_ATTITUDE] == pytest.approx(FLOOR_HZ)


def test_slow_motion_slows_the_streams_but_not_the_heartbeat() -> None:
    wall = allocate_wall_hz(default_rates_hz(StreamMode.NORMAL), 0.25)
    assert wall[M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT] == pytest.approx(1.25)
    assert wall[M.MAVLINK_MSG_ID_HEARTBEAT] == 1.0  # clients time the link out on the wall clock


def test_set_message_interval_is_in_the_vehicles_time() -> None:
    schedule = StreamSchedule(StreamMode.NORMAL, speedup=100.0)
    gpi = M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
    schedule.set_interval(gpi, 5_000_000, 0.0)  # every 5 mission seconds
    assert schedule.rates_hz[gpi] == 0.2
    assert schedule.wall_hz[gpi] == pytest.approx(20.0)
    assert _count_sent(schedule, 2.0)[gpi] in (40, 41)
    schedule.set_interval(gpi, -1, 0.0)
    assert gpi not in schedule.wall_hz


def _mission_times_of(g: Gcs, kind: str, wall_s: float) -> list[float]:
    """Mission time of each `kind` heard over wall_s: the time_boot_ms of the next message carrying
    one (the vehicle sends the streams due together back to back, in one wake-up)."""
    pending = 0
    times: list[float] = []
    deadline = time.monotonic() + wall_s
    while (left := deadline - time.monotonic()) > 0:
        m = g.conn.recv_match(blocking=True, timeout=left)
        if m is None:
            continue
        if m.get_type() == kind:
            pending += 1
        elif pending and hasattr(m, "time_boot_ms"):
            times.extend([m.time_boot_ms / 1000.0] * pending)
            pending = 0
    return times


def test_at_100x_a_client_hears_the_battery_about_every_2_mission_seconds() -> None:
    with gcs() as g:
        setup = VehicleSetup(1, "v1", VehicleSpec(), ORIGIN, speedup=100.0, gcs=("127.0.0.1", g.port))
        with VehicleThread(setup) as vt:
            times = _mission_times_of(g, "BATTERY_STATUS", 3.0)
            vt.assert_healthy()
    gaps = sorted(b - a for a, b in itertools.pairwise(times))
    assert len(gaps) > 100, len(gaps)  # 300 mission seconds: about 137 reports
    # Scheduling hiccups of the shared test machine stretch a few gaps: the typical one is the
    # budget's 2.2 s (PX4's 2 s, at 45.7 of the 50 wall Hz it would take).
    expected_s = (
        100.0 / allocate_wall_hz(default_rates_hz(StreamMode.NORMAL), 100.0)[M.MAVLINK_MSG_ID_BATTERY_STATUS]
    )
    assert expected_s <= 2.2
    assert gaps[len(gaps) // 2] == pytest.approx(expected_s, abs=0.15)
    assert gaps[int(len(gaps) * 0.9)] <= 3.0, gaps[-10:]
