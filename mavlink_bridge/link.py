"""A MAVLink link carrying one or more vehicles, as an async context manager.

    async with mavlink_bridge.connect("udpin://127.0.0.1:14601") as link:
        vehicle = await link.vehicle(1, timeout_s=10)
        await vehicle.arm()

Addresses:
- `udpin://HOST:PORT` listens; each vehicle is answered at the address it
  sends from (many vehicles may share the port);
- `udpout://HOST:PORT` sends to that address from an ephemeral port;
- `tcp://HOST:PORT` connects to a TCP server (a MAVLink router, SITL's 5760);
- `serial:///dev/ttyUSB0?baud=57600` needs pyserial-asyncio.

Messages are routed strictly by (system id, component id): a `Vehicle` is
made for each autopilot (component 1) whose HEARTBEAT is heard, and only its
own messages reach it. The link sends its ground-station HEARTBEAT (default
255/190) at 1 Hz to every vehicle it knows, watches every vehicle's
heartbeat (LINK_LOST after `heartbeat_timeout_s`, LINK_REGAINED when it is
back), and stops every background task on exit.

One system id is one vehicle: on UDP a message with that id from a second address is held
back (dropped, `conflict_messages`) while the first address still speaks; the first heard
again within `heartbeat_timeout_s` of the second puts the vehicle in conflict (see
`Vehicle.clear_conflict`, docs/bridge.md), its reply address staying with the first. A first
address silent for `MOVE_AFTER_S` (a reboot onto another port) hands the vehicle to the new one.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol
from urllib.parse import parse_qs, urlparse

from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.client import BatteryThresholds, CommandPolicy, MissionPolicy, Vehicle
from mavlink_bridge.codec import CodecStats, MavlinkCodec, MavMessage, SigningConfig
from mavlink_bridge.errors import LinkError, VehicleNotFoundError

log = logging.getLogger(__name__)

M = mavlink2
Address = tuple[str, int]
AUTOPILOT_COMPONENT = M.MAV_COMP_ID_AUTOPILOT1
GCS_TYPES = {M.MAV_TYPE_GCS, M.MAV_TYPE_ONBOARD_CONTROLLER}
UDP_RECEIVE_BUFFER_BYTES = 4 << 20


# A reply address silent this long (wall s) while another speaks for its system id: the vehicle
# moved (a reboot onto another port). A live PX4 link sends something every 0.2 s or more often.
MOVE_AFTER_S = 0.5


@dataclass(frozen=True)
class LinkConfig:
    system_id: int = 255
    component_id: int = 190
    signing_key: bytes | None = None
    heartbeat_timeout_s: float = 3.0
    heartbeat_rate_hz: float = 1.0
    command: CommandPolicy = field(default_factory=CommandPolicy)
    mission: MissionPolicy = field(default_factory=MissionPolicy)
    battery: BatteryThresholds = field(default_factory=BatteryThresholds)


# A reply address silent this long (wall s) while another speaks for its system id: the vehicle
# moved (a reboot onto another port). A live PX4 link sends something every 0.2 s or more often.
MOVE_AFTER_S = 0.5


class _Wire(Protocol):
    def send(self, data: bytes, dest: Address | None) -> None: ...

    def close(self) -> None: ...


# A reply address silent this long (wall s) while another speaks for its system id: the vehicle
# moved (a reboot onto another port). A live PX4 link sends something every 0.2 s or more often.
MOVE_AFTER_S = 0.5


class _UdpWire(asyncio.DatagramProtocol):
    def __init__(self, on_datagram: Callable[[bytes, Address], None], remote: Address | None) -> None:
        self.on_datagram = on_datagram
        self.remote = remote
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        sock = transport.get_extra_info("socket")
        if sock is not None:
            # A fleet's telemetry comes in bursts; the default buffer (~200 KiB) overflows when
            # the loop is late by a few tens of ms at 200 vehicles. The kernel caps what it grants.
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RECEIVE_BUFFER_BYTES)

    def datagram_received(self, data: bytes, addr: tuple[str | object, int]) -> None:
        self.on_datagram(data, (str(addr[0]), int(addr[1])))

    def error_received(self, exc: Exception) -> None:
        log.debug("udp error: %s", exc)

    def send(self, data: bytes, dest: Address | None) -> None:
        target = dest or self.remote
        if self.transport is not None and target is not None and not self.transport.is_closing():
            self.transport.sendto(data, target)

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()


# A reply address silent this long (wall s) while another speaks for its system id: the vehicle
# moved (a reboot onto another port). A live PX4 link sends something every 0.2 s or more often.
MOVE_AFTER_S = 0.5


class _StreamWire:
    def __init__(self, writer: asyncio.StreamWriter) -> None:
        self.writer = writer

    def send(self, data: bytes, dest: Address | None) -> None:
        if not self.writer.is_closing():
            self.writer.write(data)

    def close(self) -> None:
        self.writer.close()


def _host_port(url: str, parsed_netloc: str) -> Address:
    host, sep, port = parsed_netloc.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise LinkError(f"{url!r}: expected HOST:PORT")
    return host.strip("[]"), int(port)


# A reply address silent this long (wall s) while another speaks for its system id: the vehicle
# moved (a reboot onto another port). A live PX4 link sends something every 0.2 s or more often.
MOVE_AFTER_S = 0.5


class Link:
    """One MAVLink connection and the vehicles on it (see the module docstring)."""

    def __init__(self, url: str, config: LinkConfig | None = None) -> None:
        self.url = url
        self.config = config or LinkConfig()
        cfg = self.config
        signing = SigningConfig(cfg.signing_key) if cfg.signing_key is not None else None
        self.codec = MavlinkCodec(cfg.system_id, cfg.component_id, signing)
        self._wire: _Wire | None = None
        self._vehicles: dict[int, Vehicle] = {}
        self._addresses: dict[int, Address] = {}
        self._reply_heard_s: dict[int, float] = {}  # the last message from each reply address
        self._second: dict[int, tuple[Address, float]] = {}  # another address, when last heard
        self._new_vehicle = asyncio.Event()
        self._tasks: list[asyncio.Task[None]] = []
        self._closed = False
        self.foreign_messages = 0  # from components that are not autopilots, or before a heartbeat
        self.conflict_messages = 0  # dropped: a second address speaking with a known system id

    # ---- lifecycle ----

    async def open(self) -> Link:
        parsed = urlparse(self.url)
        scheme = parsed.scheme
        loop = asyncio.get_running_loop()
        try:
            if scheme in ("udpin", "udp"):
                local = _host_port(self.url, parsed.netloc)
                _, proto = await loop.create_datagram_endpoint(
                    lambda: _UdpWire(self._on_datagram, None), local_addr=local
                )
                self._wire = proto
            elif scheme == "udpout":
                remote = _host_port(self.url, parsed.netloc)
                _, proto = await loop.create_datagram_endpoint(
                    lambda: _UdpWire(self._on_datagram, remote), local_addr=("0.0.0.0", 0)
                )
                self._wire = proto
            elif scheme == "tcp":
                host, port = _host_port(self.url, parsed.netloc)
                reader, writer = await asyncio.open_connection(host, port)
                self._wire = _StreamWire(writer)
                self._tasks.append(asyncio.create_task(self._read_stream(reader), name="mavlink-tcp-reader"))
            elif scheme == "serial":
                await self._open_serial(parsed.path, parse_qs(parsed.query))
            else:
                raise LinkError(
                    f"{self.url!r}: unsupported scheme; use udpin://, udpout://, tcp:// or serial://"
                )
        except OSError as err:
            raise LinkError(f"{self.url}: cannot open: {err.strerror or err}") from err
        self._tasks.append(asyncio.create_task(self._heartbeat_loop(), name="mavlink-gcs-heartbeat"))
        self._tasks.append(asyncio.create_task(self._watchdog_loop(), name="mavlink-watchdog"))
        return self

    async def _open_serial(self, device: str, query: dict[str, list[str]]) -> None:
        try:
            import serial_asyncio  # type: ignore[import-not-found]
        except ImportError as err:
            raise LinkError("serial links need pyserial-asyncio (pip install pyserial-asyncio)") from err
        baud = int(query.get("baud", ["57600"])[0])
        reader, writer = await serial_asyncio.open_serial_connection(url=device, baudrate=baud)
        self._wire = _StreamWire(writer)
        self._tasks.append(asyncio.create_task(self._read_stream(reader), name="mavlink-serial-reader"))

    async def close(self) -> None:
        self._closed = True
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._tasks = []
        if self._wire is not None:
            self._wire.close()
            self._wire = None

    async def __aenter__(self) -> Link:
        return await self.open()

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # ---- vehicles ----

    def vehicles(self) -> list[Vehicle]:
        """The vehicles heard so far, by system id."""
        return [self._vehicles[k] for k in sorted(self._vehicles)]

    async def vehicle(self, system_id: int, timeout_s: float = 10.0) -> Vehicle:
        """The vehicle with this system id, once its heartbeat has been heard."""
        deadline = time.monotonic() + timeout_s
        while system_id not in self._vehicles:
            left = deadline - time.monotonic()
            if left <= 0:
                raise VehicleNotFoundError(system_id, timeout_s)
            self._new_vehicle.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._new_vehicle.wait(), left)
        return self._vehicles[system_id]

    async def wait_for_vehicles(self, count: int, timeout_s: float = 10.0) -> list[Vehicle]:
        deadline = time.monotonic() + timeout_s
        while len(self._vehicles) < count:
            left = deadline - time.monotonic()
            if left <= 0:
                raise VehicleNotFoundError(-1, timeout_s)
            self._new_vehicle.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._new_vehicle.wait(), left)
        return self.vehicles()

    def address(self, system_id: int) -> Address | None:
        """Where the vehicle is answered (UDP); None on a stream link or before it was heard."""
        return self._addresses.get(system_id)

    @property
    def stats(self) -> CodecStats:
        return self.codec.stats

    # ---- traffic ----

    def _sender(self, system_id: int) -> Callable[[MavMessage], None]:
        def send(msg: MavMessage) -> None:
            if self._wire is not None:
                self._wire.send(self.codec.encode(msg), self._addresses.get(system_id))

        return send

    def _on_datagram(self, data: bytes, addr: Address) -> None:
        self._route(self.codec.decode(data), addr)

    async def _read_stream(self, reader: asyncio.StreamReader) -> None:
        while True:
            chunk = await reader.read(4096)
            if not chunk:
                log.warning("%s: connection closed by the other end", self.url)
                return
            self._route(self.codec.decode_stream(chunk), None)

    def _route(self, msgs: list[MavMessage], addr: Address | None) -> None:
        now = time.monotonic()
        vehicles = self._vehicles
        for msg in msgs:
            sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
            kind = msg.get_type()
            vehicle = vehicles.get(sysid)
            if vehicle is None:
                if (
                    kind == "HEARTBEAT"
                    and compid == AUTOPILOT_COMPONENT
                    and msg.type not in GCS_TYPES
                    and msg.autopilot != M.MAV_AUTOPILOT_INVALID
                ):
                    vehicle = self._add_vehicle(sysid, compid)
                else:
                    self.foreign_messages += 1
                    continue
            if compid != vehicle.component_id:
                self.foreign_messages += 1  # a camera, gimbal… of that system: not the autopilot
                continue
            if addr is not None:
                if self._addresses.get(sysid) != addr:
                    if not self._new_address(vehicle, addr, now):
                        self.conflict_messages += 1
                        continue
                else:
                    self._reply_heard_s[sysid] = now
                    if sysid in self._second:
                        self._both_alive(vehicle, addr, now)
            if kind == "HEARTBEAT":
                vehicle._heard(now)
            try:
                vehicle._handle(msg, kind)
            except Exception:
                log.exception("vehicle %d: failed to handle %s", sysid, kind)

    def _new_address(self, vehicle: Vehicle, addr: Address, now_s: float) -> bool:
        """A message for `vehicle` from an address other than its reply address: its first; or
        a move (the reply address silent for `MOVE_AFTER_S`: PX4 rebooted onto another port, or
        the link came back elsewhere); else held back (False) — a second source, a conflict as
        soon as the first is heard again (`_both_alive`). True: the vehicle's to handle."""
        sysid = vehicle.system_id
        known = self._addresses.get(sysid)
        silent_s = now_s - self._reply_heard_s.get(sysid, -math.inf)
        if known is None or (vehicle.state.conflict is None and silent_s > MOVE_AFTER_S):
            self._addresses[sysid] = addr
            self._reply_heard_s[sysid] = now_s
            self._second.pop(sysid, None)
            return True
        self._second[sysid] = (addr, now_s)
        return False

    def _both_alive(self, vehicle: Vehicle, addr: Address, now_s: float) -> None:
        """The reply address speaks while another spoke within the heartbeat timeout: two sources."""
        sysid = vehicle.system_id
        other, heard_s = self._second[sysid]
        if now_s - heard_s > self.config.heartbeat_timeout_s:
            del self._second[sysid]  # the other went quiet long ago: a stray, forgotten
            return
        if vehicle.state.conflict is None:
            vehicle._flag_conflict(
                f"a second source address {_show(other)} while {_show(addr)} was heard "
                f"{now_s - heard_s:.1f} s apart",
                f"{_show(addr)} and {_show(other)}",
            )

    def _add_vehicle(self, sysid: int, compid: int) -> Vehicle:
        cfg = self.config
        vehicle = Vehicle(
            sysid,
            compid,
            self.codec.mav,
            self._sender(sysid),
            cfg.command,
            cfg.mission,
            cfg.battery,
            describe_source=lambda: _show(self._addresses.get(sysid)),
        )
        self._vehicles[sysid] = vehicle
        self._new_vehicle.set()
        log.info("%s: vehicle %d discovered", self.url, sysid)
        return vehicle

    async def _heartbeat_loop(self) -> None:
        period = 1.0 / self.config.heartbeat_rate_hz
        while True:
            msg = self.codec.mav.heartbeat_encode(
                M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE
            )
            if self._wire is not None:
                data = self.codec.encode(msg)
                targets = set(self._addresses.values())
                if not targets:
                    self._wire.send(data, None)  # udpout/tcp: the one remote
                for addr in targets:
                    self._wire.send(data, addr)
            await asyncio.sleep(period)

    async def _watchdog_loop(self) -> None:
        timeout = self.config.heartbeat_timeout_s
        while True:
            await asyncio.sleep(min(0.25, timeout / 4))
            now = time.monotonic()
            for vehicle in list(self._vehicles.values()):
                vehicle._check_link(now, timeout)


def _show(addr: Address | None) -> str:
    return f"{addr[0]}:{addr[1]}" if addr is not None else "a stream link"


def connect(
    url: str,
    *,
    system_id: int = 255,
    component_id: int = 190,
    signing_key: bytes | None = None,
    heartbeat_timeout_s: float = 3.0,
    command: CommandPolicy | None = None,
    mission: MissionPolicy | None = None,
    battery: BatteryThresholds | None = None,
) -> Link:
    """A `Link` to use as `async with connect(url) as link:`."""
    cfg = LinkConfig(
        system_id=system_id,
        component_id=component_id,
        signing_key=signing_key,
        heartbeat_timeout_s=heartbeat_timeout_s,
        command=command or CommandPolicy(),
        mission=mission or MissionPolicy(),
        battery=battery or BatteryThresholds(),
    )
    return Link(url, cfg)
