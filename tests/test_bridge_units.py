"""mavlink_bridge in small pieces: PX4 mode names, mission items, error messages, link URLs,
and a tcp:// link through a relay to a mock vehicle's UDP socket."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import socket
import sys
from typing import Any, cast

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge import (
    BridgeError,
    ChangeSpeed,
    CommandDenied,
    CommandError,
    CommandFailed,
    CommandTemporarilyRejected,
    CommandTimeout,
    CommandUnsupported,
    Land,
    Link,
    LinkError,
    LoiterTime,
    MissionItem,
    MissionTimeout,
    MissionTransferError,
    Px4Mode,
    RawItem,
    ReturnToLaunch,
    Takeoff,
    VehicleNotFoundError,
    VehicleState,
    Waypoint,
    connect,
    parse_px4_mode,
)
from mavlink_bridge.errors import command_error
from mavlink_bridge.items import from_raw, to_raw
from mock_vehicle.px4.fleet import MockFleet
from mock_vehicle.scenarios import generate

M = mavlink2
HOST = "127.0.0.1"
NAN = math.nan


# ---- PX4 modes ----


@pytest.mark.parametrize(
    ("name", "mode"),
    [
        ("AUTO.MISSION", Px4Mode.MISSION),
        ("mission", Px4Mode.MISSION),
        ("AUTO.LOITER", Px4Mode.HOLD),
        ("loiter", Px4Mode.HOLD),
        ("hold", Px4Mode.HOLD),
        (" Hold ", Px4Mode.HOLD),
        ("AUTO.HOLD", Px4Mode.HOLD),
        ("RTL", Px4Mode.RTL),
        ("AUTO.RTL", Px4Mode.RTL),
        ("return", Px4Mode.RTL),
        ("AUTO.TAKEOFF", Px4Mode.TAKEOFF),
        ("takeoff", Px4Mode.TAKEOFF),
        ("AUTO.LAND", Px4Mode.LAND),
        ("land", Px4Mode.LAND),
        ("POSCTL", Px4Mode.POSCTL),
        ("position", Px4Mode.POSCTL),
        ("ALTCTL", Px4Mode.ALTCTL),
        ("altitude", Px4Mode.ALTCTL),
        ("manual", Px4Mode.MANUAL),
        ("OFFBOARD", Px4Mode.OFFBOARD),
    ],
)
def test_parse_px4_mode_names(name: str, mode: Px4Mode) -> None:
    assert parse_px4_mode(name) is mode


@pytest.mark.parametrize("mode", list(Px4Mode))
def test_every_mode_parses_from_its_name_and_label_and_custom_mode(mode: Px4Mode) -> None:
    assert parse_px4_mode(mode.name) is mode
    assert parse_px4_mode(mode.label) is mode
    assert parse_px4_mode(mode.label.lower()) is mode
    assert Px4Mode.from_custom_mode(mode.custom_mode) is mode


def test_px4_custom_mode_layout() -> None:
    assert Px4Mode.MISSION.custom_mode == (4 << 16) | (4 << 24)
    assert Px4Mode.from_main_sub(4, 0) is Px4Mode.HOLD  # AUTO with no sub mode
    assert Px4Mode.from_main_sub(9, 9) is None
    assert Px4Mode.MISSION.is_auto
    assert not Px4Mode.POSCTL.is_auto


@pytest.mark.parametrize("name", ["", "AUTO", "AUTO.", "FOO", "AUTO.FOO", "acro"])
def test_parse_px4_mode_rejects_unknown_names(name: str) -> None:
    with pytest.raises(ValueError, match="unknown PX4 mode") as info:
        parse_px4_mode(name)
    text = str(info.value)
    assert repr(name) in text
    assert "AUTO.MISSION" in text  # it lists the known ones
    assert "AUTO.LOITER" in text


# ---- mission items ----


def same_number(got: Any, want: Any) -> bool:
    if isinstance(got, float) or isinstance(want, float):
        g, w = float(got), float(want)
        if math.isnan(g) or math.isnan(w):
            return math.isnan(g) and math.isnan(w)
        return math.isclose(g, w, rel_tol=0.0, abs_tol=1e-7)  # degE7 rounding
    return bool(got == want)


def assert_same_item(got: MissionItem, want: MissionItem) -> None:
    assert type(got) is type(want), (got, want)
    for f in dataclasses.fields(want):
        assert same_number(getattr(got, f.name), getattr(want, f.name)), (f.name, got, want)


LAT, LON = 47.3977419, 8.5455939
FRAME_REL = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT

ITEMS: list[tuple[MissionItem, int, int]] = [
    (
        Waypoint(LAT, LON, 30.0, hold_s=2.0, acceptance_radius_m=3.0, yaw_deg=45.0),
        M.MAV_CMD_NAV_WAYPOINT,
        FRAME_REL,
    ),
    (Waypoint(-33.8688, 151.2093, 12.5), M.MAV_CMD_NAV_WAYPOINT, FRAME_REL),
    (Takeoff(10.0), M.MAV_CMD_NAV_TAKEOFF, FRAME_REL),
    (Takeoff(25.0, LAT, LON), M.MAV_CMD_NAV_TAKEOFF, FRAME_REL),
    (Land(), M.MAV_CMD_NAV_LAND, FRAME_REL),
    (Land(LAT, -LON), M.MAV_CMD_NAV_LAND, FRAME_REL),
    (ReturnToLaunch(), M.MAV_CMD_NAV_RETURN_TO_LAUNCH, M.MAV_FRAME_MISSION),
    (ChangeSpeed(7.5), M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_FRAME_MISSION),
    (ChangeSpeed(3.0, ground_speed=False), M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_FRAME_MISSION),
    (LoiterTime(LAT, LON, 40.0, time_s=12.0), M.MAV_CMD_NAV_LOITER_TIME, FRAME_REL),
    (RawItem(M.MAV_CMD_DO_SET_SERVO, M.MAV_FRAME_MISSION, 9.0, 1500.0), M.MAV_CMD_DO_SET_SERVO, 2),
    (
        RawItem(M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_GLOBAL_INT, 0, 0, 0, NAN, 473977419, 85455939, 520.0),
        M.MAV_CMD_NAV_WAYPOINT,
        M.MAV_FRAME_GLOBAL_INT,
    ),
]


@pytest.mark.parametrize(("item", "command", "frame"), ITEMS, ids=[type(i[0]).__name__ for i in ITEMS])
def test_mission_item_round_trips_through_raw(item: MissionItem, command: int, frame: int) -> None:
    raw = to_raw(item)
    assert raw.command == command
    assert raw.frame == frame
    assert_same_item(from_raw(raw), item)
    assert_same_item(to_raw(from_raw(raw)), raw)


def test_mission_item_raw_fields() -> None:
    raw = to_raw(Waypoint(LAT, LON, 30.0, hold_s=2.0, acceptance_radius_m=3.0, yaw_deg=45.0))
    assert (raw.param1, raw.param2, raw.param4) == (2.0, 3.0, 45.0)
    assert (raw.x, raw.y, raw.z) == (473977419, 85455939, 30.0)
    assert raw.autocontinue == 1
    takeoff = to_raw(Takeoff(10.0))
    assert (takeoff.x, takeoff.y, takeoff.z) == (0, 0, 10.0)  # NaN position: where it is
    assert math.isnan(takeoff.param4)
    speed = to_raw(ChangeSpeed(7.5, ground_speed=False))
    assert (speed.param1, speed.param2, speed.param3) == (0.0, 7.5, -1.0)
    loiter = to_raw(LoiterTime(LAT, LON, 40.0, time_s=12.0))
    assert loiter.param1 == 12.0


def test_to_raw_rejects_what_is_not_an_item() -> None:
    with pytest.raises(TypeError, match="not a mission item"):
        to_raw("waypoint")  # type: ignore[arg-type]


def test_unknown_or_absolute_frame_items_stay_raw() -> None:
    absolute = RawItem(M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_GLOBAL_INT, x=473977419, y=85455939, z=520.0)
    assert from_raw(absolute) is absolute


@given(
    lat=st.floats(-90.0, 90.0).filter(lambda v: abs(v) >= 1e-6),
    lon=st.floats(-180.0, 180.0).filter(lambda v: abs(v) >= 1e-6),
    alt=st.floats(-500.0, 10_000.0),
    hold=st.floats(0.0, 3600.0),
    radius=st.floats(0.0, 100.0),
)
def test_waypoint_round_trip_property(lat: float, lon: float, alt: float, hold: float, radius: float) -> None:
    wp = Waypoint(lat, lon, alt, hold_s=hold, acceptance_radius_m=radius)
    assert_same_item(from_raw(to_raw(wp)), wp)


# ---- error messages ----


@pytest.mark.parametrize(
    ("result", "cls", "name"),
    [
        (M.MAV_RESULT_TEMPORARILY_REJECTED, CommandTemporarilyRejected, "MAV_RESULT_TEMPORARILY_REJECTED"),
        (M.MAV_RESULT_DENIED, CommandDenied, "MAV_RESULT_DENIED"),
        (M.MAV_RESULT_UNSUPPORTED, CommandUnsupported, "MAV_RESULT_UNSUPPORTED"),
        (M.MAV_RESULT_FAILED, CommandFailed, "MAV_RESULT_FAILED"),
        (M.MAV_RESULT_COMMAND_INT_ONLY, CommandFailed, "MAV_RESULT_COMMAND_INT_ONLY"),
    ],
)
def test_command_errors_name_the_command_and_the_result(result: int, cls: type, name: str) -> None:
    err = command_error(M.MAV_CMD_NAV_TAKEOFF, result)
    assert type(err) is cls
    assert isinstance(err, CommandError)
    assert isinstance(err, BridgeError)
    assert (err.command, err.result) == (M.MAV_CMD_NAV_TAKEOFF, result)
    assert str(err) == f"MAV_CMD_NAV_TAKEOFF (22) failed: {name} ({result})"


def test_unknown_enum_values_are_printed_as_numbers() -> None:
    assert str(CommandFailed(59_999, 77)) == "59999 (59999) failed: 77 (77)"
    assert "mission upload failed: 99" in str(MissionTransferError("upload", 99))


def test_timeout_and_mission_error_messages() -> None:
    timeout = CommandTimeout(M.MAV_CMD_COMPONENT_ARM_DISARM, 3, 0.1)
    assert str(timeout) == "MAV_CMD_COMPONENT_ARM_DISARM (400): no COMMAND_ACK after 3 attempts of 0.1 s"
    assert (timeout.command, timeout.attempts) == (400, 3)
    assert isinstance(timeout, BridgeError)
    assert not isinstance(timeout, CommandError)

    nack = MissionTransferError("upload", M.MAV_MISSION_NO_SPACE)
    assert str(nack) == "mission upload failed: MAV_MISSION_NO_SPACE"
    assert nack.code == 4
    detailed = MissionTransferError(
        "download", M.MAV_MISSION_INVALID_SEQUENCE, M.MAV_MISSION_TYPE_FENCE, "seq 7"
    )
    assert str(detailed) == "mission download failed: MAV_MISSION_INVALID_SEQUENCE (seq 7)"
    assert detailed.mission_type == M.MAV_MISSION_TYPE_FENCE

    silent = MissionTimeout("clear", detail="no answer after 6 tries")
    assert isinstance(silent, MissionTransferError)
    assert silent.code is None
    assert str(silent) == "mission clear failed: timeout (no answer after 6 tries)"

    missing = VehicleNotFoundError(7, 2.5)
    assert str(missing) == "no heartbeat from system 7 within 2.5 s"
    assert (missing.system_id, missing.timeout_s) == (7, 2.5)


# ---- link URLs ----


@pytest.mark.parametrize(
    "url", ["http://127.0.0.1:14550", "udp6://127.0.0.1:14550", "127.0.0.1:14550", "bluetooth://x"]
)
async def test_unsupported_scheme_raises_link_error(url: str) -> None:
    with pytest.raises(LinkError, match="unsupported scheme"):
        async with connect(url):
            pass


@pytest.mark.parametrize("url", ["udpin://127.0.0.1", "udpin://:14550", "tcp://localhost:port", "udpout://"])
async def test_bad_address_raises_link_error(url: str) -> None:
    with pytest.raises(LinkError, match="expected HOST:PORT"):
        async with connect(url):
            pass


async def test_serial_without_pyserial_asyncio_raises_link_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "serial_asyncio", None)  # import fails, installed or not
    with pytest.raises(LinkError, match="pyserial-asyncio") as info:
        async with connect("serial:///dev/ttyUSB0?baud=57600"):
            pass
    assert isinstance(info.value, BridgeError)
    assert isinstance(info.value.__cause__, ImportError)


async def test_tcp_connection_refused_raises_link_error() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((HOST, 0))
        port = s.getsockname()[1]  # closed again: nobody listens there
    with pytest.raises(LinkError, match="cannot open"):
        async with connect(f"tcp://{HOST}:{port}"):
            pass


# ---- tcp:// through a relay to a mock vehicle ----


class MavlinkFramer:
    """Cuts a byte stream into whole MAVLink 1/2 frames (the relay sends one per datagram)."""

    def __init__(self) -> None:
        self.buf = bytearray()

    def feed(self, chunk: bytes) -> list[bytes]:
        self.buf += chunk
        frames: list[bytes] = []
        while self.buf:
            if self.buf[0] not in (0xFD, 0xFE):
                del self.buf[0]
                continue
            if len(self.buf) < 3:
                break
            if self.buf[0] == 0xFD:
                size = 12 + self.buf[1] + (13 if self.buf[2] & 0x01 else 0)
            else:
                size = 8 + self.buf[1]
            if len(self.buf) < size:
                break
            frames.append(bytes(self.buf[:size]))
            del self.buf[:size]
        return frames


class _RelayUdp(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.writers: list[asyncio.StreamWriter] = []
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.DatagramTransport, transport)  # not a subclass on 3.11

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        for w in self.writers:
            w.write(data)


def test_framer_handles_split_and_joined_frames() -> None:
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    a = mav.heartbeat_encode(2, 12, 0, 0, 3).pack(mav)
    b = mav.statustext_encode(6, b"hello").pack(mav)
    framer = MavlinkFramer()
    stream = b"\x00junk" + a + b
    out: list[bytes] = []
    for i in range(0, len(stream), 5):
        out += framer.feed(stream[i : i + 5])
    assert out == [a, b]


async def test_tcp_link_through_a_relay_to_a_mock_vehicle() -> None:
    loop = asyncio.get_running_loop()
    udp_transport, relay = await loop.create_datagram_endpoint(_RelayUdp, local_addr=(HOST, 0))
    relay_udp = udp_transport.get_extra_info("sockname")[:2]
    scenario = generate("baseline", 1, 0)
    tcp_chunks = 0
    try:
        async with MockFleet(scenario, (HOST, int(relay_udp[1])), count=1, speedup=10.0) as fleet:
            mock = fleet.vehicles[0]
            vehicle_addr = mock.local_address

            async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
                nonlocal tcp_chunks
                relay.writers.append(writer)
                framer = MavlinkFramer()
                try:
                    while chunk := await reader.read(4096):
                        tcp_chunks += 1
                        for frame in framer.feed(chunk):
                            udp_transport.sendto(frame, vehicle_addr)
                finally:
                    relay.writers.remove(writer)
                    writer.close()

            server = await asyncio.start_server(serve, HOST, 0)
            port = server.sockets[0].getsockname()[1]
            async with server, connect(f"tcp://{HOST}:{port}") as link:
                v = await link.vehicle(1, timeout_s=3.0)
                state = await v.wait_until(lambda s: not math.isnan(s.lat_deg) and s.healthy, 5.0)
                assert state.mode == "AUTO.LOITER"
                assert not state.armed
                assert state.link_up
                assert state.lat_deg == pytest.approx(scenario.origin.lat_deg, abs=0.1)
                assert state.lon_deg == pytest.approx(scenario.origin.lon_deg, abs=0.1)
                assert state.battery_remaining_pct > 50.0
                # Both ways: a parameter read and a command.
                assert await v.get_param("MIS_TAKEOFF_ALT") == pytest.approx(mock.params["MIS_TAKEOFF_ALT"])
                await v.arm()
                assert mock.armed
                assert link.stats.bad_frames == 0
                assert [x.system_id for x in link.vehicles()] == [1]
            assert tcp_chunks > 0
    finally:
        udp_transport.close()


# ---- the receive path: state records, WIND_COV, datagrams with several frames ----


def _frames(*encode: str, sysid: int = 7) -> list[bytes]:
    mav = M.MAVLink(None, srcSystem=sysid, srcComponent=1)
    builders: dict[str, Any] = {
        "heartbeat": lambda: mav.heartbeat_encode(2, 12, 129, 67371008, 4),
        "wind": lambda: mav.wind_cov_encode(1_000_000, 4.5, -2.0, 0.1, 0.36, 0.2, 30.0, 1.0, 1.0),
        "wind_unknown": lambda: mav.wind_cov_encode(2_000_000, NAN, NAN, NAN, NAN, NAN, NAN, NAN, NAN),
        "position": lambda: mav.global_position_int_encode(
            1, 473977420, 85455940, 518000, 30000, 120, -40, 0, 9000
        ),
        "reached": lambda: mav.mission_item_reached_encode(3),
    }
    return [builders[name]().pack(mav) for name in encode]


def test_wind_cov_reaches_the_vehicle_state() -> None:
    link = Link("udpin://127.0.0.1:0")  # fed by hand, never opened
    addr = (HOST, 14550)
    hb, wind = _frames("heartbeat", "wind")
    link._on_datagram(hb, addr)
    (vehicle,) = link.vehicles()
    assert math.isnan(vehicle.state.wind_north_m_s)  # nothing said yet
    link._on_datagram(wind, addr)
    s = vehicle.state
    # WIND_COV's wind_x / wind_y are north / east (NED).
    assert (s.wind_north_m_s, s.wind_east_m_s) == pytest.approx((4.5, -2.0))
    assert s.wind_var_horiz_m2_s2 == pytest.approx(0.36)
    (unknown,) = _frames("wind_unknown")
    link._on_datagram(unknown, addr)
    assert math.isnan(vehicle.state.wind_north_m_s)  # PX4's "not estimated": NaN, as sent


def test_one_datagram_with_several_frames_and_a_cut_one() -> None:
    link = Link("udpin://127.0.0.1:0")
    addr = (HOST, 14550)
    hb, pos, reached = _frames("heartbeat", "position", "reached")
    link._on_datagram(hb + pos + reached, addr)
    (vehicle,) = link.vehicles()
    assert vehicle.state.lat_deg == pytest.approx(47.397742)
    assert vehicle.messages_received == 3
    assert link.stats.bad_frames == 0
    link._on_datagram(pos[:-4], addr)  # truncated: dropped with its datagram, counted
    assert link.stats.bad_frames == 1
    link._on_datagram(reached, addr)  # the parser starts clean on the next one
    assert vehicle.messages_received == 4
    assert link.stats.frames_in == 4


def test_vehicle_state_evolve_is_replace() -> None:
    s = VehicleState(3, lat_deg=1.0, armed=True)
    changes: dict[str, Any] = {"lat_deg": 2.0, "mode": "AUTO.MISSION", "wind_east_m_s": 1.5}
    new = s.evolve(**changes)
    assert new == dataclasses.replace(s, **changes)
    assert hash(new) == hash(dataclasses.replace(s, **changes))
    assert s.lat_deg == 1.0  # the old record is untouched
    with pytest.raises(dataclasses.FrozenInstanceError):
        new.lat_deg = 5.0  # type: ignore[misc]
    with pytest.raises(TypeError, match="latitude"):
        s.evolve(latitude=2.0)
