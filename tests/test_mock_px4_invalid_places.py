"""The mock refuses what is not a place, as PX4 refuses it, and never flies toward one.

Commands: a COMMAND_INT whose x and y are a NaN's bit pattern as integers, a COMMAND_LONG whose
param5/param6 are INT32_MAX as floats (PX4's receiver denies both), and a command that goes
somewhere with a latitude, longitude or altitude out of range: DENIED, nothing flown. Mission
items: INVALID_PARAM5_X / 6_Y / 7. "Not given" (INT32_MAX in both x and y, NaN in both of a
MISSION_ITEM's) is the vehicle's own position.
"""

from __future__ import annotations

import math

import pytest
from px4_support import DT, ORIGIN, M, gcs, make_vehicle, run_until, take_off
from vehicle_thread import VehicleThread

from mock_vehicle.px4 import commands
from mock_vehicle.px4.commands import INT32_MAX, CommandArgs, decode
from mock_vehicle.px4.mission import StoredItem, validate_item
from mock_vehicle.px4.modes import Px4Mode
from mock_vehicle.px4.vehicle import MockVehicle, VehicleSetup
from mock_vehicle.scenarios import VehicleSpec

NAN = math.nan
NAN64_HIGH_WORD = 0x7FF80000  # the integer PX4's receiver checks for
NAN32 = 0x7FC00000  # a float32 NaN reinterpreted as an int32: 214.3°
LAT_E7, LON_E7 = 473977420, 85455940  # SITL's home
REL = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


def _int(
    x: int, y: int, z: float = 30.0, cmd: int = M.MAV_CMD_DO_REPOSITION, frame: int = REL
) -> CommandArgs:
    return decode(M.MAVLink_command_int_message(1, 1, frame, cmd, 0, 0, -1, 1, 0, NAN, x, y, z))


def _long(p5: float, p6: float, p7: float, cmd: int = M.MAV_CMD_DO_REPOSITION) -> CommandArgs:
    return decode(M.MAVLink_command_long_message(1, 1, cmd, 0, -1, 1, 0, NAN, p5, p6, p7))


def _hovering() -> tuple[MockVehicle, tuple[float, float, float]]:
    v, _ = make_vehicle()
    take_off(v, 20.0)
    return v, (v.east_m, v.north_m, v.up_m)


def _run(v: MockVehicle, cmd: int, a: CommandArgs) -> int:
    """A decoded command through the vehicle's own path (the refusal travels with the arguments)."""
    return commands.execute(v, cmd, a, [])


def _stays(v: MockVehicle, where: tuple[float, float, float], seconds: float = 30.0) -> None:
    for _ in range(round(seconds / DT)):
        v.step(DT)
    assert (v.east_m, v.north_m, v.up_m) == pytest.approx(where, abs=1e-6)
    assert v.hold_target is None


REFUSED_REPOSITIONS = {
    "nan64-as-int": _int(NAN64_HIGH_WORD, NAN64_HIGH_WORD),
    "nan32-as-int": _int(NAN32, NAN32),
    "x-only-int32-max": _int(INT32_MAX, LON_E7),  # one of them alone is a coordinate: 214.7°
    "y-only-int32-max": _int(LAT_E7, INT32_MAX),
    "latitude-95": _int(950_000_000, LON_E7),
    "longitude-minus-190": _int(LAT_E7, -1_900_000_000),
    "altitude-20-km": _int(LAT_E7, LON_E7, 20_000.0),
    "altitude-minus-1-km": _int(LAT_E7, LON_E7, -1000.0),
    "long-int32-max-as-float": _long(float(INT32_MAX), float(INT32_MAX), 520.0),
    "long-int32-max-as-float32": _long(2.0**31, 2.0**31, 520.0),  # as it arrives over the wire
    "long-latitude-214": _long(214.7, 8.5, 520.0),
}


@pytest.mark.parametrize("case", list(REFUSED_REPOSITIONS))
def test_a_reposition_to_no_place_is_denied_and_nothing_moves(case: str) -> None:
    v, where = _hovering()
    texts_before = len(v._transport.statustexts())  # type: ignore[union-attr]
    assert _run(v, M.MAV_CMD_DO_REPOSITION, REFUSED_REPOSITIONS[case]) == M.MAV_RESULT_DENIED
    assert len(v._transport.statustexts()) == texts_before + 1  # type: ignore[union-attr]
    _stays(v, where)
    assert v.mode is Px4Mode.HOLD


def test_a_float_sent_in_the_wrong_message_is_denied_for_any_command_as_pxs_receiver_does() -> None:
    v, where = _hovering()
    assert _run(v, M.MAV_CMD_NAV_RETURN_TO_LAUNCH, _int(NAN64_HIGH_WORD, NAN64_HIGH_WORD, NAN)) == (
        M.MAV_RESULT_DENIED
    )
    rtl_long = _long(2.0**31, 2.0**31, NAN, cmd=M.MAV_CMD_NAV_RETURN_TO_LAUNCH)
    assert _run(v, M.MAV_CMD_NAV_RETURN_TO_LAUNCH, rtl_long) == M.MAV_RESULT_DENIED
    assert v.mode is Px4Mode.HOLD
    _stays(v, where, 5.0)
    # A command that goes nowhere leaves a coordinate-looking x/y alone.
    assert _run(v, M.MAV_CMD_NAV_RETURN_TO_LAUNCH, _int(950_000_000, LON_E7, NAN)) == M.MAV_RESULT_ACCEPTED


def test_a_take_off_to_no_altitude_is_denied_on_the_ground() -> None:
    v, _ = make_vehicle()
    assert v.run_command(M.MAV_CMD_COMPONENT_ARM_DISARM, [1]) == M.MAV_RESULT_ACCEPTED
    assert v.run_command(M.MAV_CMD_NAV_TAKEOFF, z_m=1e6) == M.MAV_RESULT_DENIED
    assert v.run_command(M.MAV_CMD_NAV_TAKEOFF, lat_deg=214.3, lon_deg=8.5) == M.MAV_RESULT_DENIED
    for _ in range(50):
        v.step(DT)
    assert (v.up_m, v.airborne) == (0.0, False)


@pytest.mark.parametrize(
    "args",
    [_int(INT32_MAX, INT32_MAX, 40.0), _int(0, 0, 40.0), _long(NAN, NAN, ORIGIN.alt_m + 40.0)],
    ids=["int32-max-pair", "zero-pair", "long-nan-pair"],
)
def test_not_given_still_keeps_the_position(args: CommandArgs) -> None:
    v, (east, north, _) = _hovering()
    assert _run(v, M.MAV_CMD_DO_REPOSITION, args) == M.MAV_RESULT_ACCEPTED
    run_until(v, lambda: abs(v.up_m - 40.0) < 0.05, max_s=60.0)
    assert (v.east_m, v.north_m) == pytest.approx((east, north), abs=1e-6)


def test_over_the_wire_a_nan_pattern_reposition_gets_denied() -> None:
    with gcs() as g:
        setup = VehicleSetup(1, "v1", VehicleSpec(), ORIGIN, speedup=20.0, gcs=("127.0.0.1", g.port))
        with VehicleThread(setup) as vt:
            g.recv("HEARTBEAT")
            v = vt.vehicle
            vt.call(lambda: take_off(v, 20.0))
            start = vt.call(lambda: (v.east_m, v.north_m))
            g.mav.command_int_send(
                1, 1, REL, M.MAV_CMD_DO_REPOSITION, 0, 0, -1, 1, 0, NAN, NAN32, NAN32, 30.0
            )  # fmt: skip
            text = g.recv("STATUSTEXT", lambda m: "denied" in m.text)  # said before the ACK
            ack = g.recv("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_DO_REPOSITION)
            end = vt.call(lambda: (v.east_m, v.north_m, v.hold_target))
            vt.assert_healthy()
    assert ack.result == M.MAV_RESULT_DENIED
    assert "NaN" in text.text
    assert end == (*start, None)


# ---- mission items ----


def _item(x: int, y: int, z: float, cmd: int = M.MAV_CMD_NAV_WAYPOINT, frame: int = REL) -> StoredItem:
    return StoredItem(0, frame, cmd, 0, 1, 0.0, 0.0, 0.0, NAN, x, y, z, 0)


@pytest.mark.parametrize(
    ("item", "result"),
    [
        (_item(NAN64_HIGH_WORD, NAN64_HIGH_WORD, 20.0), M.MAV_MISSION_INVALID_PARAM5_X),
        (_item(NAN32, NAN32, 20.0), M.MAV_MISSION_INVALID_PARAM5_X),
        (_item(LAT_E7, NAN32, 20.0), M.MAV_MISSION_INVALID_PARAM6_Y),
        (_item(INT32_MAX, LON_E7, 20.0), M.MAV_MISSION_INVALID_PARAM5_X),
        (_item(LAT_E7, LON_E7, 20_000.0), M.MAV_MISSION_INVALID_PARAM7),
        (_item(LAT_E7, LON_E7, -30.0), M.MAV_MISSION_INVALID_PARAM7),  # 30 m under home
        (_item(LAT_E7, LON_E7, 300.0, frame=M.MAV_FRAME_GLOBAL_INT), M.MAV_MISSION_INVALID_PARAM7),  # AMSL
        (_item(LAT_E7, LON_E7, NAN), M.MAV_MISSION_INVALID_PARAM7),
    ],
    ids=[
        "nan64-as-int", "nan32-as-int", "y-nan32", "x-only-int32-max", "altitude-20-km",
        "below-home-relative", "below-home-amsl", "altitude-nan",
    ],
)  # fmt: skip
def test_a_mission_item_at_no_place_is_refused_with_its_parameter(item: StoredItem, result: int) -> None:
    assert validate_item(item, 20.0, ORIGIN.alt_m) == result


@pytest.mark.parametrize(
    "item",
    [
        _item(LAT_E7, LON_E7, 20.0),
        _item(LAT_E7, LON_E7, ORIGIN.alt_m + 20.0, frame=M.MAV_FRAME_GLOBAL_INT),
        _item(INT32_MAX, INT32_MAX, 20.0),  # not given: here
        _item(LAT_E7, LON_E7, 0.0, cmd=M.MAV_CMD_NAV_LAND, frame=M.MAV_FRAME_GLOBAL_INT),  # lands: alt unused
    ],
    ids=["relative", "amsl", "int32-max-pair", "land-amsl-0"],
)
def test_a_mission_item_at_a_place_or_here_is_accepted(item: StoredItem) -> None:
    assert validate_item(item, 20.0, ORIGIN.alt_m) == M.MAV_MISSION_ACCEPTED


def test_a_not_given_position_in_a_mission_is_flown_where_the_vehicle_is() -> None:
    v, (east, north, _) = _hovering()
    v.missions.replace_items(
        [_item(INT32_MAX, INT32_MAX, 35.0), _item(INT32_MAX, INT32_MAX, 0.0, cmd=M.MAV_CMD_NAV_LAND)]
    )
    assert v.run_command(M.MAV_CMD_MISSION_START) == M.MAV_RESULT_ACCEPTED
    peak = 0.0
    while v.mission_state != M.MISSION_STATE_COMPLETE:
        v.step(DT)
        peak = max(peak, v.up_m)
        assert v.sim_time_s < 600.0
    assert peak == pytest.approx(35.0, abs=0.05)
    assert (v.east_m, v.north_m) == pytest.approx((east, north))
    assert not v.airborne
    flown = v.record.missions[-1].items[0]
    assert math.isnan(flown.east_m)  # the record says so too: no place given


def test_a_mission_item_float_with_nan_in_both_x_and_y_is_not_given_and_echoes_nan() -> None:
    v, capture = make_vehicle()
    mav = v.mav
    v.missions.handle(mav.mission_count_encode(1, 1, 1, M.MAV_MISSION_TYPE_MISSION))
    item = mav.mission_item_encode(
        1, 1, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, NAN, NAN, NAN, 25.0,
        M.MAV_MISSION_TYPE_MISSION,
    )  # fmt: skip
    v.missions.handle(item)
    (ack,) = capture.of_type("MISSION_ACK")
    assert ack.type == M.MAV_MISSION_ACCEPTED
    (stored,) = v.missions.mission
    assert not stored.has_position
    v.missions.handle(mav.mission_request_encode(1, 1, 0, M.MAV_MISSION_TYPE_MISSION))
    echoed = capture.of_type("MISSION_ITEM")[-1]
    assert math.isnan(echoed.x)
    assert math.isnan(echoed.y)
