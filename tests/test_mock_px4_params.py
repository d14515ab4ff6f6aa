"""PX4's parameter table in the mock: the data file, unknown names answered as PX4 does, the ones flown."""

from __future__ import annotations

import math
import struct
import time

import pytest
from px4_support import ORIGIN, Gcs, M, gcs, take_off
from vehicle_thread import VehicleThread

from mock_vehicle.px4.params import (
    AIRFRAME_DEFAULTS,
    INT32,
    REAL32,
    ParamDataError,
    default_params,
    parse_param_specs,
    px4_param_specs,
)
from mock_vehicle.px4.vehicle import VehicleSetup
from mock_vehicle.scenarios import VehicleSpec

SITL_SCRIPT_PARAMS = ("NAV_DLL_ACT", "COM_RCL_EXCEPT", "COM_RC_IN_MODE", "COM_ARM_WO_GPS")


def test_the_table_carries_pxs_common_parameters_with_their_types_and_ranges() -> None:
    specs = {s.name: s for s in px4_param_specs()}
    assert len(specs) >= 250
    assert all(1 <= len(n) <= 16 for n in specs)
    for name in SITL_SCRIPT_PARAMS:
        assert specs[name].param_type == INT32, name
    assert specs["MPC_XY_CRUISE"].param_type == REAL32
    assert (specs["MPC_XY_CRUISE"].min, specs["MPC_XY_CRUISE"].max) == (3.0, 20.0)
    assert specs["COM_RC_IN_MODE"].default == 3  # PX4's defaults where the airframe sets none
    groups = {s.group for s in specs.values()}
    assert {
        "Commander",
        "Mission",
        "Multicopter Position Control",
        "Return Mode",
        "Battery Calibration",
    } <= groups


def test_the_airframe_overrides_a_few_defaults_with_the_vehicle_spec() -> None:
    spec = VehicleSpec()
    params = {p.name: p for p in default_params(spec.cruise_airspeed_m_s, spec.max_airspeed_m_s, 3.0, 1.5)}
    assert params["MPC_XY_CRUISE"].value == spec.cruise_airspeed_m_s
    assert params["MPC_XY_CRUISE"].spec.default == 5.0  # PX4's own, kept in the spec
    for name, value in AIRFRAME_DEFAULTS.items():
        assert params[name].value == value
    assert params["NAV_DLL_ACT"].value == params["NAV_DLL_ACT"].spec.default


@pytest.mark.parametrize(
    ("lines", "reason"),
    [
        (["nom,type,default"], "header"),
        (["name,type,default", "A,REAL64,1"], "row 2: type 'REAL64'"),
        (["name,type,default", "A,INT32,1.5"], "row 2: default '1.5' is not an integer"),
        (["name,type,default", "A,REAL32,x"], "row 2: default 'x' is not a number"),
        (["name,type,default", "A,REAL32,1", "A,REAL32,2"], "row 3: A is listed twice"),
        (["name,type,default", "ABCDEFGHIJKLMNOPQ,REAL32,1"], "must be 1–16 characters"),
        (["name,type,default,min", "A,REAL32,1,nan"], "min must be finite"),
    ],
)
def test_a_malformed_table_is_refused_naming_the_row_and_field(lines: list[str], reason: str) -> None:
    with pytest.raises(ParamDataError, match=reason):
        parse_param_specs(["# a comment", *lines], "t.csv")


def _connected(g: Gcs) -> VehicleThread:
    return VehicleThread(
        VehicleSetup(1, "v1", VehicleSpec(), ORIGIN, speedup=20.0, gcs=("127.0.0.1", g.port))
    )


def test_unknown_names_get_param_error_does_not_exist_as_px4_answers() -> None:
    with gcs() as g, _connected(g) as vt:
        g.recv("HEARTBEAT")
        g.mav.param_request_read_send(1, 1, b"NO_SUCH_PARAM", -1)
        err = g.recv("PARAM_ERROR")
        assert (err.param_id, err.error, err.target_system) == (
            "NO_SUCH_PARAM",
            M.MAV_PARAM_ERROR_DOES_NOT_EXIST,
            255,
        )
        count = vt.call(lambda: len(vt.vehicle.params))
        g.mav.param_request_read_send(1, 1, b"", count + 5)
        assert g.recv("PARAM_ERROR").param_index == count + 5
        g.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, M.MAV_PARAM_TYPE_REAL32)
        assert g.recv("PARAM_ERROR").param_id == "NO_SUCH_PARAM"
        assert vt.call(lambda: vt.vehicle.params.get("NO_SUCH_PARAM")) is None
        vt.assert_healthy()


def test_an_int32_bitmask_is_set_and_echoed_bytewise() -> None:
    with gcs() as g, _connected(g) as vt:
        g.recv("HEARTBEAT")
        wire = struct.unpack("<f", struct.pack("<i", 4))[0]
        g.mav.param_set_send(1, 1, b"COM_RCL_EXCEPT", wire, M.MAV_PARAM_TYPE_INT32)
        echo = g.recv("PARAM_VALUE", lambda m: m.param_id == "COM_RCL_EXCEPT")
        assert echo.param_type == M.MAV_PARAM_TYPE_INT32
        assert struct.unpack("<i", struct.pack("<f", echo.param_value))[0] == 4
        assert vt.call(lambda: vt.vehicle.params["COM_RCL_EXCEPT"]) == 4


def test_mpc_xy_cruise_sets_the_speed_the_vehicle_flies() -> None:
    with gcs() as g, _connected(g) as vt:
        g.recv("HEARTBEAT")
        g.mav.param_set_send(1, 1, b"MPC_XY_CRUISE", 7.0, M.MAV_PARAM_TYPE_REAL32)
        g.recv("PARAM_VALUE", lambda m: m.param_id == "MPC_XY_CRUISE")
        v = vt.vehicle

        def fly() -> None:
            take_off(v, 10.0)
            lat, lon, _ = ORIGIN.to_geodetic(500.0, 0.0)
            v.run_command(M.MAV_CMD_DO_REPOSITION, [-1], lat_deg=lat, lon_deg=lon, z_m=math.nan)
            for _ in range(20):
                v.step(0.1)

        vt.call(fly)
        assert vt.call(lambda: math.hypot(v.vel_east_m_s, v.vel_north_m_s)) == pytest.approx(7.0)


def test_bat_low_thr_refuses_arming_below_it() -> None:
    with gcs() as g, _connected(g) as vt:
        g.recv("HEARTBEAT")
        vt.call(lambda: vt.vehicle.set_soc(0.3))
        g.mav.param_set_send(1, 1, b"BAT_LOW_THR", 0.4, M.MAV_PARAM_TYPE_REAL32)
        g.recv("PARAM_VALUE", lambda m: m.param_id == "BAT_LOW_THR")
        g.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert g.recv("COMMAND_ACK").result == M.MAV_RESULT_DENIED
        deadline = time.monotonic() + 5.0
        while True:  # SYS_STATUS says why: pre-arm checks fail
            status = g.recv("SYS_STATUS")
            if not status.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK:
                break
            assert time.monotonic() < deadline
