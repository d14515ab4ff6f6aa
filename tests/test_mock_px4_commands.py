"""Commands as PX4 reads them: INT32_MAX in COMMAND_INT and NaN in COMMAND_LONG keep the current value."""

from __future__ import annotations

import math
import time

import pytest
from px4_support import DT, ORIGIN, M, gcs, make_vehicle, run_until, take_off
from vehicle_thread import VehicleThread

from mock_vehicle.px4.commands import INT32_MAX, CommandArgs, decode
from mock_vehicle.px4.modes import Px4Mode
from mock_vehicle.px4.vehicle import MockVehicle, VehicleSetup
from mock_vehicle.scenarios import VehicleSpec

NAN = math.nan


def _command_int(x: int, y: int, z: float, frame: int = M.MAV_FRAME_GLOBAL_RELATIVE_ALT) -> CommandArgs:
    msg = M.MAVLink_command_int_message(1, 1, frame, M.MAV_CMD_DO_REPOSITION, 0, 0, -1, 1, 0, NAN, x, y, z)
    return decode(msg)


def test_int32_max_and_zero_coordinates_decode_as_not_given() -> None:
    kept = _command_int(INT32_MAX, INT32_MAX, 50.0)
    assert (math.isnan(kept.lat_deg), math.isnan(kept.lon_deg), kept.z_m) == (True, True, 50.0)
    assert not kept.has_position
    assert not _command_int(0, 0, 50.0).has_position
    given = _command_int(473977420, 85455940, 50.0)
    assert (given.lat_deg, given.lon_deg) == pytest.approx((47.397742, 8.545594))
    long_msg = M.MAVLink_command_long_message(
        1, 1, M.MAV_CMD_DO_REPOSITION, 0, -1, 1, 0, NAN, NAN, NAN, 520.0
    )
    assert not decode(long_msg).has_position


def _hover_at(v: MockVehicle, alt_m: float) -> tuple[float, float]:
    take_off(v, alt_m)
    return v.east_m, v.north_m


def test_reposition_with_altitude_only_climbs_in_place() -> None:
    v, _ = make_vehicle()
    east, north = _hover_at(v, 20.0)
    args = _command_int(INT32_MAX, INT32_MAX, 45.0)  # QGroundControl's "change altitude"
    assert (
        v.run_command(
            M.MAV_CMD_DO_REPOSITION,
            args.params,
            lat_deg=args.lat_deg,
            lon_deg=args.lon_deg,
            z_m=args.z_m,
            frame=args.frame,
        )
        == M.MAV_RESULT_ACCEPTED
    )
    run_until(v, lambda: abs(v.up_m - 45.0) < 0.05, max_s=60.0)
    for _ in range(100):  # and it stays there
        v.step(DT)
    assert math.hypot(v.east_m - east, v.north_m - north) < 1e-6
    assert v.mode is Px4Mode.HOLD


def test_reposition_with_position_only_keeps_the_altitude_and_faces_the_given_yaw() -> None:
    v, _ = make_vehicle()
    _hover_at(v, 25.0)
    lat, lon, _ = ORIGIN.to_geodetic(300.0, 0.0)
    v.run_command(M.MAV_CMD_DO_REPOSITION, [-1, 1, 0, 180.0], lat_deg=lat, lon_deg=lon, z_m=NAN)
    run_until(v, lambda: abs(v.east_m - 300.0) < 1.0 and v.vel_east_m_s == 0.0, max_s=120.0)
    v.step(DT)
    assert v.up_m == pytest.approx(25.0, abs=1e-6)
    assert v.heading_deg == pytest.approx(180.0)  # p4 yaw, once there


def test_takeoff_below_mis_takeoff_alt_goes_to_it_and_says_so() -> None:
    v, capture = make_vehicle()
    v.params.set("MIS_TAKEOFF_ALT", 12.0)
    assert v.run_command(M.MAV_CMD_COMPONENT_ARM_DISARM, [1]) == M.MAV_RESULT_ACCEPTED
    assert v.run_command(M.MAV_CMD_NAV_TAKEOFF, z_m=ORIGIN.alt_m + 1.0) == M.MAV_RESULT_ACCEPTED
    run_until(v, lambda: v.mode is Px4Mode.HOLD, max_s=60.0)
    assert v.up_m == pytest.approx(12.0, abs=0.05)
    assert "Using minimum takeoff altitude: 12.00 m" in capture.statustexts()


def test_takeoff_above_mis_takeoff_alt_and_unset_altitude() -> None:
    v, _ = make_vehicle()
    take_off(v, 30.0)
    assert v.up_m == pytest.approx(30.0, abs=0.05)
    w, _ = make_vehicle()
    w.run_command(M.MAV_CMD_COMPONENT_ARM_DISARM, [1])
    assert w.run_command(M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED  # all NaN, as MAVSDK sends it
    run_until(w, lambda: w.mode is Px4Mode.HOLD, max_s=60.0)
    assert w.up_m == pytest.approx(w.params["MIS_TAKEOFF_ALT"], abs=0.05)


def test_change_altitude_over_the_wire_does_not_fly_sideways() -> None:
    """COMMAND_INT with x = y = INT32_MAX from a pymavlink ground station, then COMMAND_LONG with NaN."""
    with gcs() as g:
        setup = VehicleSetup(1, "v1", VehicleSpec(), ORIGIN, speedup=20.0, gcs=("127.0.0.1", g.port))
        with VehicleThread(setup) as vt:
            g.recv("HEARTBEAT")
            v = vt.vehicle
            vt.call(lambda: take_off(v, 20.0))
            start = vt.call(lambda: (v.east_m, v.north_m))
            g.mav.command_int_send(
                1,
                1,
                M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                M.MAV_CMD_DO_REPOSITION,
                0,
                0,
                -1,
                1,
                0,
                NAN,
                INT32_MAX,
                INT32_MAX,
                40.0,
            )
            ack = g.recv("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_DO_REPOSITION)
            assert ack.result == M.MAV_RESULT_ACCEPTED
            _wait(vt, lambda: abs(v.up_m - 40.0) < 0.05)
            g.mav.command_long_send(
                1, 1, M.MAV_CMD_DO_REPOSITION, 0, -1, 1, 0, NAN, NAN, NAN, ORIGIN.alt_m + 30.0
            )
            ack = g.recv("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_DO_REPOSITION)
            assert ack.result == M.MAV_RESULT_ACCEPTED
            _wait(vt, lambda: abs(v.up_m - 30.0) < 0.05)
            end = vt.call(lambda: (v.east_m, v.north_m))
            vt.assert_healthy()
    assert math.dist(start, end) < 1e-6


def _wait(vt: VehicleThread, cond: object, timeout_s: float = 20.0) -> None:
    assert callable(cond)
    deadline = time.monotonic() + timeout_s
    while not vt.call(cond):
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.05)


# ---- MAV_CMD_PREFLIGHT_CALIBRATION, as PX4's commander answers it ----


def _calibrate(v: MockVehicle, *params: float) -> int:
    p = [*params, *([0.0] * 6)][:6]
    return v.run_command(M.MAV_CMD_PREFLIGHT_CALIBRATION, p[:4], lat_deg=p[4], lon_deg=p[5], z_m=0.0)


def test_a_gyro_calibration_reports_started_progress_and_done_in_the_cal_protocol() -> None:
    v, capture = make_vehicle()
    assert _calibrate(v, 1) == M.MAV_RESULT_ACCEPTED
    assert capture.statustexts() == ["[cal] calibration started: 2 gyro"]
    assert _calibrate(v, 1) == M.MAV_RESULT_TEMPORARILY_REJECTED  # PX4's worker is busy
    run_until(v, lambda: v.calibration is None, max_s=5.0)
    texts = capture.statustexts()
    assert texts[1:] == [f"[cal] progress <{p}>" for p in range(0, 101, 10)] + [
        "[cal] calibration done: gyro"
    ]
    assert _calibrate(v, 1) == M.MAV_RESULT_ACCEPTED  # and again, once it is done


def test_all_zero_parameters_cancel_a_calibration_under_way() -> None:
    v, capture = make_vehicle()
    assert _calibrate(v) == M.MAV_RESULT_ACCEPTED  # nothing under way: nothing to end
    assert _calibrate(v, 1) == M.MAV_RESULT_ACCEPTED
    v.step(DT)
    assert _calibrate(v) == M.MAV_RESULT_ACCEPTED
    assert v.calibration is None
    assert capture.statustexts()[-1] == "[cal] calibration cancelled"


def test_calibration_is_refused_when_armed_and_other_sensors_are_not_run() -> None:
    v, _ = make_vehicle()
    assert _calibrate(v, 0, 1) == M.MAV_RESULT_UNSUPPORTED  # magnetometer: needs turning by hand
    assert _calibrate(v, 0, 0, 0, 0, 1) == M.MAV_RESULT_UNSUPPORTED  # accelerometer: the same
    assert v.run_command(M.MAV_CMD_COMPONENT_ARM_DISARM, [1]) == M.MAV_RESULT_ACCEPTED
    assert _calibrate(v, 1) == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert v.calibration is None


def test_the_ack_goes_out_before_the_started_statustext() -> None:
    with (
        gcs() as g,
        VehicleThread(VehicleSetup(1, "v1", VehicleSpec(), ORIGIN, speedup=20.0, gcs=("127.0.0.1", g.port))),
    ):
        g.recv("HEARTBEAT")
        g.mav.command_long_send(1, 1, M.MAV_CMD_PREFLIGHT_CALIBRATION, 0, 1, 0, 0, 0, 0, 0, 0)
        first = g.recv(
            ["COMMAND_ACK", "STATUSTEXT"], lambda m: m.get_type() == "COMMAND_ACK" or "[cal]" in m.text
        )
        assert (first.get_type(), first.result) == ("COMMAND_ACK", M.MAV_RESULT_ACCEPTED)
        assert g.recv("STATUSTEXT", lambda m: "[cal]" in m.text).text == "[cal] calibration started: 2 gyro"
        done = g.recv("STATUSTEXT", lambda m: "calibration done" in m.text, timeout_s=5.0)
        assert done.text == "[cal] calibration done: gyro"
