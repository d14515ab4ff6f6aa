"""Fuzzing MAVLink input: the codec alone, then a running mock vehicle's UDP socket.

Inputs are random bytes and real frames (HEARTBEAT, COMMAND_LONG, MISSION_ITEM_INT,
PARAM_SET, …) with bits flipped, bytes overwritten, inserted, deleted or cut off —
as they come, which the CRC stops, and with the CRC made good again, which takes
the garbage past the parser into the vehicle's handlers.

One vehicle serves the module, on an asyncio loop in a background thread; the
tests send datagrams to it from a plain socket. After each batch: nothing escaped
into the loop or out of a handler, the vehicle's tasks still run, it still
answers a PING, and its codec counted exactly what a reference codec counts.

FUZZ_UNIT / FUZZ_LIVE (environment) raise the example counts for a deeper run.
"""

from __future__ import annotations

import math
import os
import socket
import struct
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, TypeVar

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2
from vehicle_thread import VehicleThread

from mavlink_bridge.codec import CodecStats, MavlinkCodec, SigningConfig
from mock_vehicle.geo import GeoOrigin
from mock_vehicle.px4.vehicle import VehicleSetup
from mock_vehicle.scenarios.model import VehicleSpec

M = mavlink2
T = TypeVar("T")
Msg = Any  # pymavlink messages are untyped

HOST = "127.0.0.1"
ORIGIN = GeoOrigin(47.397742, 8.545594, 488.0)
SYSID = 1
HEADER_LEN = 10  # MAVLink 2, unsigned
KEY = bytes(range(32))
UNIT = settings(max_examples=int(os.environ.get("FUZZ_UNIT", 500)), deadline=None)
LIVE = settings(
    max_examples=int(os.environ.get("FUZZ_LIVE", 100)),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)


# ---- frames ----


def _templates() -> list[bytes]:
    tx = MavlinkCodec(255, 190)
    mav = tx.mav
    nan = float("nan")
    msgs = [
        mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE),
        mav.command_long_encode(
            SYSID, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0
        ),
        mav.command_long_encode(SYSID, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 4, 3, nan, nan, nan, nan),
        mav.command_int_encode(
            SYSID,
            1,
            M.MAV_FRAME_GLOBAL_INT,
            M.MAV_CMD_DO_REPOSITION,
            0,
            0,
            -1,
            0,
            0,
            nan,
            473977420,
            85455940,
            500,
        ),
        mav.mission_item_int_encode(
            SYSID,
            1,
            0,
            M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            M.MAV_CMD_NAV_WAYPOINT,
            1,
            1,
            0,
            2,
            0,
            nan,
            473980000,
            85460000,
            20.0,
            M.MAV_MISSION_TYPE_MISSION,
        ),
        mav.mission_count_encode(SYSID, 1, 2, M.MAV_MISSION_TYPE_MISSION),
        mav.mission_request_int_encode(SYSID, 1, 0, M.MAV_MISSION_TYPE_MISSION),
        mav.param_set_encode(SYSID, 1, b"MIS_TAKEOFF_ALT", 12.5, M.MAV_PARAM_TYPE_REAL32),
        mav.param_request_read_encode(SYSID, 1, b"MPC_XY_CRUISE", -1),
        mav.ping_encode(1234, 7, 0, 0),
    ]
    return [tx.encode(m) for m in msgs]


TEMPLATES = _templates()


def reframe(frame: bytes, payload: bytes, header: bytes | None = None) -> bytes:
    """`frame` with another payload (and optionally sequence/system/component), its length
    and CRC made good: a well-formed frame of the same message id carrying garbage."""
    head = bytearray(frame[:HEADER_LEN])
    if header is not None:
        head[4:7] = header[:3].ljust(3, b"\x00")
    payload = payload[:255] or b"\x00"
    head[1] = len(payload)
    msg_id = head[7] | head[8] << 8 | head[9] << 16
    crc = M.x25crc(bytes(head[1:]) + payload + bytes([M.mavlink_map[msg_id].crc_extra]))
    return bytes(head) + payload + struct.pack("<H", crc.crc)


Mutation = tuple[str, int, int, bytes]

mutations: st.SearchStrategy[Mutation] = st.tuples(
    st.sampled_from(["flip", "set", "insert", "delete", "truncate"]),
    st.integers(0, 2**16),
    st.integers(0, 255),
    st.binary(min_size=1, max_size=8),
)


def mutate(data: bytes, muts: list[Mutation]) -> bytes:
    out = bytearray(data)
    for kind, pos, value, blob in muts:
        at = pos % (len(out) + 1)
        if kind == "flip" and out:
            out[at % len(out)] ^= 1 << (value % 8)
        elif kind == "set" and out:
            out[at % len(out)] = value
        elif kind == "insert":
            out[at:at] = blob
        elif kind == "delete":
            del out[at : at + 1 + value % 8]
        elif kind == "truncate":
            del out[at:]
    return bytes(out)


mutated_frames = st.builds(mutate, st.sampled_from(TEMPLATES), st.lists(mutations, min_size=1, max_size=4))


@st.composite
def crc_valid_mutants(draw: st.DrawFn) -> bytes:
    frame = draw(st.sampled_from(TEMPLATES))
    payload = frame[HEADER_LEN:-2]
    garbage = draw(
        st.one_of(
            st.builds(mutate, st.just(payload), st.lists(mutations, min_size=1, max_size=6)),
            st.binary(min_size=1, max_size=255),
        )
    )
    header = draw(st.none() | st.binary(min_size=3, max_size=3))
    return reframe(frame, garbage, header)


random_datagrams = st.binary(max_size=300)


# ---- the codec alone ----


def well_formed(m: Msg) -> bool:
    """A message of the dialect whose frame a strict (non-robust) parser accepts as is."""
    if m.get_type() == "BAD_DATA" or isinstance(m, M.MAVLink_unknown):
        return False
    cls = M.mavlink_map.get(m.get_msgId())
    if cls is None or not isinstance(m, cls):
        return False
    strict = M.MAVLink(None)
    return bool(strict.decode(bytearray(m.get_msgbuf())).get_type() == m.get_type())


def decode_checked(codec: MavlinkCodec, data: bytes) -> list[Msg]:
    before = CodecStats(**vars(codec.stats))
    out = codec.decode(data)
    s = codec.stats
    assert all(well_formed(m) for m in out), [m.get_type() for m in out]
    assert s.frames_in - before.frames_in == len(out)
    assert s.bytes_in - before.bytes_in == len(data)
    if data and not out:
        assert s.bad_frames > before.bad_frames  # nothing good in it: counted
    return out


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned-codec", "signing-codec"])
@UNIT
@given(data=st.one_of(random_datagrams, mutated_frames, st.lists(mutated_frames, max_size=4).map(b"".join)))
def test_decode_never_raises_and_returns_only_well_formed_messages(signed: bool, data: bytes) -> None:
    codec = MavlinkCodec(SYSID, 1, SigningConfig(KEY) if signed else None)
    out = decode_checked(codec, data)
    if signed:
        assert out == []  # none of it carries our signature
        return
    # Nothing carries over to the next datagram: a good frame after garbage still decodes.
    assert [m.get_type() for m in codec.decode(TEMPLATES[0])] == ["HEARTBEAT"]


@UNIT
@given(st.sampled_from(TEMPLATES), st.integers(0, 2**16), st.integers(0, 7))
def test_a_single_bit_error_in_payload_or_crc_is_always_rejected(frame: bytes, pos: int, bit: int) -> None:
    codec = MavlinkCodec(SYSID, 1)
    at = HEADER_LEN + pos % (len(frame) - HEADER_LEN)
    damaged = bytearray(frame)
    damaged[at] ^= 1 << bit
    assert codec.decode(bytes(damaged)) == []
    assert codec.stats.bad_frames == 1


@UNIT
@given(crc_valid_mutants())
def test_decode_takes_crc_valid_garbage_as_a_message_of_its_id(data: bytes) -> None:
    codec = MavlinkCodec(SYSID, 1)
    out = decode_checked(codec, data)
    assert [m.get_msgId() for m in out] == [data[7] | data[8] << 8 | data[9] << 16]


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned-codec", "signing-codec"])
def test_a_message_id_outside_the_dialect_is_dropped_not_returned(signed: bool) -> None:
    """pymavlink returns an unknown id as MAVLink_unknown before checking CRC or signature."""
    codec = MavlinkCodec(SYSID, 1, SigningConfig(bytes(32)) if signed else None)
    frame = bytearray(TEMPLATES[0])
    frame[9] = 0x7F  # msgid 0x7F0000: not in common.xml; the CRC can no longer be checked
    assert codec.decode(bytes(frame)) == []
    assert (codec.stats.bad_frames, codec.stats.frames_in) == (1, 0)


# ---- a running vehicle ----


@dataclass
class Target:
    vt: VehicleThread
    sock: socket.socket
    addr: tuple[str, int]
    tx: MavlinkCodec  # our frames
    rx: MavlinkCodec  # the vehicle's frames
    ping_seq: int = 0

    def stats(self) -> CodecStats:
        return self.vt.call(lambda: CodecStats(**vars(self.vt.vehicle.codec.stats)))

    def send(self, datagrams: list[bytes]) -> None:
        for d in datagrams:
            self.sock.sendto(d, self.addr)

    def ping(self, timeout_s: float = 2.0) -> int:
        """PING and wait for its answer: the vehicle is alive and has read all we sent before.
        Returns the size of the PING frame."""
        self.ping_seq += 1
        seq = self.ping_seq
        frame = self.tx.encode(self.tx.mav.ping_encode(seq * 1000, seq, 0, 0))
        self.send([frame])
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            self.sock.settimeout(left)
            try:
                data = self.sock.recv(65535)
            except TimeoutError:
                break
            for m in self.rx.decode(data):
                if m.get_type() == "PING" and m.seq == seq and m.target_system == 255:
                    return len(frame)
        raise AssertionError(f"no answer to PING {seq}; crashed={self.vt.vehicle.crashed}")

    def assert_healthy(self) -> None:
        v = self.vt.vehicle
        assert self.vt.loop_errors == []
        assert self.vt.call(lambda: v._transport.handler_errors if v._transport else -1) == 0
        assert v._tasks
        assert all(not t.done() for t in v._tasks), [t for t in v._tasks if t.done()]

    def throw(self, datagrams: list[bytes]) -> tuple[CodecStats, CodecStats]:
        """Send a batch; return how the vehicle's and a reference codec's counters moved."""
        ref = MavlinkCodec(SYSID, 1)
        for d in datagrams:
            ref.decode(d)
        before = self.stats()
        self.send(datagrams)
        ping_len = self.ping()
        self.assert_healthy()
        after = self.stats()
        moved = CodecStats(**{k: getattr(after, k) - getattr(before, k) for k in vars(after)})
        moved.frames_in -= 1  # our PING
        moved.bytes_in -= ping_len
        moved.frames_out = moved.bytes_out = ref.stats.frames_out = ref.stats.bytes_out = 0
        return moved, ref.stats


@contextmanager
def running_vehicle(check_on_exit: bool = True) -> Iterator[Target]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((HOST, 0))
    setup = VehicleSetup(
        system_id=SYSID, name="fuzzed", spec=VehicleSpec(), origin=ORIGIN, gcs=sock.getsockname()[:2]
    )
    try:
        with VehicleThread(setup) as vt:
            t = Target(vt, sock, vt.vehicle.local_address, MavlinkCodec(255, 190), MavlinkCodec(255, 190))
            t.ping()
            yield t
            if check_on_exit:
                t.assert_healthy()
    finally:
        sock.close()


@pytest.fixture(scope="module")
def target() -> Iterator[Target]:
    with running_vehicle() as t:
        yield t


def nothing_good(datagrams: list[bytes]) -> int:
    return sum(1 for d in datagrams if d and not MavlinkCodec(SYSID, 1).decode(d))


@LIVE
@given(st.lists(random_datagrams, min_size=1, max_size=16))
def test_vehicle_survives_random_datagrams(target: Target, batch: list[bytes]) -> None:
    moved, ref = target.throw(batch)
    assert moved == ref  # exactly what the reference codec counts
    assert moved.bad_frames >= nothing_good(batch)


@LIVE
@given(st.lists(mutated_frames, min_size=1, max_size=16))
def test_vehicle_survives_mutated_frames(target: Target, batch: list[bytes]) -> None:
    moved, ref = target.throw(batch)
    assert moved == ref
    assert moved.bad_frames >= nothing_good(batch)


@LIVE
@given(st.lists(crc_valid_mutants(), min_size=1, max_size=16))
def test_vehicle_handlers_survive_crc_valid_garbage(target: Target, batch: list[bytes]) -> None:
    moved, ref = target.throw(batch)
    assert moved == ref
    assert moved.frames_in == len(batch)  # all of them reached the vehicle's handlers


def test_garbage_from_another_address_does_not_take_the_link(target: Target) -> None:
    """The vehicle answers whoever last sent it good MAVLink, not whoever sent anything."""
    target.ping()
    intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        intruder.bind((HOST, 0))
        bad = [b"\x00" * 20, TEMPLATES[1][:-1], mutate(TEMPLATES[0], [("flip", 12, 0, b"x")])]
        bad_before = target.stats().bad_frames
        for d in bad:
            intruder.sendto(d, target.addr)
        intruder.settimeout(0.5)
        with pytest.raises(TimeoutError):
            intruder.recv(65535)  # no telemetry turned its way
        assert target.stats().bad_frames - bad_before == len(bad)
        target.ping()  # and the ground station still has the link
        transport = target.vt.vehicle._transport
        assert transport is not None
        assert target.vt.call(lambda: transport.remote) == target.sock.getsockname()[:2]
    finally:
        intruder.close()


# ---- malformed values that pass the parser (found by fuzzing; bugs outside this package) ----


def _recv_until(t: Target, pred: Callable[[Msg], bool], timeout_s: float) -> Msg | None:
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        t.sock.settimeout(left)
        try:
            data = t.sock.recv(65535)
        except TimeoutError:
            return None
        for m in t.rx.decode(data):
            if pred(m):
                return m
    return None


@pytest.mark.parametrize("value", [float("nan"), float("inf")], ids=["nan", "inf"])
def test_param_set_of_an_int32_param_to_a_non_finite_value_is_refused_not_raised(value: float) -> None:
    with running_vehicle(check_on_exit=False) as t:
        t.send(
            [
                t.tx.encode(
                    t.tx.mav.param_set_encode(SYSID, 1, b"COM_LOW_BAT_ACT", value, M.MAV_PARAM_TYPE_INT32)
                )
            ]
        )
        t.ping()
        t.assert_healthy()
        assert math.isfinite(t.vt.call(lambda: t.vt.vehicle.params["COM_LOW_BAT_ACT"]))


def test_a_mission_item_with_a_nan_latitude_gets_an_error_ack() -> None:
    with running_vehicle(check_on_exit=False) as t:
        nan = float("nan")
        mav = t.tx.mav
        t.send([t.tx.encode(mav.mission_count_encode(SYSID, 1, 2, M.MAV_MISSION_TYPE_MISSION))])
        assert _recv_until(t, lambda m: m.get_type() == "MISSION_REQUEST_INT" and m.seq == 0, 1.0) is not None
        item = mav.mission_item_encode(
            SYSID, 1, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_CMD_NAV_WAYPOINT, 1, 1, 0, 2, 0, nan,
            nan, 8.5456, 20.0, M.MAV_MISSION_TYPE_MISSION,
        )  # fmt: skip
        t.send([t.tx.encode(item)])
        ack = _recv_until(t, lambda m: m.get_type() == "MISSION_ACK", 0.4)
        t.assert_healthy()
        assert ack is not None
        assert ack.type == M.MAV_MISSION_INVALID_PARAM5_X
