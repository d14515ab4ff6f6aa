"""One vehicle seen through a link: commands, the mission protocol, telemetry and events.

`Vehicle` objects are made by a `Link` when a system's autopilot first sends a
heartbeat; everything from that system id and component id, and nothing else,
reaches it. Commands are coroutines that follow the MAVLink command protocol
(resend with an incremented confirmation after `ack_timeout_s`, a longer wait
on IN_PROGRESS, a typed error on any result but ACCEPTED). Mission transfers
follow the mission protocol with a per-step timeout and retries. Telemetry
updates `vehicle.state` (a frozen record, replaced on every update) and
publishes `VehicleEvent`s to every `events()` consumer through bounded queues.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import math
import time
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.codec import MavMessage
from mavlink_bridge.errors import (
    CommandTimeout,
    MissionTimeout,
    MissionTransferError,
    VehicleConflictError,
    command_error,
)
from mavlink_bridge.items import MissionItem, RawItem, from_raw, to_raw
from mavlink_bridge.params import decode_param_value, encode_param_value, param_name
from mavlink_bridge.px4_modes import Px4Mode, parse_px4_mode
from mavlink_bridge.state import (
    LANDED_FROM_MAVLINK,
    EventHub,
    EventKind,
    LandedState,
    VehicleEvent,
    VehicleState,
)

log = logging.getLogger(__name__)

M = mavlink2
NAN = math.nan
FORCE_MAGIC = 21196
PREARM_CHECK = 0x10000000
REBOOT_SLACK_MS = 1000  # how far back the autopilot clock may seem to go without a reboot
# Two sources for one system id (docs/bridge.md): two reboots this close together are two clocks
# read in turn (a PX4 takes longer than this to boot), and no airframe moves POSITION_JUMP_M
# between two reports this close on both clocks (200 m/s: beyond any PX4 vehicle).
CLOCK_CONFLICT_WINDOW_S = 3.0
POSITION_JUMP_M = 200.0
POSITION_JUMP_WINDOW_S = 1.0
M_PER_DEG_LAT = 111_320.0
# Less than this on both axes is less than POSITION_JUMP_M (a degree of longitude is no longer
# than one of latitude): the receive path's cheap test, the common case.
JUMP_BOX_DEG = POSITION_JUMP_M / M_PER_DEG_LAT / math.sqrt(2.0)
MISSION_MESSAGES = frozenset(
    {
        "MISSION_REQUEST",
        "MISSION_REQUEST_INT",
        "MISSION_ACK",
        "MISSION_COUNT",
        "MISSION_ITEM_INT",
        "MISSION_ITEM",
    }
)


@dataclass(frozen=True)
class CommandPolicy:
    ack_timeout_s: float = 0.5
    retries: int = 3  # resends after the first attempt
    in_progress_timeout_s: float = 5.0


@dataclass(frozen=True)
class MissionPolicy:
    step_timeout_s: float = 0.5
    retries: int = 5  # per step


@dataclass(frozen=True)
class BatteryThresholds:
    """When to raise battery events if the vehicle's own charge state does not say so."""

    low_pct: float = 20.0
    critical_pct: float = 10.0


Sender = Callable[[MavMessage], None]


class Vehicle:
    def __init__(
        self,
        system_id: int,
        component_id: int,
        mav: mavlink2.MAVLink,
        send: Sender,
        command_policy: CommandPolicy,
        mission_policy: MissionPolicy,
        battery: BatteryThresholds,
        describe_source: Callable[[], str] | None = None,
    ) -> None:
        self.system_id = system_id
        self.component_id = component_id
        self._mav = mav
        self._send_raw = send
        self._send: Sender = self._send_unless_conflict  # every outgoing message passes the check
        self._describe_source = describe_source or (lambda: "an unknown address")
        self._reboot_at_s = -math.inf  # when the last reboot was counted (monotonic)
        self.command_policy = command_policy
        self.mission_policy = mission_policy
        self.battery_thresholds = battery
        self._state = VehicleState(system_id, last_heard_s=time.monotonic())
        self._hub = EventHub()
        self._changed = asyncio.Event()
        self._command_lock = asyncio.Lock()
        self._ack_waiters: dict[int, asyncio.Future[MavMessage]] = {}
        self._mission_lock = asyncio.Lock()
        self._mission_inbox: asyncio.Queue[MavMessage] | None = None
        self._param_waiters: dict[str, list[asyncio.Future[MavMessage]]] = {}
        self._message_waiters: dict[int, list[asyncio.Future[MavMessage]]] = {}
        self._seen_battery_status = False
        self._battery_level = 0
        self._last_reached: int | None = None
        self.messages_received = 0
        self._now_s = time.monotonic()

    def __repr__(self) -> str:
        s = self._state
        return f"<Vehicle {self.system_id}:{self.component_id} {s.mode} armed={s.armed} {s.landed_state}>"

    # ---- state and events ----

    @property
    def state(self) -> VehicleState:
        """The newest state (a frozen record; a new one on every update)."""
        return self._state

    def events(self, maxsize: int = 256) -> AsyncIterator[VehicleEvent]:
        """Every event from now on, in order. A consumer that falls more than `maxsize`
        behind loses the oldest (counted in `events_dropped`); the reader never waits."""
        return self._hub.stream(maxsize)

    @property
    def events_dropped(self) -> int:
        return self._hub.dropped

    async def wait_until(self, predicate: Callable[[VehicleState], bool], timeout_s: float) -> VehicleState:
        """Wait until the state satisfies `predicate`; TimeoutError after `timeout_s`."""

        async def watch() -> VehicleState:
            while not predicate(self._state):
                self._changed.clear()
                await self._changed.wait()
            return self._state

        return await asyncio.wait_for(watch(), timeout_s)

    def _update(self, **changes: Any) -> VehicleState:
        old = self._state
        self._state = old.evolve(**changes)
        self._changed.set()
        return old

    def _emit(self, kind: EventKind, **fields: Any) -> None:
        self._hub.publish(VehicleEvent(kind, self.system_id, time.monotonic(), **fields))

    # ---- link watchdog (called by the link) ----

    def _heard(self, now_s: float) -> None:
        if not self._state.link_up:
            self._update(link_up=True, last_heard_s=now_s)
            self._emit(EventKind.LINK_REGAINED)
        else:
            self._state = self._state.evolve(last_heard_s=now_s)

    def _check_link(self, now_s: float, timeout_s: float) -> None:
        if self._state.link_up and now_s - self._state.last_heard_s > timeout_s:
            self._update(link_up=False)
            self._emit(EventKind.LINK_LOST)

    # ---- a second source for this system id ----

    def _flag_conflict(self, reason: str, sources: str | None = None) -> None:
        """Mark this system id as two vehicles (the first rule that fires names the reason)."""
        if self._state.conflict is not None:
            return
        self._update(conflict=reason)
        log.warning(
            "vehicle %d: system id in conflict (%s); heard from %s; nothing is sent to it until "
            "clear_conflict()",
            self.system_id,
            reason,
            sources or f"one address only, {self._describe_source()}",
        )
        self._emit(EventKind.CONFLICT, text=reason)

    def clear_conflict(self) -> None:
        """An operator's word that this system id is one vehicle again: commands and missions
        are sent again, and the rules watch afresh (a second source still there is flagged
        again at its next message from another address, or its next clock or position)."""
        if self._state.conflict is None:
            return
        self._reboot_at_s = -math.inf
        self._update(conflict=None)
        log.warning("vehicle %d: conflict cleared by the operator", self.system_id)
        self._emit(EventKind.CONFLICT_CLEARED)

    def _send_unless_conflict(self, msg: MavMessage) -> None:
        conflict = self._state.conflict
        if conflict is not None:
            raise VehicleConflictError(self.system_id, conflict)
        self._send_raw(msg)

    def _check_position_jump(self, msg: MavMessage) -> None:
        """Flag two reports no one airframe gives: more than POSITION_JUMP_M apart, less than
        POSITION_JUMP_WINDOW_S apart on the receive clock and on the autopilot's (which keeps
        a burst of queued reports from one vehicle, or a fast-running mock, from counting)."""
        s = self._state
        d_lat_deg = msg.lat * 1e-7 - s.lat_deg  # NaN before the first report: not in the box
        d_lon_deg = msg.lon * 1e-7 - s.lon_deg
        if -JUMP_BOX_DEG < d_lat_deg < JUMP_BOX_DEG and -JUMP_BOX_DEG < d_lon_deg < JUMP_BOX_DEG:
            return
        if s.position_boot_ms < 0 or self._now_s - s.position_at_s >= POSITION_JUMP_WINDOW_S:
            return
        if abs(int(msg.time_boot_ms) - s.position_boot_ms) >= POSITION_JUMP_WINDOW_S * 1000.0:
            return
        if (msg.lat == 0 and msg.lon == 0) or (s.lat_deg == 0.0 and s.lon_deg == 0.0):
            return  # 0/0: "no position" from some autopilots, not a place
        d_north_m = d_lat_deg * M_PER_DEG_LAT
        d_east_m = ((d_lon_deg + 180.0) % 360.0 - 180.0) * M_PER_DEG_LAT * math.cos(math.radians(s.lat_deg))
        jump_m = math.hypot(d_north_m, d_east_m)
        if jump_m > POSITION_JUMP_M:
            gap_s = self._now_s - s.position_at_s
            self._flag_conflict(f"the position jumped {jump_m:.0f} m in {gap_s:.2f} s: two airframes")

    # ---- incoming ----

    def handle(self, msg: MavMessage) -> None:
        """A message from this vehicle (routed by the link)."""
        self._handle(msg, msg.get_type())

    def _handle(self, msg: MavMessage, kind: str) -> None:
        self.messages_received += 1
        self._now_s = time.monotonic()  # the receive time the handlers stamp their fields with
        handler = _TELEMETRY.get(kind)
        if handler is not None:
            handler(self, msg)
        elif kind == "COMMAND_ACK":
            fut = self._ack_waiters.get(msg.command)
            if fut is not None and not fut.done():
                fut.set_result(msg)
        elif kind in MISSION_MESSAGES:
            if self._mission_inbox is not None:
                self._mission_inbox.put_nowait(msg)
        elif kind == "PARAM_VALUE":
            name = param_name(msg.param_id)
            for fut in self._param_waiters.pop(name, []):
                if not fut.done():
                    fut.set_result(msg)
        if self._message_waiters:
            waiters = self._message_waiters.pop(msg.get_msgId(), None)
            if waiters:
                for fut in waiters:
                    if not fut.done():
                        fut.set_result(msg)

    def _on_heartbeat(self, msg: MavMessage) -> None:
        armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        name = _mode_name(msg.custom_mode)
        old = self._update(
            armed=armed,
            mode=name,
            custom_mode=msg.custom_mode,
            system_status=msg.system_status,
            heartbeat_at_s=self._now_s,
        )
        if armed != old.armed:
            self._emit(EventKind.ARMED if armed else EventKind.DISARMED)
        if name != old.mode:
            self._emit(EventKind.MODE_CHANGED, mode=name)

    def _boot_time(self, time_boot_ms: int) -> dict[str, int]:
        """The state changes of a clock reading, for the message's own update: a clock that
        goes back by more than REBOOT_SLACK_MS (reordered UDP packets go back by less) is a
        new boot, counted (`_told_reboots` then emits the event). A second one within
        CLOCK_CONFLICT_WINDOW_S is two clocks read in turn: a conflict, not counted; in
        conflict no reboot is counted and the clock only goes forward."""
        last = self._state.time_boot_ms
        if last >= 0 and time_boot_ms < last - REBOOT_SLACK_MS:
            if self._state.conflict is None:
                if self._now_s - self._reboot_at_s >= CLOCK_CONFLICT_WINDOW_S:
                    self._reboot_at_s = self._now_s
                    return {"time_boot_ms": time_boot_ms, "boot_count": self._state.boot_count + 1}
                self._flag_conflict(
                    f"the autopilot clock went back twice within {CLOCK_CONFLICT_WINDOW_S:g} s "
                    f"(to {time_boot_ms} ms from {last} ms): two clocks"
                )
            return {}
        return {"time_boot_ms": time_boot_ms} if time_boot_ms > last else {}

    def _told_reboots(self, old: VehicleState) -> None:
        if self._state.boot_count != old.boot_count:
            self._emit(EventKind.REBOOTED)

    def _on_system_time(self, msg: MavMessage) -> None:
        changes = self._boot_time(int(msg.time_boot_ms))
        if changes:
            self._told_reboots(self._update(**changes))

    def _on_global_position(self, msg: MavMessage) -> None:
        if self._state.conflict is None:
            self._check_position_jump(msg)
        old = self._update(
            lat_deg=msg.lat / 1e7,
            lon_deg=msg.lon / 1e7,
            alt_amsl_m=msg.alt / 1000.0,
            rel_alt_m=msg.relative_alt / 1000.0,
            vel_north_m_s=msg.vx / 100.0,
            vel_east_m_s=msg.vy / 100.0,
            vel_down_m_s=msg.vz / 100.0,
            heading_deg=NAN if msg.hdg == 65535 else msg.hdg / 100.0,
            position_at_s=self._now_s,
            position_boot_ms=int(msg.time_boot_ms),
            **self._boot_time(int(msg.time_boot_ms)),
        )
        self._told_reboots(old)

    def _on_extended_sys_state(self, msg: MavMessage) -> None:
        landed = LANDED_FROM_MAVLINK.get(msg.landed_state, LandedState.UNKNOWN)
        old = self._update(landed_state=landed, landed_at_s=self._now_s)
        was_air, is_air = old.in_air, self._state.in_air
        if is_air and not was_air:
            self._emit(EventKind.IN_AIR)
        elif landed is LandedState.ON_GROUND and old.landed_state is not LandedState.ON_GROUND and was_air:
            self._emit(EventKind.LANDED)

    def _on_sys_status(self, msg: MavMessage) -> None:
        present = msg.onboard_control_sensors_present & ~PREARM_CHECK
        health = msg.onboard_control_sensors_health
        changes: dict[str, Any] = {
            "healthy": (health & present) == present,
            "armable": bool(health & PREARM_CHECK),
        }
        if not self._seen_battery_status:
            changes["battery_voltage_v"] = msg.voltage_battery / 1000.0
            changes["battery_current_a"] = msg.current_battery / 100.0 if msg.current_battery >= 0 else NAN
            changes["battery_remaining_pct"] = (
                float(msg.battery_remaining) if msg.battery_remaining >= 0 else NAN
            )
            changes["battery_at_s"] = self._now_s
        self._update(**changes)
        if not self._seen_battery_status:
            self._battery_events(self._state.battery_remaining_pct, 0)

    def _on_battery_status(self, msg: MavMessage) -> None:
        self._seen_battery_status = True
        volts = sum(v for v in msg.voltages if v != 65535) / 1000.0
        remaining = float(msg.battery_remaining) if msg.battery_remaining >= 0 else NAN
        self._update(
            battery_voltage_v=volts,
            battery_current_a=msg.current_battery / 100.0 if msg.current_battery >= 0 else NAN,
            battery_remaining_pct=remaining,
            battery_charge_state=msg.charge_state,
            battery_at_s=self._now_s,
        )
        self._battery_events(remaining, msg.charge_state)

    def _battery_events(self, remaining_pct: float, charge_state: int) -> None:
        th = self.battery_thresholds
        if charge_state in (M.MAV_BATTERY_CHARGE_STATE_CRITICAL, M.MAV_BATTERY_CHARGE_STATE_EMERGENCY) or (
            not math.isnan(remaining_pct) and remaining_pct <= th.critical_pct
        ):
            level = 2
        elif charge_state == M.MAV_BATTERY_CHARGE_STATE_LOW or (
            not math.isnan(remaining_pct) and remaining_pct <= th.low_pct
        ):
            level = 1
        else:
            level = 0
        if level > self._battery_level:
            if level >= 1 and self._battery_level < 1:
                self._emit(EventKind.BATTERY_LOW)
            if level == 2:
                self._emit(EventKind.BATTERY_CRITICAL)
        self._battery_level = level

    def _on_gps_raw(self, msg: MavMessage) -> None:
        self._update(gps_fix_type=msg.fix_type)

    def _on_mission_current(self, msg: MavMessage) -> None:
        state = getattr(msg, "mission_state", 0)
        old = self._update(
            mission_seq=msg.seq,
            mission_total=getattr(msg, "total", 0),
            mission_state=state,
            mission_at_s=self._now_s,
        )
        if state == M.MISSION_STATE_COMPLETE and old.mission_state != M.MISSION_STATE_COMPLETE:
            self._emit(EventKind.MISSION_COMPLETE)
        if state != M.MISSION_STATE_COMPLETE and old.mission_state == M.MISSION_STATE_COMPLETE:
            self._last_reached = None
        if self._mission_inbox is not None:
            self._mission_inbox.put_nowait(msg)

    def _on_item_reached(self, msg: MavMessage) -> None:
        if msg.seq != self._last_reached:
            self._last_reached = msg.seq
            self._emit(EventKind.MISSION_ITEM_REACHED, seq=msg.seq)

    def _on_home(self, msg: MavMessage) -> None:
        self._update(
            home_lat_deg=msg.latitude / 1e7,
            home_lon_deg=msg.longitude / 1e7,
            home_alt_amsl_m=msg.altitude / 1000.0,
        )

    def _on_wind_cov(self, msg: MavMessage) -> None:
        # PX4's estimator: wind_x/wind_y are the air's velocity north/east (NaN until it knows).
        self._update(
            wind_north_m_s=float(msg.wind_x),
            wind_east_m_s=float(msg.wind_y),
            wind_var_horiz_m2_s2=float(msg.var_horiz),
        )

    def _on_statustext(self, msg: MavMessage) -> None:
        text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
        self._emit(EventKind.STATUSTEXT, text=text.rstrip("\x00"), severity=msg.severity)

    # ---- commands ----

    async def command_long(self, command: int, *params: float) -> MavMessage:
        """Send a COMMAND_LONG and wait for its ACCEPTED COMMAND_ACK (returned)."""
        p = [*params, *([NAN] * 7)][:7]

        def build(confirmation: int) -> MavMessage:
            return self._mav.command_long_encode(self.system_id, self.component_id, command, confirmation, *p)

        return await self._command(command, build)

    async def command_int(
        self, command: int, frame: int, params: Sequence[float], x: int, y: int, z: float
    ) -> MavMessage:
        """Send a COMMAND_INT and wait for its ACCEPTED COMMAND_ACK (returned)."""
        p = [*params, *([NAN] * 4)][:4]

        def build(_confirmation: int) -> MavMessage:
            return self._mav.command_int_encode(
                self.system_id, self.component_id, frame, command, 0, 0, *p, x, y, z
            )

        return await self._command(command, build)

    async def _command(self, command: int, build: Callable[[int], MavMessage]) -> MavMessage:
        policy = self.command_policy
        loop = asyncio.get_running_loop()
        async with self._command_lock:
            try:
                for attempt in range(policy.retries + 1):
                    fut: asyncio.Future[MavMessage] = loop.create_future()
                    self._ack_waiters[command] = fut
                    self._send(build(attempt))
                    wait_s = policy.ack_timeout_s
                    while True:
                        try:
                            ack = await asyncio.wait_for(fut, wait_s)
                        except TimeoutError:
                            break  # resend
                        if ack.result == M.MAV_RESULT_IN_PROGRESS:
                            fut = loop.create_future()
                            self._ack_waiters[command] = fut
                            wait_s = policy.in_progress_timeout_s
                            continue
                        if ack.result == M.MAV_RESULT_ACCEPTED:
                            return ack
                        raise command_error(command, ack.result)
                raise CommandTimeout(command, policy.retries + 1, policy.ack_timeout_s)
            finally:
                self._ack_waiters.pop(command, None)

    async def arm(self) -> None:
        await self.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)

    async def disarm(self, force: bool = False) -> None:
        await self.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, float(FORCE_MAGIC) if force else 0.0)

    async def takeoff(self, alt_m: float | None = None) -> None:
        """Take off to `alt_m` above home (sets MIS_TAKEOFF_ALT, as MAVSDK does), or to the
        vehicle's MIS_TAKEOFF_ALT."""
        if alt_m is not None:
            await self.set_param("MIS_TAKEOFF_ALT", alt_m)
        await self.command_long(M.MAV_CMD_NAV_TAKEOFF)

    async def land(self) -> None:
        await self.command_long(M.MAV_CMD_NAV_LAND)

    async def return_to_launch(self) -> None:
        await self.command_long(M.MAV_CMD_NAV_RETURN_TO_LAUNCH)

    async def hold(self) -> None:
        await self.set_mode("AUTO.LOITER")

    async def set_mode(self, mode: str | Px4Mode) -> None:
        """Switch PX4 mode by name (`AUTO.MISSION`, `hold`, `RTL`, `POSCTL`…)."""
        m = mode if isinstance(mode, Px4Mode) else parse_px4_mode(mode)
        main, sub = m.value
        await self.command_long(
            M.MAV_CMD_DO_SET_MODE, float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub)
        )

    async def goto(
        self, lat_deg: float, lon_deg: float, rel_alt_m: float, speed_m_s: float | None = None
    ) -> None:
        """Fly to a point and hold there (DO_REPOSITION, altitude above home)."""
        await self.command_int(
            M.MAV_CMD_DO_REPOSITION,
            M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            [
                speed_m_s if speed_m_s is not None else -1.0,
                float(M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE),
                0.0,
                NAN,
            ],
            int(round(lat_deg * 1e7)),
            int(round(lon_deg * 1e7)),
            rel_alt_m,
        )

    async def set_speed_m_s(self, speed_m_s: float, *, airspeed: bool = False) -> None:
        """DO_CHANGE_SPEED: the ground speed, or with `airspeed` the airspeed (PX4 multicopters
        take either as their cruise speed)."""
        await self.command_long(M.MAV_CMD_DO_CHANGE_SPEED, 0.0 if airspeed else 1.0, speed_m_s, -1.0)

    async def start_mission(self, first_item: int = 0) -> None:
        await self.command_long(M.MAV_CMD_MISSION_START, float(first_item), NAN)

    async def request_message(self, message_id: int, timeout_s: float = 2.0) -> MavMessage:
        """Ask for one message (REQUEST_MESSAGE) and return it when it arrives."""
        fut: asyncio.Future[MavMessage] = asyncio.get_running_loop().create_future()
        self._message_waiters.setdefault(message_id, []).append(fut)
        try:
            await self.command_long(M.MAV_CMD_REQUEST_MESSAGE, float(message_id))
            return await asyncio.wait_for(fut, timeout_s)
        finally:
            waiters = self._message_waiters.get(message_id)
            if waiters and fut in waiters:
                waiters.remove(fut)

    async def set_message_interval(self, message_id: int, rate_hz: float) -> None:
        """Stream `message_id` at `rate_hz` (0 or less: stop it)."""
        interval_us = 1e6 / rate_hz if rate_hz > 0 else -1.0
        await self.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, float(message_id), interval_us)

    # ---- parameters ----

    async def get_param(self, name: str) -> float:
        reply = await self._param_exchange(
            name,
            lambda: self._mav.param_request_read_encode(self.system_id, self.component_id, name.encode(), -1),
        )
        return decode_param_value(reply.param_value, reply.param_type)

    async def set_param(self, name: str, value: float) -> float:
        """Set a parameter (its type taken from the vehicle) and return the value it echoes."""
        current = await self._param_exchange(
            name,
            lambda: self._mav.param_request_read_encode(self.system_id, self.component_id, name.encode(), -1),
        )
        ptype = current.param_type
        wire = encode_param_value(value, ptype)
        reply = await self._param_exchange(
            name,
            lambda: self._mav.param_set_encode(self.system_id, self.component_id, name.encode(), wire, ptype),
        )
        return decode_param_value(reply.param_value, reply.param_type)

    async def _param_exchange(self, name: str, build: Callable[[], MavMessage]) -> MavMessage:
        policy = self.command_policy
        loop = asyncio.get_running_loop()
        for _ in range(policy.retries + 1):
            fut: asyncio.Future[MavMessage] = loop.create_future()
            self._param_waiters.setdefault(name, []).append(fut)
            self._send(build())
            try:
                return await asyncio.wait_for(fut, policy.ack_timeout_s)
            except TimeoutError:
                continue
        raise CommandTimeout(M.MAV_CMD_REQUEST_MESSAGE, policy.retries + 1, policy.ack_timeout_s)

    # ---- missions ----

    async def upload_mission(
        self, items: Sequence[MissionItem], mission_type: int = M.MAV_MISSION_TYPE_MISSION
    ) -> None:
        raws = [to_raw(it) for it in items]
        async with self._mission_transfer() as inbox:
            await self._upload(inbox, raws, mission_type)

    async def download_mission(self, mission_type: int = M.MAV_MISSION_TYPE_MISSION) -> list[MissionItem]:
        async with self._mission_transfer() as inbox:
            raws = await self._download(inbox, mission_type)
        return [from_raw(r) for r in raws]

    async def clear_mission(self, mission_type: int = M.MAV_MISSION_TYPE_MISSION) -> None:
        async with self._mission_transfer() as inbox:
            msg = self._mav.mission_clear_all_encode(self.system_id, self.component_id, mission_type)
            ack = await self._exchange(
                inbox,
                msg,
                lambda m: m.get_type() == "MISSION_ACK" and _mtype(m) == mission_type,
                "clear",
                mission_type,
            )
            if ack.type != M.MAV_MISSION_ACCEPTED:
                raise MissionTransferError("clear", ack.type, mission_type)

    async def set_current_mission_item(self, seq: int) -> None:
        async with self._mission_transfer() as inbox:
            msg = self._mav.mission_set_current_encode(self.system_id, self.component_id, seq)
            await self._exchange(
                inbox, msg, lambda m: m.get_type() == "MISSION_CURRENT" and m.seq == seq, "set current", 0
            )

    def _mission_transfer(self) -> _MissionTransfer:
        return _MissionTransfer(self)

    async def _exchange(
        self,
        inbox: asyncio.Queue[MavMessage],
        msg: MavMessage,
        wanted: Callable[[MavMessage], bool],
        operation: str,
        mission_type: int,
    ) -> MavMessage:
        """Send `msg` and wait for a reply that `wanted` accepts, resending on each step timeout."""
        policy = self.mission_policy
        for _ in range(policy.retries + 1):
            self._send(msg)
            deadline = time.monotonic() + policy.step_timeout_s
            while (left := deadline - time.monotonic()) > 0:
                try:
                    reply = await asyncio.wait_for(inbox.get(), left)
                except TimeoutError:
                    break
                if wanted(reply):
                    return reply
                if reply.get_type() == "MISSION_ACK" and _mtype(reply) == mission_type and reply.type != 0:
                    raise MissionTransferError(operation, reply.type, mission_type)
        raise MissionTimeout(operation, mission_type, f"no answer after {policy.retries + 1} tries")

    async def _upload(self, inbox: asyncio.Queue[MavMessage], raws: list[RawItem], mission_type: int) -> None:
        policy = self.mission_policy
        count = len(raws)
        last: MavMessage = self._mav.mission_count_encode(
            self.system_id, self.component_id, count, mission_type
        )
        highest_sent = -1
        tries = 0
        self._send(last)
        # A deadline per step, not a timeout per inbox read: unrelated messages in the inbox
        # (MISSION_CURRENT streams, other mission types) must not postpone the resend.
        deadline = time.monotonic() + policy.step_timeout_s
        while True:
            try:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError
                reply = await asyncio.wait_for(inbox.get(), left)
            except TimeoutError:
                tries += 1
                if tries > policy.retries:
                    raise MissionTimeout(
                        "upload", mission_type, f"no answer after item {highest_sent}"
                    ) from None
                self._send(last)
                deadline = time.monotonic() + policy.step_timeout_s
                continue
            kind = reply.get_type()
            if _mtype(reply) != mission_type:
                continue
            if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
                seq = reply.seq
                if not 0 <= seq < count:
                    raise MissionTransferError(
                        "upload", M.MAV_MISSION_INVALID_SEQUENCE, mission_type, f"asked for {seq}"
                    )
                last = self._item_message(raws[seq], seq, mission_type, as_int=kind == "MISSION_REQUEST_INT")
                highest_sent = max(highest_sent, seq)
                tries = 0
                self._send(last)
                deadline = time.monotonic() + policy.step_timeout_s
            elif kind == "MISSION_ACK":
                if reply.type != M.MAV_MISSION_ACCEPTED:
                    raise MissionTransferError("upload", reply.type, mission_type)
                if count and highest_sent < count - 1:
                    raise MissionTransferError(
                        "upload", M.MAV_MISSION_ERROR, mission_type, "accepted before the last item"
                    )
                return

    def _item_message(self, raw: RawItem, seq: int, mission_type: int, as_int: bool) -> MavMessage:
        current = 1 if seq == 0 else 0
        head = (self.system_id, self.component_id, seq, raw.frame, raw.command, current, raw.autocontinue)
        params = (raw.param1, raw.param2, raw.param3, raw.param4)
        if as_int:
            return self._mav.mission_item_int_encode(*head, *params, raw.x, raw.y, raw.z, mission_type)
        scale = 1e-7 if raw.frame != M.MAV_FRAME_MISSION else 1.0  # MISSION_ITEM: float degrees
        return self._mav.mission_item_encode(
            *head, *params, raw.x * scale, raw.y * scale, raw.z, mission_type
        )

    async def _download(self, inbox: asyncio.Queue[MavMessage], mission_type: int) -> list[RawItem]:
        mav = self._mav
        count_msg = await self._exchange(
            inbox,
            mav.mission_request_list_encode(self.system_id, self.component_id, mission_type),
            lambda m: m.get_type() == "MISSION_COUNT" and _mtype(m) == mission_type,
            "download",
            mission_type,
        )
        raws: list[RawItem] = []
        for seq in range(count_msg.count):

            def is_item(m: MavMessage, want: int = seq) -> bool:
                return bool(
                    m.get_type() == "MISSION_ITEM_INT" and m.seq == want and _mtype(m) == mission_type
                )

            item = await self._exchange(
                inbox,
                mav.mission_request_int_encode(self.system_id, self.component_id, seq, mission_type),
                is_item,
                "download",
                mission_type,
            )
            raws.append(
                RawItem(
                    item.command,
                    item.frame,
                    item.param1,
                    item.param2,
                    item.param3,
                    item.param4,
                    item.x,
                    item.y,
                    item.z,
                    item.autocontinue,
                )  # fmt: skip
            )
        self._send(
            mav.mission_ack_encode(self.system_id, self.component_id, M.MAV_MISSION_ACCEPTED, mission_type)
        )
        return raws


class _MissionTransfer:
    """One mission transfer at a time per vehicle; mission messages go to its inbox."""

    def __init__(self, vehicle: Vehicle) -> None:
        self.vehicle = vehicle

    async def __aenter__(self) -> asyncio.Queue[MavMessage]:
        await self.vehicle._mission_lock.acquire()
        inbox: asyncio.Queue[MavMessage] = asyncio.Queue()
        self.vehicle._mission_inbox = inbox
        return inbox

    async def __aexit__(self, *exc: object) -> None:
        self.vehicle._mission_inbox = None
        self.vehicle._mission_lock.release()


@functools.lru_cache(maxsize=64)
def _mode_name(custom_mode: int) -> str:
    mode = Px4Mode.from_custom_mode(custom_mode)
    return mode.label if mode is not None else f"CUSTOM({custom_mode})"


def _mtype(msg: MavMessage) -> int:
    return int(getattr(msg, "mission_type", 0))


_TELEMETRY: dict[str, Callable[[Vehicle, MavMessage], None]] = {
    "HEARTBEAT": Vehicle._on_heartbeat,
    "GLOBAL_POSITION_INT": Vehicle._on_global_position,
    "EXTENDED_SYS_STATE": Vehicle._on_extended_sys_state,
    "SYS_STATUS": Vehicle._on_sys_status,
    "BATTERY_STATUS": Vehicle._on_battery_status,
    "GPS_RAW_INT": Vehicle._on_gps_raw,
    "MISSION_CURRENT": Vehicle._on_mission_current,
    "MISSION_ITEM_REACHED": Vehicle._on_item_reached,
    "HOME_POSITION": Vehicle._on_home,
    "STATUSTEXT": Vehicle._on_statustext,
    "WIND_COV": Vehicle._on_wind_cov,
    "SYSTEM_TIME": Vehicle._on_system_time,
}
