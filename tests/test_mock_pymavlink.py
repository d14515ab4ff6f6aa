"""pymavlink's mavutil as a raw MAVLink 2 ground station against the mock PX4 vehicle.

The vehicle runs on its own asyncio loop in a background thread; the tests are
plain blocking code, the way a pymavlink script talks to PX4 SITL. Everything
the tests change on the vehicle (faults, battery) goes through that loop.
"""

from __future__ import annotations

import math
import os
import struct
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import astuple, dataclass
from typing import Any, TypeVar

import pytest
from px4_support import recv_until
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2
from vehicle_thread import VehicleThread

from mavlink_bridge.codec import SigningConfig
from mock_vehicle.geo import GeoOrigin, deg_to_e7
from mock_vehicle.px4.modes import Px4Mode
from mock_vehicle.px4.vehicle import VehicleSetup
from mock_vehicle.scenarios.model import VehicleSpec

# MAVLink 2 from the first byte. Left on MAVLink 1, mavutil swaps its parser for a new
# one when the first v2 frame arrives, and the swap forgets the signing set-up.
os.environ["MAVLINK20"] = "1"
mavutil.set_dialect("common")

M = mavlink2
T = TypeVar("T")
Msg = Any  # pymavlink messages are untyped

HOST = "127.0.0.1"
ORIGIN = GeoOrigin(47.397742, 8.545594, 488.0)
SYSID = 1
AUTOPILOT = M.MAV_COMP_ID_AUTOPILOT1
GCS_SYSID, GCS_COMPID = 255, 190
KEY = bytes(range(32))
SIGNING_UNITS_PER_S = 100_000  # MAVLink 2 signing timestamps count 10 µs


# ---- the vehicle on a loop of its own ----


# ---- the ground station ----


class Gcs:
    """A mavutil connection with blocking helpers that fail loudly on a timeout."""

    def __init__(self, conn: Any) -> None:
        self.conn = conn

    @property
    def mav(self) -> Any:
        return self.conn.mav

    def recv(
        self, kind: str | list[str], pred: Callable[[Msg], bool] = lambda _m: True, timeout_s: float = 3.0
    ) -> Msg:
        return recv_until(self.conn, kind, pred, timeout_s)

    def collect(self, kind: str, seconds: float) -> list[Msg]:
        out: list[Msg] = []
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            m = self.conn.recv_match(type=kind, blocking=True, timeout=left)
            if m is not None:
                out.append(m)
        return out

    def silent(self, kind: str | list[str], seconds: float) -> bool:
        types = [kind] if isinstance(kind, str) else kind
        return self.conn.recv_match(type=types, blocking=True, timeout=seconds) is None

    def drain(self) -> None:
        while self.conn.recv_match(blocking=False) is not None:
            pass

    def command(self, command: int, *params: float, timeout_s: float = 2.0) -> Msg:
        p = [*params, *([0.0] * 7)][:7]
        self.mav.command_long_send(SYSID, AUTOPILOT, command, 0, *p)
        return self.recv("COMMAND_ACK", lambda m: m.command == command, timeout_s)


def open_gcs(key: bytes | None = None) -> Gcs:
    conn = mavutil.mavlink_connection(
        f"udpin:{HOST}:0", source_system=GCS_SYSID, source_component=GCS_COMPID
    )  # port 0: the kernel picks a free one, read back below
    assert conn.WIRE_PROTOCOL_VERSION == "2.0"
    if key is not None:
        conn.setup_signing(key, sign_outgoing=True)
    return Gcs(conn)


def gcs_port(gcs: Gcs) -> int:
    port: int = gcs.conn.port.getsockname()[1]
    return port


def make_setup(port: int, *, speedup: float = 1.0, signing: SigningConfig | None = None) -> VehicleSetup:
    return VehicleSetup(
        system_id=SYSID,
        name="px4-1",
        spec=VehicleSpec(),
        origin=ORIGIN,
        speedup=speedup,
        signing=signing,
        gcs=(HOST, port),
    )


@contextmanager
def connected(
    *, speedup: float = 1.0, signing: SigningConfig | None = None, client_key: bytes | None = None
) -> Iterator[tuple[VehicleThread, Gcs]]:
    gcs = open_gcs(client_key)
    try:
        with VehicleThread(make_setup(gcs_port(gcs), speedup=speedup, signing=signing)) as vt:
            gcs.recv("HEARTBEAT")  # the vehicle speaks first; now mavutil knows where it is
            yield vt, gcs
            vt.assert_healthy()
    finally:
        gcs.conn.close()


@pytest.fixture
def link() -> Iterator[tuple[VehicleThread, Gcs]]:
    with connected() as pair:
        yield pair


# ---- heartbeat ----


def test_heartbeat_is_a_px4_quadrotor_holding_at_boot(link: tuple[VehicleThread, Gcs]) -> None:
    vt, gcs = link
    hb = gcs.recv("HEARTBEAT")
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (SYSID, AUTOPILOT)
    assert hb.get_msgbuf()[0] == 0xFD  # MAVLink 2 framing
    assert hb.type == M.MAV_TYPE_QUADROTOR == 2
    assert hb.autopilot == M.MAV_AUTOPILOT_PX4 == 12
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == 50593792  # AUTO.LOITER: main 4, sub 3
    assert mavutil.mode_string_v10(hb) == "LOITER"
    assert Px4Mode.from_custom_mode(hb.custom_mode) is Px4Mode.HOLD
    assert hb.system_status == M.MAV_STATE_STANDBY
    # 1 Hz as PX4: the vehicle's own schedule says so (a receiver's clock on a loaded machine
    # could not tell 1 Hz from 0.7 Hz), and the heartbeats keep coming.
    assert vt.call(lambda: vt.vehicle.streams.rates_hz[M.MAVLINK_MSG_ID_HEARTBEAT]) == 1.0
    for _ in range(2):
        gcs.recv("HEARTBEAT", timeout_s=5.0)


# ---- parameters ----


def _name(raw: str | bytes) -> str:
    return (raw.decode() if isinstance(raw, bytes) else raw).rstrip("\x00")


def test_param_request_list_returns_every_param_once_with_count_and_index(
    link: tuple[VehicleThread, Gcs],
) -> None:
    vt, gcs = link
    expected = vt.call(lambda: [(p.name, p.value, p.param_type) for p in vt.vehicle.params])
    gcs.drain()
    gcs.mav.param_request_list_send(SYSID, AUTOPILOT)
    got: dict[int, Msg] = {}
    while len(got) < len(expected):
        m = gcs.recv("PARAM_VALUE", timeout_s=2.0)
        assert m.param_count == len(expected)
        assert m.param_index not in got
        got[m.param_index] = m
    assert sorted(got) == list(range(len(expected)))
    listed = [(_name(got[i].param_id), got[i].param_value, got[i].param_type) for i in range(len(expected))]
    assert [n for n, _, _ in listed] == [n for n, _, _ in expected]
    for (name, value, ptype), (_, exp_value, exp_type) in zip(listed, expected, strict=True):
        assert ptype == exp_type, name
        if exp_type == M.MAV_PARAM_TYPE_REAL32:
            assert value == pytest.approx(exp_value, rel=1e-6), name
    assert dict((n, v) for n, v, _ in listed)["MIS_TAKEOFF_ALT"] == 10.0
    assert gcs.silent("PARAM_VALUE", 0.3)  # each once, nothing after the last


def test_pymavlinks_own_parameter_download_completes_with_the_full_count(
    link: tuple[VehicleThread, Gcs],
) -> None:
    """mavutil's param_fetch_all and its per-vehicle `params` dict, as a pymavlink script
    downloads PX4's parameters: every name the table has arrives."""
    vt, gcs = link
    count = vt.call(lambda: len(vt.vehicle.params))
    names = set(vt.call(lambda: [p.name for p in vt.vehicle.params]))
    assert count >= 1000
    gcs.recv("HEARTBEAT")  # mavutil learns the vehicle's system id from it
    gcs.conn.target_system, gcs.conn.target_component = SYSID, AUTOPILOT
    gcs.conn.param_fetch_all()
    deadline = time.monotonic() + 5.0
    while len(gcs.conn.params) < count:
        assert time.monotonic() < deadline, f"{len(gcs.conn.params)} of {count} after 5 s"
        gcs.conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
    assert set(gcs.conn.params) == names
    assert gcs.conn.param("MPC_XY_CRUISE") == pytest.approx(VehicleSpec().cruise_airspeed_m_s)


def test_param_set_echoes_param_value_and_read_by_name_and_index(link: tuple[VehicleThread, Gcs]) -> None:
    vt, gcs = link
    count = vt.call(lambda: len(vt.vehicle.params))
    index = vt.call(lambda: vt.vehicle.params.index_of("MIS_TAKEOFF_ALT"))
    gcs.mav.param_set_send(SYSID, AUTOPILOT, b"MIS_TAKEOFF_ALT", 15.5, M.MAV_PARAM_TYPE_REAL32)
    echo = gcs.recv("PARAM_VALUE", lambda m: _name(m.param_id) == "MIS_TAKEOFF_ALT")
    assert echo.param_value == 15.5
    assert echo.param_type == M.MAV_PARAM_TYPE_REAL32
    assert (echo.param_count, echo.param_index) == (count, index)
    assert vt.call(lambda: (vt.vehicle.params["MIS_TAKEOFF_ALT"], vt.vehicle.takeoff_alt_m)) == (15.5, 15.5)

    gcs.mav.param_request_read_send(SYSID, AUTOPILOT, b"MIS_TAKEOFF_ALT", -1)
    by_name = gcs.recv("PARAM_VALUE")
    assert (_name(by_name.param_id), by_name.param_value, by_name.param_index) == (
        "MIS_TAKEOFF_ALT",
        15.5,
        index,
    )

    last = count - 1
    last_name = vt.call(lambda: vt.vehicle.params.by_index(last).name)  # type: ignore[union-attr]
    gcs.mav.param_request_read_send(SYSID, AUTOPILOT, b"", last)
    by_index = gcs.recv("PARAM_VALUE")
    assert (_name(by_index.param_id), by_index.param_index, by_index.param_count) == (last_name, last, count)

    gcs.mav.param_set_send(SYSID, AUTOPILOT, b"NO_SUCH_PARAM", 1.0, M.MAV_PARAM_TYPE_REAL32)
    gcs.mav.param_request_read_send(SYSID, AUTOPILOT, b"", count)  # out of range
    assert gcs.silent("PARAM_VALUE", 0.3)


def _int32_bytewise(value: float) -> int:
    i: int = struct.unpack("<i", struct.pack("<f", value))[0]
    return i


def _float_bytewise(value: int) -> float:
    f: float = struct.unpack("<f", struct.pack("<i", value))[0]
    return f


def test_int32_params_are_encoded_bytewise_as_px4_does(link: tuple[VehicleThread, Gcs]) -> None:
    vt, gcs = link
    gcs.mav.param_request_read_send(SYSID, AUTOPILOT, b"COM_LOW_BAT_ACT", -1)
    m = gcs.recv("PARAM_VALUE")
    assert m.param_type == M.MAV_PARAM_TYPE_INT32
    assert _int32_bytewise(m.param_value) == 3
    # MAVSDK's set_param_int(COM_LOW_BAT_ACT, 2) sends the int's bytes in the float.
    gcs.mav.param_set_send(SYSID, AUTOPILOT, b"COM_LOW_BAT_ACT", _float_bytewise(2), M.MAV_PARAM_TYPE_INT32)
    echo = gcs.recv("PARAM_VALUE", lambda m: _name(m.param_id) == "COM_LOW_BAT_ACT")
    assert _int32_bytewise(echo.param_value) == 2
    assert vt.call(lambda: vt.vehicle.params["COM_LOW_BAT_ACT"]) == 2


# ---- missions ----


@dataclass(frozen=True)
class Item:
    """A MISSION_ITEM_INT's fields (floats exact in float32, so they come back bit for bit)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int = M.MAV_MISSION_TYPE_MISSION

    def encode(self, mav: Any) -> Msg:
        return mav.mission_item_int_encode(SYSID, AUTOPILOT, *astuple(self))

    @classmethod
    def of(cls, m: Msg) -> Item:
        return cls(*(getattr(m, f) for f in cls.__dataclass_fields__))

    def key(self) -> tuple[object, ...]:
        """For equality with NaN fields (the yaw clients leave unset)."""
        return tuple("nan" if isinstance(v, float) and math.isnan(v) else v for v in astuple(self))


def waypoint(seq: int, lat: float, lon: float, alt_m: float, **fields: Any) -> Item:
    base: dict[str, Any] = {
        "seq": seq,
        "frame": M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        "command": M.MAV_CMD_NAV_WAYPOINT,
        "current": 1 if seq == 0 else 0,
        "autocontinue": 1,
        "param1": 0.0,
        "param2": 2.0,
        "param3": 0.0,
        "param4": math.nan,
        "x": deg_to_e7(lat),
        "y": deg_to_e7(lon),
        "z": alt_m,
    }
    base.update(fields)
    return Item(**base)


PLAN = [
    waypoint(0, 47.3980000, 8.5460000, 20.0),
    waypoint(1, 47.3985000, 8.5465000, 25.5, frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT, param1=1.5),
    waypoint(2, 47.3981234, 8.5471234, 30.25, param2=5.0, param4=90.0),
    Item(3, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0, 1, 0.0, 0.0, 0.0, 0.0, 0, 0, 0.0),
]


@dataclass
class Upload:
    ack: Msg
    requests: list[int]
    request_times: list[float]


def upload(
    gcs: Gcs,
    items: list[Item],
    *,
    ignore_first_request_for: int | None = None,
    duplicate_item: int | None = None,
    timeout_s: float = 5.0,
) -> Upload:
    """MISSION_COUNT, then answer each MISSION_REQUEST_INT until the vehicle ACKs."""
    gcs.drain()
    gcs.mav.mission_count_send(SYSID, AUTOPILOT, len(items), M.MAV_MISSION_TYPE_MISSION)
    requests: list[int] = []
    times: list[float] = []
    deadline = time.monotonic() + timeout_s
    while True:
        m = gcs.recv(
            ["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], timeout_s=deadline - time.monotonic()
        )
        assert (m.target_system, m.target_component) == (GCS_SYSID, GCS_COMPID)
        assert m.mission_type == M.MAV_MISSION_TYPE_MISSION
        if m.get_type() == "MISSION_ACK":
            return Upload(m, requests, times)
        assert m.get_type() == "MISSION_REQUEST_INT"  # MISSION_INT capable: never the float request
        requests.append(m.seq)
        times.append(time.monotonic())
        if m.seq == ignore_first_request_for:
            ignore_first_request_for = None  # lost on the way: say nothing this once
            continue
        gcs.mav.send(items[m.seq].encode(gcs.mav))
        if m.seq == duplicate_item:
            duplicate_item = None
            gcs.mav.send(items[m.seq].encode(gcs.mav))


def seq_is(seq: int) -> Callable[[Msg], bool]:
    return lambda m: bool(m.seq == seq)


def download(gcs: Gcs) -> list[Item]:
    gcs.drain()
    gcs.mav.mission_request_list_send(SYSID, AUTOPILOT, M.MAV_MISSION_TYPE_MISSION)
    count = gcs.recv("MISSION_COUNT")
    assert (count.target_system, count.target_component) == (GCS_SYSID, GCS_COMPID)
    items = []
    for seq in range(count.count):
        gcs.mav.mission_request_int_send(SYSID, AUTOPILOT, seq, M.MAV_MISSION_TYPE_MISSION)
        items.append(Item.of(gcs.recv("MISSION_ITEM_INT", seq_is(seq))))
    gcs.mav.mission_ack_send(SYSID, AUTOPILOT, M.MAV_MISSION_ACCEPTED, M.MAV_MISSION_TYPE_MISSION)
    return items


def keys(items: list[Item]) -> list[tuple[object, ...]]:
    return [it.key() for it in items]


def test_mission_upload_then_download_echoes_every_field(link: tuple[VehicleThread, Gcs]) -> None:
    vt, gcs = link
    up = upload(gcs, PLAN)
    assert up.ack.type == M.MAV_MISSION_ACCEPTED
    assert up.requests == [0, 1, 2, 3]
    assert vt.call(lambda: len(vt.vehicle.missions.mission)) == len(PLAN)
    assert keys(download(gcs)) == keys(PLAN)


def test_a_dropped_mission_request_is_re_sent_after_half_a_second(link: tuple[VehicleThread, Gcs]) -> None:
    vt, gcs = link
    up = upload(gcs, PLAN, ignore_first_request_for=1)
    assert up.ack.type == M.MAV_MISSION_ACCEPTED
    assert up.requests == [0, 1, 1, 2, 3]
    assert 0.4 <= up.request_times[2] - up.request_times[1] < 1.5
    assert vt.call(lambda: vt.vehicle.missions.requests_resent) == 1
    assert keys(download(gcs)) == keys(PLAN)


def test_a_duplicated_mission_item_is_harmless(link: tuple[VehicleThread, Gcs]) -> None:
    vt, gcs = link
    up = upload(gcs, PLAN, duplicate_item=0)
    assert up.ack.type == M.MAV_MISSION_ACCEPTED
    assert up.requests[:2] == [0, 1]
    assert vt.call(lambda: [it.seq for it in vt.vehicle.missions.mission]) == [0, 1, 2, 3]
    assert keys(download(gcs)) == keys(PLAN)


@pytest.mark.parametrize(
    ("bad", "result"),
    [
        (waypoint(1, 95.0, 8.5465, 25.0), M.MAV_MISSION_INVALID_PARAM5_X),
        (waypoint(1, 47.3985, 8.5465, 25.0, frame=M.MAV_FRAME_LOCAL_NED), M.MAV_MISSION_UNSUPPORTED_FRAME),
    ],
    ids=["latitude-95", "local-ned-waypoint"],
)
def test_a_bad_item_gets_its_specific_error_and_keeps_the_old_mission(
    link: tuple[VehicleThread, Gcs], bad: Item, result: int
) -> None:
    _, gcs = link
    assert upload(gcs, PLAN).ack.type == M.MAV_MISSION_ACCEPTED
    up = upload(gcs, [PLAN[0], bad, PLAN[2], PLAN[3]])
    assert up.ack.type == result
    assert up.requests == [0, 1]  # ends at the bad item
    assert keys(download(gcs)) == keys(PLAN)


def test_mission_clear_all_acks_and_leaves_no_items(link: tuple[VehicleThread, Gcs]) -> None:
    _, gcs = link
    assert upload(gcs, PLAN).ack.type == M.MAV_MISSION_ACCEPTED
    gcs.drain()
    gcs.mav.mission_clear_all_send(SYSID, AUTOPILOT, M.MAV_MISSION_TYPE_MISSION)
    ack = gcs.recv("MISSION_ACK")
    assert (ack.type, ack.mission_type) == (M.MAV_MISSION_ACCEPTED, M.MAV_MISSION_TYPE_MISSION)
    assert download(gcs) == []


def test_mission_set_current_is_confirmed_by_mission_current(link: tuple[VehicleThread, Gcs]) -> None:
    vt, gcs = link
    assert upload(gcs, PLAN).ack.type == M.MAV_MISSION_ACCEPTED
    gcs.drain()
    gcs.mav.mission_set_current_send(SYSID, AUTOPILOT, 2)
    current = gcs.recv("MISSION_CURRENT", seq_is(2), timeout_s=1.0)
    assert current.total == len(PLAN)
    assert vt.call(lambda: vt.vehicle.mission_seq) == 2


def test_nack_fault_refuses_the_next_upload_with_its_code(link: tuple[VehicleThread, Gcs]) -> None:
    vt, gcs = link

    def arm_fault() -> None:
        vt.vehicle.faults.nack_next_uploads = 1
        vt.vehicle.faults.nack_code = M.MAV_MISSION_DENIED

    vt.call(arm_fault)
    up = upload(gcs, PLAN)
    assert up.ack.type == M.MAV_MISSION_DENIED == vt.call(lambda: vt.vehicle.faults.nack_code)
    assert up.requests == []
    assert upload(gcs, PLAN).ack.type == M.MAV_MISSION_ACCEPTED  # once only


# ---- commands ----


def test_request_message_autopilot_version_has_mission_int_and_mavlink2(
    link: tuple[VehicleThread, Gcs],
) -> None:
    _, gcs = link
    ack = gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    assert (ack.get_srcSystem(), ack.get_srcComponent()) == (SYSID, AUTOPILOT)
    assert (ack.target_system, ack.target_component) in ((0, 0), (GCS_SYSID, GCS_COMPID))
    version = gcs.recv("AUTOPILOT_VERSION")
    assert version.capabilities & M.MAV_PROTOCOL_CAPABILITY_MISSION_INT == 4
    assert version.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 == 8192


def test_request_message_home_position(link: tuple[VehicleThread, Gcs]) -> None:
    _, gcs = link
    ack = gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    home = gcs.recv("HOME_POSITION")
    assert home.latitude == deg_to_e7(ORIGIN.lat_deg)
    assert home.longitude == deg_to_e7(ORIGIN.lon_deg)
    assert home.altitude == int(ORIGIN.alt_m * 1000)


def test_an_unknown_command_is_unsupported(link: tuple[VehicleThread, Gcs]) -> None:
    vt, gcs = link
    assert gcs.command(31000).result == M.MAV_RESULT_UNSUPPORTED
    assert vt.call(lambda: vt.vehicle.counters.commands_unsupported) == 1


def test_deny_fault_denies_one_command_then_accepts(link: tuple[VehicleThread, Gcs]) -> None:
    vt, gcs = link
    vt.call(lambda: setattr(vt.vehicle.faults, "deny_next_commands", 1))
    version = M.MAVLINK_MSG_ID_AUTOPILOT_VERSION
    assert gcs.command(M.MAV_CMD_REQUEST_MESSAGE, version).result == M.MAV_RESULT_DENIED
    assert gcs.command(M.MAV_CMD_REQUEST_MESSAGE, version).result == M.MAV_RESULT_ACCEPTED
    assert vt.call(lambda: vt.vehicle.counters.commands_denied) == 1


def test_set_message_interval_sets_the_global_position_rate(link: tuple[VehicleThread, Gcs]) -> None:
    _, gcs = link
    ack = gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 50_000)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    gcs.drain()
    window_s = 2.0
    rate_hz = len(gcs.collect("GLOBAL_POSITION_INT", window_s)) / window_s
    assert 15.0 <= rate_hz <= 25.0


def test_arming_is_denied_below_the_low_battery_threshold(link: tuple[VehicleThread, Gcs]) -> None:
    vt, gcs = link
    assert vt.call(lambda: vt.vehicle.params["BAT_LOW_THR"]) > 0.1
    vt.call(lambda: vt.vehicle.set_soc(0.1))
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_DENIED
    assert not vt.call(lambda: vt.vehicle.armed)
    vt.call(lambda: vt.vehicle.set_soc(1.0))
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
    gcs.drain()
    assert gcs.recv("HEARTBEAT").base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == M.MAV_RESULT_ACCEPTED


def test_do_set_mode_shows_in_the_next_heartbeat(link: tuple[VehicleThread, Gcs]) -> None:
    _, gcs = link
    for (main, sub), custom, label in (((3, 0), 196608, "POSCTL"), ((4, 3), 50593792, "LOITER")):
        flag = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert gcs.command(M.MAV_CMD_DO_SET_MODE, flag, main, sub).result == M.MAV_RESULT_ACCEPTED
        hb = gcs.recv("HEARTBEAT")
        assert hb.custom_mode == custom
        assert mavutil.mode_string_v10(hb) == label


# ---- flight ----


def test_takeoff_reaches_mis_takeoff_alt_then_lands_and_disarms() -> None:
    with connected(speedup=20.0) as (vt, gcs):
        for msg_id, hz in (
            (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 20.0),
            (M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 20.0),
            (M.MAVLINK_MSG_ID_HEARTBEAT, 10.0),
        ):
            assert (
                gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz).result == M.MAV_RESULT_ACCEPTED
            )
        gcs.mav.param_set_send(SYSID, AUTOPILOT, b"MIS_TAKEOFF_ALT", 8.0, M.MAV_PARAM_TYPE_REAL32)
        assert gcs.recv("PARAM_VALUE", lambda m: _name(m.param_id) == "MIS_TAKEOFF_ALT").param_value == 8.0
        assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
        nan = math.nan
        assert gcs.command(M.MAV_CMD_NAV_TAKEOFF, *[nan] * 7).result == M.MAV_RESULT_ACCEPTED

        top = gcs.recv("GLOBAL_POSITION_INT", lambda m: m.relative_alt >= 7950, timeout_s=5.0)
        assert top.relative_alt <= 8050
        assert abs(top.alt - int((ORIGIN.alt_m + 8.0) * 1000)) <= 50
        air = gcs.recv("EXTENDED_SYS_STATE", lambda m: m.landed_state == M.MAV_LANDED_STATE_IN_AIR)
        assert air.vtol_state == M.MAV_VTOL_STATE_UNDEFINED
        hold = gcs.recv("HEARTBEAT", lambda m: mavutil.mode_string_v10(m) == "LOITER")
        assert hold.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        gcs.drain()
        assert max(m.relative_alt for m in gcs.collect("GLOBAL_POSITION_INT", 0.3)) <= 8050  # no overshoot

        assert gcs.command(M.MAV_CMD_NAV_LAND, *[nan] * 7).result == M.MAV_RESULT_ACCEPTED
        gcs.recv(
            "EXTENDED_SYS_STATE", lambda m: m.landed_state == M.MAV_LANDED_STATE_ON_GROUND, timeout_s=5.0
        )
        disarmed = gcs.recv(
            "HEARTBEAT", lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, timeout_s=3.0
        )
        assert mavutil.mode_string_v10(disarmed) == "LAND"
        assert gcs.recv("GLOBAL_POSITION_INT").relative_alt == 0
        assert not vt.call(lambda: vt.vehicle.crashed)


# ---- signing ----


def test_signed_client_is_answered_and_unsigned_commands_are_ignored() -> None:
    with connected(signing=SigningConfig(KEY), client_key=KEY) as (vt, gcs):
        v = vt.vehicle
        ack = gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        assert ack.get_signed()
        gcs.mav.param_request_read_send(SYSID, AUTOPILOT, b"MIS_TAKEOFF_ALT", -1)
        assert gcs.recv("PARAM_VALUE").param_value == 10.0
        commands = vt.call(lambda: v.counters.commands)

        vport = v.local_address[1]
        for key in (None, bytes(32)):  # unsigned, then signed with the wrong key
            intruder = mavutil.mavlink_connection(
                f"udpout:{HOST}:{vport}", source_system=GCS_SYSID, source_component=191
            )
            try:
                if key is not None:
                    intruder.setup_signing(key, sign_outgoing=True)
                rejected = vt.call(lambda: v.codec.stats.rejected_signature)
                intruder.mav.command_long_send(
                    SYSID, AUTOPILOT, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
                )
                intruder.mav.command_long_send(
                    SYSID,
                    AUTOPILOT,
                    M.MAV_CMD_REQUEST_MESSAGE,
                    0,
                    M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                    0,
                    0,
                    0,
                    0,
                    0,
                    0,
                )
                intruder.mav.param_set_send(
                    SYSID, AUTOPILOT, b"MIS_TAKEOFF_ALT", 99.0, M.MAV_PARAM_TYPE_REAL32
                )
                # The vehicle neither answers the intruder nor turns its telemetry to it ...
                assert intruder.recv_match(blocking=True, timeout=0.5) is None
                # ... and the signed ground station still hears it.
                gcs.drain()
                gcs.recv("GLOBAL_POSITION_INT", timeout_s=1.0)
            finally:
                intruder.close()
            assert vt.call(lambda: v.codec.stats.rejected_signature) - rejected == 3
        assert vt.call(lambda: (v.counters.commands, v.armed, v.params["MIS_TAKEOFF_ALT"])) == (
            commands,
            False,
            10.0,
        )


def test_a_replayed_stale_signed_stream_is_refused() -> None:
    """A new stream whose signing timestamps are minutes old is a replay (MAVLink 2 signing)."""
    with connected(signing=SigningConfig(KEY), client_key=KEY) as (vt, gcs):
        v = vt.vehicle
        vport = v.local_address[1]
        now = int((time.time() - 1420070400) * SIGNING_UNITS_PER_S)
        stale = mavutil.mavlink_connection(f"udpout:{HOST}:{vport}", source_system=250, source_component=190)
        try:
            stale.setup_signing(
                KEY, sign_outgoing=True, initial_timestamp=now - 10 * 60 * SIGNING_UNITS_PER_S
            )
            rejected = vt.call(lambda: v.codec.stats.rejected_signature)
            stale.mav.command_long_send(
                SYSID, AUTOPILOT, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
            )
            assert stale.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5) is None
        finally:
            stale.close()
        assert vt.call(lambda: v.codec.stats.rejected_signature) - rejected == 1
        assert not vt.call(lambda: v.armed)
        assert (
            gcs.command(M.MAV_CMD_REQUEST_MESSAGE, 0).result == M.MAV_RESULT_ACCEPTED
        )  # the live one is fine


def test_a_client_that_joins_late_accepts_the_vehicles_signatures() -> None:
    """Signing timestamps follow the clock: had they only counted frames, they would lag
    it by minutes after a while of uptime, and a client that connects then refuses a new
    stream more than a minute old."""
    with connected(signing=SigningConfig(KEY), client_key=KEY) as (vt, gcs):
        v = vt.vehicle
        # Where a frame counter would be after a few minutes of uptime.
        rewind = 5 * 60 * SIGNING_UNITS_PER_S
        vt.call(lambda: setattr(v.mav.signing, "timestamp", v.mav.signing.timestamp - rewind))
        late = Gcs(
            mavutil.mavlink_connection(
                f"udpout:{HOST}:{v.local_address[1]}", source_system=GCS_SYSID, source_component=191
            )
        )
        try:
            late.conn.setup_signing(KEY, sign_outgoing=True)
            ack = late.command(M.MAV_CMD_REQUEST_MESSAGE, 0)
            assert ack.result == M.MAV_RESULT_ACCEPTED
            assert ack.get_signed()
            assert late.recv("HEARTBEAT").get_signed()
        finally:
            late.conn.close()
