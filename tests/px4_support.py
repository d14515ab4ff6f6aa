"""Helpers for the tests of the mock's PX4 surface (tests/test_mock_px4_*.py).

In-process: a MockVehicle stepped by hand with a transport that keeps what it
sends. On the wire: a pymavlink ground station on a free UDP port and fleets
started on loopback.
"""

from __future__ import annotations

import math
import os
import socket
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.codec import MavlinkCodec, MavMessage
from mock_vehicle.geo import GeoOrigin
from mock_vehicle.px4.modes import Px4Mode
from mock_vehicle.px4.vehicle import LandedState, MockVehicle, VehicleSetup
from mock_vehicle.scenarios import VehicleSpec, Wind

os.environ["MAVLINK20"] = "1"  # mavutil on MAVLink 2 from the first byte
mavutil.set_dialect("common")

M = mavlink2
ORIGIN = GeoOrigin(47.397742, 8.545594, 488.0)
DT = 0.1
HOST = "127.0.0.1"
Msg = Any  # pymavlink messages are untyped


class CaptureTransport:
    """Stands in for the UDP transport: keeps what the vehicle sends, decoded."""

    remote = ("127.0.0.1", 9)

    def __init__(self) -> None:
        self._codec = MavlinkCodec(255, 190)
        self.sent: list[MavMessage] = []

    def send_bytes(self, data: bytes, addr: tuple[str, int]) -> None:
        self.sent.extend(self._codec.decode(data))

    def of_type(self, kind: str) -> list[MavMessage]:
        return [m for m in self.sent if m.get_type() == kind]

    def statustexts(self) -> list[str]:
        return [m.text for m in self.of_type("STATUSTEXT")]


def make_vehicle(
    *, wind: Wind | None = None, soc: float = 1.0, east: float = 0.0, north: float = 0.0
) -> tuple[MockVehicle, CaptureTransport]:
    setup = VehicleSetup(
        system_id=1,
        name="v1",
        spec=VehicleSpec(),
        origin=ORIGIN,
        start_east_m=east,
        start_north_m=north,
        soc=soc,
        wind=wind or Wind(),
    )
    v = MockVehicle(setup)
    capture = CaptureTransport()
    v._transport = capture  # type: ignore[assignment]
    return v, capture


def run_until(v: MockVehicle, done: Callable[[], bool], max_s: float = 3600.0) -> float:
    """Step until `done()`; the simulated seconds it took."""
    t0 = v.sim_time_s
    while not done():
        v.step(DT)
        if v.sim_time_s - t0 > max_s:
            raise AssertionError("condition not reached in time")
    return v.sim_time_s - t0


def take_off(v: MockVehicle, alt_m: float) -> None:
    assert v.run_command(M.MAV_CMD_COMPONENT_ARM_DISARM, [1]) == M.MAV_RESULT_ACCEPTED
    assert v.run_command(M.MAV_CMD_NAV_TAKEOFF, z_m=ORIGIN.alt_m + alt_m) == M.MAV_RESULT_ACCEPTED
    run_until(v, lambda: v.mode is Px4Mode.HOLD and v.landed_state == LandedState.IN_AIR)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((HOST, 0))
        port: int = s.getsockname()[1]
        return port


def recv_until(conn: Any, kind: str | list[str], pred: Callable[[Msg], bool], timeout_s: float) -> Msg:
    """The first `kind` message on a mavutil connection that satisfies `pred`; fails loudly on a timeout."""
    types = [kind] if isinstance(kind, str) else kind
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        m = conn.recv_match(type=types, blocking=True, timeout=left)
        if m is not None and pred(m):
            return m
    raise AssertionError(f"no {'/'.join(types)} within {timeout_s} s")


class Gcs:
    """A pymavlink ground station listening on its own port; blocking helpers that fail loudly."""

    def __init__(self) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:{HOST}:0", source_system=255, source_component=190)
        self.port: int = self.conn.port.getsockname()[1]

    @property
    def mav(self) -> Any:
        return self.conn.mav

    def recv(
        self, kind: str | list[str], pred: Callable[[Msg], bool] = lambda _m: True, timeout_s: float = 5.0
    ) -> Msg:
        return recv_until(self.conn, kind, pred, timeout_s)

    def seen_types(self, wanted: set[str], timeout_s: float) -> set[str]:
        """The message types of `wanted` heard until all were, or the timeout passed."""
        seen: set[str] = set()
        deadline = time.monotonic() + timeout_s
        while not wanted <= seen and (left := deadline - time.monotonic()) > 0:
            m = self.conn.recv_match(blocking=True, timeout=left)
            if m is not None:
                seen.add(m.get_type())
        return seen & wanted

    def close(self) -> None:
        self.conn.close()


@contextmanager
def gcs() -> Iterator[Gcs]:
    g = Gcs()
    try:
        yield g
    finally:
        g.close()


def nan7() -> list[float]:
    return [math.nan] * 7


@contextmanager
def consecutive_ports(n: int) -> Iterator[list[socket.socket]]:
    """n UDP sockets bound to consecutive ports on loopback."""
    for _ in range(50):
        socks: list[socket.socket] = []
        try:
            first = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(first)
            first.bind((HOST, 0))
            base = first.getsockname()[1]
            if base + n > 65535:
                continue
            for i in range(1, n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind((HOST, base + i))
        except OSError:
            for s in socks:
                s.close()
            continue
        try:
            yield socks
        finally:
            for s in socks:
                s.close()
        return
    raise RuntimeError("no run of free consecutive UDP ports")
