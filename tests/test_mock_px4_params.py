"""PX4's parameter table in the mock: PX4's own metadata, the airframe profile over it, every
default served over MAVLink, PARAM_SET checked as PX4 checks it, the ones flown."""

from __future__ import annotations

import math
import re
import struct
import time
from importlib import resources
from pathlib import Path

import pytest
from px4_support import ORIGIN, Gcs, M, gcs, take_off
from vehicle_thread import VehicleThread

from mock_vehicle.px4.param_protocol import PARAM_ERROR_TYPE_MISMATCH, PARAM_ERROR_TYPE_UNSUPPORTED
from mock_vehicle.px4.params import (
    AIRFRAME_FIXED,
    INT32,
    REAL32,
    ParamDataError,
    airframe_profile,
    default_params,
    parse_param_specs,
    px4_param_specs,
)
from mock_vehicle.px4.vehicle import VehicleSetup
from mock_vehicle.scenarios import VehicleSpec

SITL_SCRIPT_PARAMS = ("NAV_DLL_ACT", "COM_RCL_EXCEPT", "COM_RC_IN_MODE", "COM_ARM_WO_GPS")
DOCS = Path(__file__).resolve().parents[1] / "docs" / "mock-vehicle.md"


def _profile(spec: VehicleSpec) -> dict[str, float]:
    return {
        name: setting.value
        for name, setting in airframe_profile(
            spec.cruise_airspeed_m_s, spec.max_airspeed_m_s, spec.climb_rate_m_s, spec.descent_rate_m_s,
            spec.battery,
        ).items()
    }  # fmt: skip


def test_the_table_is_pxs_own_metadata_with_the_px4_commit_recorded() -> None:
    header = resources.files("mock_vehicle.px4").joinpath("data/px4_params.csv").read_text("utf-8")[:600]
    assert re.search(r"PX4-Autopilot commit [0-9a-f]{40} \(\d{4}-\d\d-\d\d\)", header)
    specs = {s.name: s for s in px4_param_specs()}
    assert len(specs) >= 1000  # a multicopter's set in PX4's SITL build, about a thousand
    assert all(1 <= len(n) <= 16 for n in specs)
    for name in SITL_SCRIPT_PARAMS:
        assert specs[name].param_type == INT32, name
    cruise = specs["MPC_XY_CRUISE"]
    assert (cruise.param_type, cruise.default, cruise.min, cruise.max, cruise.unit) == (
        REAL32,
        5.0,
        3.0,
        20.0,
        "m/s",
    )
    assert specs["MIS_TAKEOFF_ALT"].default == 2.5
    assert specs["COM_RC_IN_MODE"].default == 3
    # Expanded from PX4's per-instance YAML definitions: three batteries, twelve rotors.
    assert {"BAT1_N_CELLS", "BAT3_N_CELLS", "CA_ROTOR0_PX", "CA_ROTOR11_PX"} <= set(specs)
    groups = {s.group for s in specs.values()}
    assert {
        "Commander",
        "Mission",
        "Multicopter Position Control",
        "Return Mode",
        "Battery Calibration",
        "EKF2",
    } <= groups


def test_the_airframe_profile_is_applied_over_pxs_defaults_and_nothing_else_changes() -> None:
    spec = VehicleSpec()
    params = default_params(
        spec.cruise_airspeed_m_s,
        spec.max_airspeed_m_s,
        spec.climb_rate_m_s,
        spec.descent_rate_m_s,
        spec.battery,
    )
    profile = _profile(spec)
    by_name = {p.name: p for p in params}
    assert by_name["MPC_XY_CRUISE"].value == spec.cruise_airspeed_m_s
    assert by_name["MPC_XY_CRUISE"].spec.default == 5.0  # PX4's own, kept in the spec
    assert by_name["BAT1_N_CELLS"].value == spec.battery.cells_in_series
    for name, setting in AIRFRAME_FIXED.items():
        assert by_name[name].value == setting.value
    changed = {p.name for p in params if p.value != p.spec.default}
    assert changed <= set(profile)
    assert len(params) == len(px4_param_specs())


def test_every_profile_difference_is_listed_in_the_docs() -> None:
    docs = DOCS.read_text("utf-8")
    for name in _profile(VehicleSpec()):
        assert f"| `{name}` |" in docs, name


@pytest.mark.parametrize(
    ("lines", "reason"),
    [
        (["nom,type,default"], "header"),
        (["name,type,default", "A,REAL64,1"], "row 2: type 'REAL64'"),
        (["name,type,default", "A,INT32,1.5"], "row 2: default '1.5' is not an integer"),
        (["name,type,default", "A,REAL32,x"], "row 2: default 'x' is not a number"),
        (["name,type,default", "A,REAL32,1", "A,REAL32,2"], "row 3: A is listed twice"),
        (["name,type,default,colour", "A,REAL32,1,red"], "header"),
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


def _list_all(g: Gcs, count: int) -> dict[str, tuple[float, int]]:
    """PARAM_REQUEST_LIST, gathered by index: name → (value as sent, type)."""
    g.mav.param_request_list_send(1, 1)
    got: dict[int, tuple[str, float, int]] = {}
    while len(got) < count:
        m = g.recv("PARAM_VALUE", timeout_s=3.0)
        assert m.param_count == count
        got[m.param_index] = (m.param_id, m.param_value, m.param_type)
    return {name: (value, ptype) for name, value, ptype in got.values()}


def _decoded(value: float, param_type: int) -> float:
    if param_type == M.MAV_PARAM_TYPE_INT32:  # carried bytewise in the float field, as PX4 does
        return float(struct.unpack("<i", struct.pack("<f", value))[0])
    return value


def test_every_default_read_over_mavlink_is_pxs_except_the_profiles() -> None:
    specs = px4_param_specs()
    profile = _profile(VehicleSpec())
    with gcs() as g, _connected(g) as vt:
        g.recv("HEARTBEAT")
        started = time.monotonic()
        listed = _list_all(g, len(specs))
        list_s = time.monotonic() - started
        assert set(listed) == {s.name for s in specs}
        for s in specs:
            value, ptype = listed[s.name]
            assert ptype == s.param_type, s.name
            expected = profile.get(s.name, s.default)
            assert _decoded(value, ptype) == pytest.approx(expected, rel=1e-6, abs=1e-30), s.name
        assert list_s < 5.0  # about a thousand parameters, paced as PX4 paces them
        vt.assert_healthy()


def test_param_set_checks_the_type_as_px4_does_and_not_the_range() -> None:
    with gcs() as g, _connected(g) as vt:
        g.recv("HEARTBEAT")
        g.mav.param_set_send(1, 1, b"MPC_XY_CRUISE", 7.0, M.MAV_PARAM_TYPE_INT32)
        err = g.recv("PARAM_ERROR")
        assert (err.param_id, err.error) == ("MPC_XY_CRUISE", PARAM_ERROR_TYPE_MISMATCH)
        g.mav.param_set_send(1, 1, b"MPC_XY_CRUISE", 7.0, M.MAV_PARAM_TYPE_REAL64)
        assert g.recv("PARAM_ERROR").error == PARAM_ERROR_TYPE_UNSUPPORTED
        assert vt.call(lambda: vt.vehicle.params["MPC_XY_CRUISE"]) == VehicleSpec().cruise_airspeed_m_s
        # PX4 stores a value outside the metadata's @min/@max as it comes (max 20 here).
        g.mav.param_set_send(1, 1, b"MPC_XY_CRUISE", 25.0, M.MAV_PARAM_TYPE_REAL32)
        assert g.recv("PARAM_VALUE", lambda m: m.param_id == "MPC_XY_CRUISE").param_value == 25.0
        assert vt.call(lambda: vt.vehicle.params["MPC_XY_CRUISE"]) == 25.0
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
