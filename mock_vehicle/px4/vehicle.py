"""A PX4-like quadrotor on MAVLink 2, flying the same physics as the fleet simulator.

It speaks as PX4 does (docs/mock-vehicle.md says how far): autopilot 12, quadrotor, component 1,
PX4 custom modes, COMMAND_ACK results, the mission protocol, parameters,
telemetry at PX4-like rates. It flies at a fixed physics step in simulated
time, `speedup` times faster than the wall clock, with the wind and gusts of
its scenario; telemetry rates are simulated time too (a client hears as many
reports per mission second as from a real PX4, within a per-link wall-clock
budget: `streams.py`), as is everything the vehicle reports about time
(SYSTEM_TIME, time_boot_ms). Altitude changes are flown before horizontal legs, as in the fleet
simulator, so the two agree on durations and energy.

This module is the flight state machine; the state it advances is a
`FlightState` (`flight_state.py`), and nothing it uses imports it back. What
goes on the wire is elsewhere: the streams and their rates in `streams.py`
(built from the vehicle as a `TelemetrySource`), command semantics in
`commands.py` (carried out on the vehicle as a `CommandTarget`), the
parameter table in `params.py` and its protocol in `param_protocol.py`,
missions in `mission.py`, the gyro calibration in `calibration.py`.

Behaviour the mock does not have: no preflight auto-disarm, no geofence, no
orbit, no offboard, no RC; MANUAL/ALTCTL/POSCTL hold position.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Generic, TypeVar, overload

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.codec import MavlinkCodec, MavMessage, SigningConfig
from mavlink_bridge.transport import Address, UdpTransport
from mock_vehicle.geo import GeoOrigin
from mock_vehicle.physics.battery import battery_drain_rate_w, usable_capacity_wh
from mock_vehicle.physics.charging import soc_after_charge
from mock_vehicle.physics.leg import J_PER_WH, track_ground_speed_m_s
from mock_vehicle.physics.power import forward_power_w, vertical_power_w
from mock_vehicle.physics.wind import ou_stationary_sample, ou_step
from mock_vehicle.px4 import commands, streams
from mock_vehicle.px4.calibration import CANCELLED_TEXT, STARTED_TEXT, GyroCalibration
from mock_vehicle.px4.faults import FaultConfig, FaultState
from mock_vehicle.px4.flight_record import (
    TRACK_INTERVAL_S,
    Crash,
    FlightRecord,
    GroundState,
    Landing,
    MissionItemFlown,
    MissionReceived,
    TrackPoint,
)
from mock_vehicle.px4.flight_state import FlightState, LandedState
from mock_vehicle.px4.mission import POSITION_FRAMES, RELATIVE_FRAMES, MissionServer, StoredItem
from mock_vehicle.px4.modes import Px4Mode
from mock_vehicle.px4.param_protocol import ParamServer
from mock_vehicle.px4.params import ParamTable, default_params
from mock_vehicle.px4.sensors import Attitude, steady_attitude
from mock_vehicle.px4.stations import PadStation, StationRegistry
from mock_vehicle.px4.streams import StreamMode, StreamSchedule
from mock_vehicle.scenarios.model import VehicleSpec, Wind

__all__ = ["EventSink", "LandedState", "MockVehicle", "VehicleCounters", "VehicleSetup"]

log = logging.getLogger(__name__)

M = mavlink2
FULL_SOC = 0.99
PHYSICS_MIN_WALL_STEP_S = 0.002  # a physics step covers at least this much wall time
PHYSICS_MIN_WAKE_S = 0.02  # the physics loop wakes at most 50 times a wall second
# Messages whose target_component, when set, must be ours (PX4 ignores the others' traffic).
_AUTOPILOT_COMPONENTS = (0, M.MAV_COMP_ID_AUTOPILOT1)


@dataclass(frozen=True)
class VehicleSetup:
    """Everything one mock vehicle needs; `gcs` is where it sends first."""

    system_id: int
    name: str
    spec: VehicleSpec
    origin: GeoOrigin
    start_east_m: float = 0.0
    start_north_m: float = 0.0
    soc: float = 1.0
    state_of_health: float = 1.0
    wind: Wind = field(default_factory=Wind)
    speedup: float = 1.0
    physics_dt_s: float = 0.1
    seed: int = 0
    faults: FaultConfig = field(default_factory=FaultConfig)
    signing: SigningConfig | None = None
    gcs: Address = ("127.0.0.1", 14550)
    local: Address = ("127.0.0.1", 0)
    stream_mode: StreamMode = StreamMode.NORMAL

    def __post_init__(self) -> None:
        if not 1 <= self.system_id <= 254:
            raise ValueError(f"system id must be 1–254, got {self.system_id}")
        if self.speedup <= 0.0:
            raise ValueError("speedup must be positive")
        if self.physics_dt_s <= 0.0:
            raise ValueError("physics_dt_s must be positive")


@dataclass
class VehicleCounters:
    commands: int = 0
    commands_denied: int = 0
    commands_unsupported: int = 0
    telemetry_sent: dict[int, int] = field(default_factory=dict)


EventSink = Callable[[str, str], None]
T = TypeVar("T")


class _InState(Generic[T]):
    """A vehicle attribute kept in its `FlightState` under the same name (read and written there)."""

    def __set_name__(self, owner: type, name: str) -> None:
        self._name = name

    @overload
    def __get__(self, obj: None, owner: type) -> _InState[T]: ...
    @overload
    def __get__(self, obj: MockVehicle, owner: type) -> T: ...
    def __get__(self, obj: MockVehicle | None, owner: type) -> T | _InState[T]:
        if obj is None:
            return self
        value: T = getattr(obj.state, self._name)
        return value

    def __set__(self, obj: MockVehicle, value: T) -> None:
        setattr(obj.state, self._name, value)


class MockVehicle:
    """One emulated PX4 vehicle. `async with MockVehicle(setup) as v:` starts and stops it."""

    # The state block is `self.state` (flight_state.py); the vehicle's own names for it read and
    # write it there, for the fleet, the harnesses and the tests that address the vehicle.
    sim_time_s = _InState[float]()
    east_m = _InState[float]()
    north_m = _InState[float]()
    up_m = _InState[float]()
    vel_east_m_s = _InState[float]()
    vel_north_m_s = _InState[float]()
    vel_up_m_s = _InState[float]()
    heading_deg = _InState[float]()
    soc = _InState[float]()
    power_w = _InState[float]()
    energy_wh = _InState[float]()
    charge_consumed_mah = _InState[float]()
    armed = _InState[bool]()
    mode = _InState[Px4Mode]()
    landed_state = _InState[int]()
    crashed = _InState[bool]()
    home = _InState[tuple[float, float]]()
    local_origin = _InState[tuple[float, float]]()
    speed_m_s = _InState[float]()
    takeoff_alt_m = _InState[float]()
    hold_target = _InState[tuple[float, float, float] | None]()
    hold_yaw_deg = _InState[float | None]()
    mission_seq = _InState[int]()
    mission_state = _InState[int]()
    battery_level = _InState[int]()

    def __init__(
        self, setup: VehicleSetup, stations: StationRegistry | None = None, on_event: EventSink | None = None
    ) -> None:
        self.setup = setup
        self.sysid = setup.system_id
        self.spec = setup.spec
        self.geo = setup.origin
        self._on_event = on_event
        self._stations = stations
        self.rng = np.random.default_rng([setup.seed, setup.system_id])
        self.codec = MavlinkCodec(setup.system_id, M.MAV_COMP_ID_AUTOPILOT1, setup.signing)
        self.mav = self.codec.mav
        self.faults = FaultState.from_config(setup.faults)
        self.counters = VehicleCounters()
        spec = setup.spec
        self.params = ParamTable(
            default_params(
                spec.cruise_airspeed_m_s,
                spec.max_airspeed_m_s,
                spec.climb_rate_m_s,
                spec.descent_rate_m_s,
                spec.battery,
            )
        )
        self.rotor = spec.rotorcraft
        self.battery = spec.battery
        self.wind = setup.wind
        self.capacity_wh = usable_capacity_wh(self.battery, setup.state_of_health)
        self.state = FlightState(
            east_m=setup.start_east_m,
            north_m=setup.start_north_m,
            soc=setup.soc,
            home=(setup.start_east_m, setup.start_north_m),
            local_origin=(setup.start_east_m, setup.start_north_m),
            speed_m_s=spec.cruise_airspeed_m_s,
            takeoff_alt_m=self.params["MIS_TAKEOFF_ALT"],
        )
        self._item_timer_s: float | None = None
        self._landed_at_s: float | None = None
        self.calibration: GyroCalibration | None = None  # a gyro calibration under way
        self._pad: PadStation | None = None
        self._gust = ou_stationary_sample(setup.wind.params, self.rng)
        self._wind_e = setup.wind.mean_east_m_s
        self._wind_n = setup.wind.mean_north_m_s
        self.streams = StreamSchedule(setup.stream_mode, setup.speedup)
        self._power_cache: dict[float, float] = {}
        # The last (soc, power) → (volts, amps) streams.battery_now computed (numpy is slow per call).
        self.battery_reading: streams.BatteryReading | None = None
        self._drain_cache: dict[float, float] = {}
        self.boot_unix_s = time.time()
        self._transport: UdpTransport | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self.param_server = ParamServer(
            self.mav, self._send, self.params, self._param_changed, f"mock{self.sysid}"
        )
        self.missions = MissionServer(
            self.mav,
            self._send,
            time.monotonic,
            spec.max_airspeed_m_s,
            self._mission_replaced,
            lambda: self.faults.nack_code if self.faults.take_nack() else None,
            home_alt_m=self.geo.alt_m,  # home is on the ground at the origin's altitude
        )
        self.record = FlightRecord(self.sysid, setup.name)  # what it flew (flight_record.py)
        self._record_due_s = 0.0
        self._recorded_mode, self._recorded_armed, self._recorded_airborne = self.state.mode, False, False
        self._record_ground()
        self._record_sample()

    # ---- lifecycle ----

    async def start(self) -> None:
        self._transport = await UdpTransport.open(
            self.codec, self._on_message, local=self.setup.local, remote=self.setup.gcs
        )
        self.streams.start(asyncio.get_running_loop().time())
        self._tasks = [
            asyncio.create_task(self._physics_loop(), name=f"mock{self.sysid}-physics"),
            asyncio.create_task(self._telemetry_loop(), name=f"mock{self.sysid}-telemetry"),
        ]

    async def stop(self) -> None:
        await self.param_server.stop()
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._tasks = []
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        if self._stations is not None:
            self._stations.leave(self.sysid)

    async def __aenter__(self) -> MockVehicle:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    @property
    def local_address(self) -> Address:
        if self._transport is None:
            raise RuntimeError("vehicle is not running")
        return self._transport.local_address

    @property
    def airborne(self) -> bool:
        return self.state.airborne

    def set_soc(self, soc: float) -> None:
        """Force the state of charge (tests: battery failsafes, crashes)."""
        self.state.soc = soc

    def _event(self, text: str) -> None:
        log.info("%s: %s", self.setup.name, text)
        if self._on_event is not None:
            self._on_event(self.setup.name, text)

    # ---- link ----

    def _send(self, msg: MavMessage) -> None:
        if self.state.crashed or self._transport is None:
            return
        if self.faults.link_is_down(self.state.sim_time_s) or (
            self.faults.packet_loss > 0.0 and self.rng.random() < self.faults.packet_loss
        ):
            self.faults.dropped_out += 1
            return
        target = self._transport.remote
        if target is None:
            return
        data = self.codec.encode(msg)
        if self.faults.latency_s > 0.0:
            asyncio.get_running_loop().call_later(
                self.faults.latency_s, self._transport.send_bytes, data, target
            )
        else:
            self._transport.send_bytes(data, target)

    def _on_message(self, msg: MavMessage, addr: Address) -> None:
        if self.state.crashed:
            return
        if self.faults.link_is_down(self.state.sim_time_s) or (
            self.faults.packet_loss > 0.0 and self.rng.random() < self.faults.packet_loss
        ):
            self.faults.dropped_in += 1
            return
        if self.faults.latency_s > 0.0:
            asyncio.get_running_loop().call_later(self.faults.latency_s, self._dispatch, msg)
        else:
            self._dispatch(msg)

    def _dispatch(self, msg: MavMessage) -> None:
        if self.state.crashed:
            return
        kind = msg.get_type()
        if getattr(msg, "target_system", None) not in (None, 0, self.sysid):
            return  # for another vehicle on a shared link
        if getattr(msg, "target_component", None) not in (None, *_AUTOPILOT_COMPONENTS):
            return  # for another component of this system (a camera, a gimbal): PX4 ignores it
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(msg)
        elif kind.startswith("MISSION_") and kind != "MISSION_SET_CURRENT":
            self.missions.handle(msg)
        elif kind == "MISSION_SET_CURRENT":
            self.set_current(msg.seq)
        elif kind.startswith("PARAM_"):
            self.param_server.handle(msg)
        elif kind == "SET_MODE":
            mode = Px4Mode.from_custom_mode(msg.custom_mode)
            if mode is not None:
                self.set_mode(mode)
        elif kind == "PING" and msg.target_system == 0:
            self._send(
                self.mav.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent())
            )
        elif kind == "TIMESYNC" and msg.tc1 == 0:
            self._send(self.mav.timesync_encode(int(time.monotonic() * 1e9), msg.ts1))

    # ---- commands (their meaning: commands.py) ----

    def _command(self, msg: MavMessage) -> None:
        cmd = msg.command
        self.counters.commands += 1
        follow_up: list[MavMessage] = []
        if self.faults.take_deny():
            result = M.MAV_RESULT_DENIED
        else:
            try:
                result = commands.execute(self, cmd, commands.decode(msg), follow_up)
            except (ValueError, ArithmeticError) as err:  # a malformed parameter: answer, don't die
                log.warning("%s: command %d failed: %s", self.setup.name, cmd, err)
                result = M.MAV_RESULT_FAILED
        if result == M.MAV_RESULT_DENIED:
            self.counters.commands_denied += 1
        elif result == M.MAV_RESULT_UNSUPPORTED:
            self.counters.commands_unsupported += 1
        self._send(
            self.mav.command_ack_encode(cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        )
        for m in follow_up:
            self._send(m)

    def run_command(
        self,
        cmd: int,
        params: Sequence[float] = (),
        *,
        lat_deg: float = math.nan,
        lon_deg: float = math.nan,
        z_m: float = math.nan,
        frame: int = M.MAV_FRAME_GLOBAL,
    ) -> int:
        """Run a MAV_CMD in-process, as if it had arrived over MAVLink; returns the MAV_RESULT.

        For tests and embedding; no COMMAND_ACK is sent. Missing params are NaN.
        """
        follow_up: list[MavMessage] = []
        args = commands.CommandArgs.of(params, lat_deg, lon_deg, z_m, frame)
        result = commands.execute(self, cmd, args, follow_up)
        for m in follow_up:
            self._send(m)
        return result

    # ---- gyro calibration (the protocol: calibration.py) ----

    def start_gyro_calibration(self) -> MavMessage:
        """Start one; the "started" STATUSTEXT to send after the ACK, as PX4's worker does."""
        self.calibration = GyroCalibration(self.state.sim_time_s)
        return self.mav.statustext_encode(M.MAV_SEVERITY_INFO, STARTED_TEXT.encode())

    def cancel_calibration(self) -> None:
        self.calibration = None
        self.statustext(M.MAV_SEVERITY_CRITICAL, CANCELLED_TEXT)

    def _calibrate(self, calibration: GyroCalibration) -> None:
        texts, done = calibration.advance(self.state.sim_time_s)
        for text in texts:
            self.statustext(M.MAV_SEVERITY_INFO, text)
        if done:
            self.calibration = None

    @property
    def name(self) -> str:
        return self.setup.name

    def message(self, msg_id: int) -> MavMessage | None:
        """The message `msg_id` as it would go out now (streams.py); None if it cannot be built."""
        return streams.build(self, msg_id)

    def set_message_interval(self, msg_id: int, interval_us: float) -> None:
        self.streams.set_interval(msg_id, interval_us, asyncio.get_running_loop().time())

    def arm(self, arm: bool, force: bool) -> int:
        if not arm:
            if self.state.airborne and not force:
                self.statustext(M.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
                return M.MAV_RESULT_DENIED
            self._disarm("commanded", "Disarmed by external command")
            return M.MAV_RESULT_ACCEPTED
        if self.state.armed:
            return M.MAV_RESULT_ACCEPTED
        if self.state.crashed:
            return M.MAV_RESULT_DENIED
        if not force:
            if self.state.soc < self.params["BAT_LOW_THR"]:
                self.statustext(M.MAV_SEVERITY_CRITICAL, "Arming denied: low battery")
                return M.MAV_RESULT_DENIED
            if self.faults.gps_lost(self.state.sim_time_s):
                self.statustext(M.MAV_SEVERITY_CRITICAL, "Arming denied: no GPS fix, no home position")
                return M.MAV_RESULT_DENIED
        self.state.armed = True
        self._landed_at_s = None
        self._leave_pad()
        self._record_sample()
        self._event("armed")
        self.statustext(M.MAV_SEVERITY_INFO, "Armed by external command")
        # Say it now: a take-off report may follow before the next 1 Hz heartbeat.
        self._send(streams.heartbeat(self))
        return M.MAV_RESULT_ACCEPTED

    def _disarm(self, why: str, text: str) -> None:
        if self.state.armed:
            self.state.armed = False
            self._record_sample()
            self._event(f"disarmed ({why})")
            self.statustext(M.MAV_SEVERITY_INFO, text)
            self._send(streams.heartbeat(self))

    def takeoff(self, alt_m: float) -> int:
        """Climb to alt_m above home (AUTO.TAKEOFF), then hold."""
        self.state.takeoff_alt_m = alt_m
        result = self.set_mode(Px4Mode.TAKEOFF)
        if result == M.MAV_RESULT_ACCEPTED and not self.state.airborne:
            self.statustext(M.MAV_SEVERITY_INFO, f"Takeoff to {alt_m:.1f} meters above home")
        return result

    def reposition(self, target: tuple[float, float, float], yaw_deg: float | None) -> int:
        """Hold, then fly to target (east, north, up) and face yaw_deg there (None: the track's)."""
        self.set_mode(Px4Mode.HOLD)
        self.state.hold_target = target
        self.state.hold_yaw_deg = yaw_deg
        return M.MAV_RESULT_ACCEPTED

    def set_mode(self, mode: Px4Mode) -> int:
        if mode is Px4Mode.OFFBOARD:
            return M.MAV_RESULT_DENIED  # no setpoint stream in the mock
        if mode is Px4Mode.MISSION and not self.missions.mission:
            self.statustext(M.MAV_SEVERITY_CRITICAL, "Mission rejected: no mission")
            return M.MAV_RESULT_DENIED
        if mode is Px4Mode.HOLD:
            self.state.hold_target = None
        if mode is Px4Mode.MISSION and self.state.mission_state in (
            M.MISSION_STATE_NOT_STARTED,
            M.MISSION_STATE_PAUSED,
        ):
            self.state.mission_state = M.MISSION_STATE_ACTIVE
        if (
            self.state.mode is Px4Mode.MISSION
            and mode is not Px4Mode.MISSION
            and self.state.mission_state == M.MISSION_STATE_ACTIVE
        ):
            self.state.mission_state = M.MISSION_STATE_PAUSED
        if mode is not self.state.mode:
            self.state.mode = mode
            self._record_sample()
            self._event(f"mode {mode.label}")
            if self.state.airborne and mode is Px4Mode.LAND:
                self.statustext(M.MAV_SEVERITY_INFO, "Landing at current position")
            elif self.state.airborne and mode is Px4Mode.RTL:
                self.statustext(M.MAV_SEVERITY_INFO, "RTL: return to home")
            self._send(streams.heartbeat(self))
        return M.MAV_RESULT_ACCEPTED

    # ---- missions ----

    def _mission_replaced(self) -> None:
        self._record_mission()
        self.state.mission_seq = 0
        self._item_timer_s = None
        self.state.mission_state = (
            M.MISSION_STATE_NOT_STARTED if self.missions.mission else M.MISSION_STATE_NO_MISSION
        )
        if self.state.mode is Px4Mode.MISSION and self.missions.mission:
            self.state.mission_state = M.MISSION_STATE_ACTIVE
        self._send_mission_current()

    def set_current(self, seq: int) -> bool:
        if not 0 <= seq < len(self.missions.mission):
            return False
        self.state.mission_seq = seq
        self._item_timer_s = None
        if self.state.mission_state == M.MISSION_STATE_COMPLETE:
            self.state.mission_state = (
                M.MISSION_STATE_ACTIVE if self.state.mode is Px4Mode.MISSION else M.MISSION_STATE_NOT_STARTED
            )
        self._send_mission_current()
        return True

    def _send_mission_current(self) -> None:
        built = streams.build(self, M.MAVLINK_MSG_ID_MISSION_CURRENT)
        if built is not None:
            self._send(built)

    def _item_reached(self) -> None:
        self._record_sample()  # before it moves on: a hold's end is measured to here
        seq = self.state.mission_seq
        self._send(self.mav.mission_item_reached_encode(seq))
        self._event(f"mission item {seq} reached")
        self._item_timer_s = None
        self.state.mission_seq += 1
        if self.state.mission_seq >= len(self.missions.mission):
            self.state.mission_seq = len(self.missions.mission) - 1
            self.state.mission_state = M.MISSION_STATE_COMPLETE
            self._event("mission complete")
        self._send_mission_current()

    def _item_target(self, item: StoredItem) -> tuple[float, float, float]:
        east, north = self.state.east_m, self.state.north_m
        if item.has_position:
            east, north, _ = self.geo.to_local(item.lat_deg, item.lon_deg)
        up = item.z if item.frame in RELATIVE_FRAMES else item.z - self.geo.alt_m
        if item.z == 0.0 and item.frame in RELATIVE_FRAMES:
            up = self.state.up_m
        return east, north, up

    # ---- parameters (the protocol: param_protocol.py) ----

    def _param_changed(self, name: str) -> None:
        if name == "MPC_XY_CRUISE":
            self.state.speed_m_s = min(self.params["MPC_XY_CRUISE"], self.params["MPC_XY_VEL_MAX"])
        elif name == "MIS_TAKEOFF_ALT":
            self.state.takeoff_alt_m = self.params["MIS_TAKEOFF_ALT"]
        elif name == "BAT_LOW_THR" and not self.state.airborne:
            self._record_ground()  # the arming floor `stranded` compares with

    # ---- flight ----

    async def _physics_loop(self) -> None:
        loop = asyncio.get_running_loop()
        speedup = self.setup.speedup
        # Steps of physics_dt_s, coarser above 50x (no finer than 2 ms of wall time each); several
        # steps per wake-up above 10x, since a wake-up costs as much as a step and the loop is shared.
        max_step = max(self.setup.physics_dt_s, PHYSICS_MIN_WALL_STEP_S * speedup)
        period = max(self.setup.physics_dt_s / speedup, PHYSICS_MIN_WAKE_S)
        last = loop.time()
        while True:
            await asyncio.sleep(period)
            now = loop.time()
            todo = (now - last) * speedup
            last = now
            while todo > 1e-9:
                step = min(todo, max_step)
                self.step(step)
                todo -= step
            self.missions.poll()

    def step(self, dt_s: float) -> None:
        """Advance the world of this vehicle by dt_s simulated seconds."""
        if self.state.crashed:
            return
        landed_before = self.state.landed_state
        self._step(dt_s)
        if self.calibration is not None:
            self._calibrate(self.calibration)
        if self.state.landed_state != landed_before and not self.state.crashed:
            # Report take-off and touch-down at once, not at the next 1 Hz report, so
            # clients see them in the order they happened (before an auto-disarm).
            self._send(streams.extended_sys_state(self))
        # A track sample once a mission second, and at once on a change (cheap: the physics is hot).
        if (
            self.state.sim_time_s >= self._record_due_s
            or self.state.mode is not self._recorded_mode
            or self.state.armed is not self._recorded_armed
            or (self.state.landed_state != LandedState.ON_GROUND) is not self._recorded_airborne
        ):
            self._record_sample()

    def _step(self, dt_s: float) -> None:
        self.state.sim_time_s += dt_s
        sag = self.faults.sag_due(self.state.sim_time_s)
        if sag > 0.0:
            self.state.soc = max(0.0, self.state.soc - sag)
            self.statustext(M.MAV_SEVERITY_WARNING, f"Battery voltage sag: {sag * 100:.0f} %")
        self._gust = ou_step(self._gust, dt_s, self.setup.wind.params, self.rng)
        self.state.vel_east_m_s = self.state.vel_north_m_s = self.state.vel_up_m_s = 0.0
        self.state.power_w = 0.0
        if self.state.armed:
            self._fly(dt_s)
        elif self.state.airborne:
            self._crash("disarmed in the air")
            return
        else:
            self._on_ground(dt_s)
        if self.state.power_w > 0.0:
            drain_w = self.drain_w(self.state.power_w)
            self.state.soc -= drain_w * dt_s / (self.capacity_wh * J_PER_WH)
            self.state.energy_wh += drain_w * dt_s / J_PER_WH
            # Charge drawn at the pack's nominal voltage (what BATTERY_STATUS reports as consumed).
            self.state.charge_consumed_mah += drain_w * dt_s / self.battery.nominal_voltage_v / 3.6
        if self.state.airborne and self.state.soc <= 0.0:
            self._crash("battery depleted in the air")
            return
        self._battery_failsafe()

    def _fly(self, dt: float) -> None:
        mode = self.state.mode
        if mode is Px4Mode.TAKEOFF:
            if self._climb_to(self.state.takeoff_alt_m, dt):
                self.state.landed_state = LandedState.IN_AIR
                self._event(f"took off to {self.state.takeoff_alt_m:.0f} m")
                self.set_mode(Px4Mode.HOLD)
        elif mode is Px4Mode.LAND:
            self._descend_and_land(dt)
        elif mode is Px4Mode.RTL:
            self._return(dt)
        elif mode is Px4Mode.MISSION:
            self._mission_step(dt)
        elif not self.state.airborne:
            pass  # armed on the ground, waiting
        elif self.state.hold_target is not None:
            if self._go_to(self.state.hold_target, dt, 1.0) and self.state.hold_yaw_deg is not None:
                self.state.heading_deg = self.state.hold_yaw_deg % 360.0  # DO_REPOSITION's yaw, once there
        else:
            self._hover()
        if not self.state.airborne and self.state.armed:
            self._auto_disarm(dt)

    def _forward_power_w(self, airspeed_m_s: float) -> float:
        # A handful of distinct airspeeds per flight: cache, the physics step is hot.
        p = self._power_cache.get(airspeed_m_s)
        if p is None:
            p = self._power_cache[airspeed_m_s] = float(forward_power_w(airspeed_m_s, self.rotor))
        return p

    def drain_w(self, power_w: float) -> float:
        d = self._drain_cache.get(power_w)
        if d is None:
            if len(self._drain_cache) > 256:
                self._drain_cache.clear()
            d = self._drain_cache[power_w] = float(battery_drain_rate_w(power_w, self.battery))
        return d

    def _auto_disarm(self, dt: float) -> None:
        if self._landed_at_s is None:
            return
        if self.state.sim_time_s - self._landed_at_s >= self.params["COM_DISARM_LAND"]:
            self._disarm("landed", "Disarmed by landing")
            self._landed_at_s = None

    def _hover(self) -> None:
        self.state.power_w = self.rotor.hover_power_w

    def _climb_to(self, alt_m: float, dt: float) -> bool:
        """Climb or descend toward alt_m at the configured rates; True once there."""
        err = alt_m - self.state.up_m
        if abs(err) < 0.05:
            self.state.up_m = alt_m
            self._hover()
            return True
        rate = self.params["MPC_Z_VEL_MAX_UP"] if err > 0 else self.params["MPC_Z_VEL_MAX_DN"]
        if err > 0 and not self.state.airborne:
            rate = self.params["MPC_TKO_SPEED"]
            self.state.landed_state = LandedState.TAKEOFF
            self.statustext(M.MAV_SEVERITY_INFO, "Takeoff detected")
            self._landed_at_s = None
        move = min(abs(err), rate * dt)
        vz = math.copysign(move / dt, err)
        self.state.up_m += math.copysign(move, err)
        self.state.vel_up_m_s = vz
        self.state.power_w = vertical_power_w(
            max(-2.0 * self.rotor.mean_induced_velocity_hover_m_s, vz), self.rotor
        )
        return abs(alt_m - self.state.up_m) < 0.05

    def _fly_horizontal(self, east: float, north: float, dt: float, acceptance_m: float) -> bool:
        de, dn = east - self.state.east_m, north - self.state.north_m
        dist = math.hypot(de, dn)
        if dist <= max(acceptance_m, 0.01):
            self._hover()
            return True
        ue, un = de / dist, dn / dist
        airspeed = self.state.speed_m_s
        vg = track_ground_speed_m_s(
            ue, un, airspeed, self._wind_e + self._gust[0], self._wind_n + self._gust[1]
        )
        if vg <= 0.0:
            airspeed = self.params["MPC_XY_VEL_MAX"]  # hold the track at full speed if cruise cannot
            vg = track_ground_speed_m_s(
                ue, un, airspeed, self._wind_e + self._gust[0], self._wind_n + self._gust[1]
            )
        if self.faults.crawl_m_s is not None:
            vg = min(vg, self.faults.crawl_m_s)
        move = min(dist, vg * dt)
        self.state.east_m += ue * move
        self.state.north_m += un * move
        self.state.vel_east_m_s, self.state.vel_north_m_s = ue * move / dt, un * move / dt
        self.state.heading_deg = math.degrees(math.atan2(ue, un)) % 360.0
        self.state.power_w = self._forward_power_w(airspeed)
        return dist - move <= max(acceptance_m, 0.01)

    def _go_to(self, target: tuple[float, float, float], dt: float, acceptance_m: float) -> bool:
        east, north, up = target
        if not self._climb_to(up, dt):
            return False
        if self.state.landed_state == LandedState.TAKEOFF:
            self.state.landed_state = LandedState.IN_AIR
        return self._fly_horizontal(east, north, dt, acceptance_m)

    def _descend_and_land(self, dt: float) -> bool:
        if not self.state.airborne:
            return True
        self.state.landed_state = LandedState.LANDING
        rate = self.params["MPC_LAND_SPEED"]
        move = min(self.state.up_m, rate * dt)
        self.state.up_m -= move
        self.state.vel_up_m_s = -move / dt
        self.state.power_w = vertical_power_w(-rate, self.rotor)
        if self.state.up_m <= 1e-6:
            self.state.up_m = 0.0
            self.state.landed_state = LandedState.ON_GROUND
            self._landed_at_s = self.state.sim_time_s
            self._record_landing()
            self._event("landed")
            self.statustext(M.MAV_SEVERITY_INFO, "Landing detected")
            return True
        return False

    def _return(self, dt: float) -> bool:
        if not self.state.airborne:
            return True
        home_e, home_n = self.state.home
        if math.hypot(home_e - self.state.east_m, home_n - self.state.north_m) > 1.0:
            rtl_alt = max(self.state.up_m, self.params["RTL_RETURN_ALT"])
            self._go_to((home_e, home_n, rtl_alt), dt, 0.0)
            return False
        return self._descend_and_land(dt)

    def _mission_step(self, dt: float) -> None:
        items = self.missions.mission
        if not items or self.state.mission_state == M.MISSION_STATE_COMPLETE:
            if self.state.airborne:
                self._hover()
            return
        self.state.mission_state = M.MISSION_STATE_ACTIVE
        item = items[self.state.mission_seq]
        cmd = item.command
        if not self.state.airborne and cmd not in (M.MAV_CMD_NAV_TAKEOFF,) and _is_nav(cmd):
            # PX4 takes off on its own before the first position item.
            if not self._climb_to(self.params["MIS_TAKEOFF_ALT"], dt):
                return
            self.state.landed_state = LandedState.IN_AIR
            return
        if cmd == M.MAV_CMD_NAV_TAKEOFF:
            _, _, up = self._item_target(item)
            if self._climb_to(max(up, 1.0), dt):
                self.state.landed_state = LandedState.IN_AIR
                self._item_reached()
        elif cmd in (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_TIME, M.MAV_CMD_NAV_LOITER_UNLIM):
            radius = (
                item.param2
                if (cmd == M.MAV_CMD_NAV_WAYPOINT and item.param2 > 0)
                else self.params["NAV_ACC_RAD"]
            )
            if self._item_timer_s is None:
                if not self._go_to(self._item_target(item), dt, radius):
                    return
                self._item_timer_s = self.state.sim_time_s
                self._record_sample()  # the hold begins: the stay is measured from here
            self._hover()
            if cmd == M.MAV_CMD_NAV_LOITER_UNLIM:
                return
            hold = item.param1 if math.isfinite(item.param1) else 0.0
            if self.state.sim_time_s - self._item_timer_s >= hold:
                self._item_reached()
        elif cmd == M.MAV_CMD_NAV_LAND:
            if self.state.airborne and item.has_position:
                east, north, _ = self._item_target(item)
                if not self._fly_horizontal(east, north, dt, 0.5):
                    return
            if self._descend_and_land(dt):
                self._item_reached()
        elif cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            if self._return(dt):
                self._item_reached()
        elif cmd == M.MAV_CMD_NAV_DELAY:
            if self._item_timer_s is None:
                self._item_timer_s = self.state.sim_time_s
            self._hover()
            delay = item.param1 if item.param1 >= 0 else 0.0
            if self.state.sim_time_s - self._item_timer_s >= delay:
                self._item_reached()
        else:
            if cmd == M.MAV_CMD_DO_CHANGE_SPEED and item.param2 > 0:
                self.state.speed_m_s = min(item.param2, self.params["MPC_XY_VEL_MAX"])
            if self.state.airborne:
                self._hover()
            self._item_reached()  # items it cannot act on (gimbal, camera…) are stepped through

    def _on_ground(self, dt: float) -> None:
        if self._stations is None:
            return
        if self._pad is None:
            station = self._stations.station_at(self.state.east_m, self.state.north_m)
            if station is None or self.state.soc >= FULL_SOC:
                return
            self._pad = station
            self._event(f"at station {station.spec.id}")
        on_pad = self._stations.request_pad(self._pad, self.sysid)
        if not on_pad:
            return  # waiting its turn
        if not self.state.charging:
            self.state.charging = True
            self._event(f"charging on {self._pad.spec.id}")
        self.state.soc = min(
            FULL_SOC, soc_after_charge(self.state.soc, dt, self.capacity_wh, self._pad.charger)
        )
        if self.state.soc >= FULL_SOC:
            self._event(f"charged on {self._pad.spec.id}")
            self._leave_pad()
            self.state.battery_level = 0

    def _leave_pad(self) -> None:
        if self._stations is not None:
            self._stations.leave(self.sysid)
        self._pad = None
        self.state.charging = False

    @property
    def charging(self) -> bool:
        return self.state.charging

    @property
    def queued(self) -> bool:
        return self._pad is not None and not self.state.charging

    def _battery_failsafe(self) -> None:
        low, crit, emerg = (
            self.params["BAT_LOW_THR"],
            self.params["BAT_CRIT_THR"],
            self.params["BAT_EMERGEN_THR"],
        )
        level = (
            3
            if self.state.soc <= emerg
            else 2
            if self.state.soc <= crit
            else 1
            if self.state.soc <= low
            else 0
        )
        if level <= self.state.battery_level:
            if level < self.state.battery_level and level == 0:
                self.state.battery_level = 0
            return
        self.state.battery_level = level
        action = int(self.params["COM_LOW_BAT_ACT"])
        if level == 1:
            self.statustext(M.MAV_SEVERITY_WARNING, "Low battery level! Return advised")
            self._event("battery low")
            return
        if level == 2:
            self.statustext(M.MAV_SEVERITY_CRITICAL, "Critical battery level!")
            self._event("battery critical")
        else:
            self.statustext(M.MAV_SEVERITY_EMERGENCY, "Emergency battery level! Landing")
            self._event("battery emergency")
        if not self.state.airborne or not self.state.armed:
            return
        if action == 2 or (action == 3 and level == 3):
            self.statustext(M.MAV_SEVERITY_CRITICAL, "Failsafe activated: landing")
            self.set_mode(Px4Mode.LAND)
        elif action == 3 and level == 2 and self.state.mode is not Px4Mode.LAND:
            self.statustext(M.MAV_SEVERITY_CRITICAL, "Failsafe activated: returning to launch")
            self.set_mode(Px4Mode.RTL)

    def _crash(self, why: str) -> None:
        self.statustext(M.MAV_SEVERITY_EMERGENCY, f"Vehicle crashed: {why}")
        self._event(f"crashed: {why}")
        self.state.soc = max(0.0, self.state.soc)
        self.state.armed = False
        self.state.crashed = True  # silent from now on
        self._leave_pad()
        self.record.crashes.append(
            Crash(
                self.state.sim_time_s,
                self.state.east_m,
                self.state.north_m,
                self.state.up_m,
                self.state.soc,
                why,
            )
        )
        self._record_sample()

    # ---- the flight record (flight_record.py) ----

    def _record_sample(self) -> None:
        self._record_due_s = self.state.sim_time_s + TRACK_INTERVAL_S
        self._recorded_mode, self._recorded_armed = self.state.mode, self.state.armed
        self._recorded_airborne = self.state.airborne
        self.record.sample(
            TrackPoint(
                self.state.sim_time_s,
                self.state.east_m,
                self.state.north_m,
                self.state.up_m,
                self.state.soc,
                self.state.airborne,
                self.state.armed,
                self.state.mode.name,
            )
        )

    def _station_id_here(self) -> str | None:
        station = (
            None
            if self._stations is None
            else self._stations.station_at(self.state.east_m, self.state.north_m)
        )
        return None if station is None else station.spec.id

    def _record_ground(self) -> None:
        """Where the vehicle stands, for `FlightRecord.stranded` (at boot, on landing)."""
        self.record.ground = GroundState(self._station_id_here(), self.params["BAT_LOW_THR"])

    def _record_landing(self) -> None:
        self._record_ground()
        ground = self.record.ground
        station_id = None if ground is None else ground.station_id
        self.record.landings.append(
            Landing(self.state.sim_time_s, self.state.east_m, self.state.north_m, self.state.soc, station_id)
        )
        self._record_sample()

    def _record_mission(self) -> None:
        items = tuple(self._item_flown(it) for it in self.missions.mission)
        self.record.missions.append(MissionReceived(self.state.sim_time_s, items))

    def _item_flown(self, item: StoredItem) -> MissionItemFlown:
        east = north = up = math.nan
        if item.has_position:
            east, north, _ = self.geo.to_local(item.lat_deg, item.lon_deg)
        if item.frame in POSITION_FRAMES and not (item.z == 0.0 and item.frame in RELATIVE_FRAMES):
            up = item.z if item.frame in RELATIVE_FRAMES else item.z - self.geo.alt_m
        held = item.command in (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_TIME, M.MAV_CMD_NAV_DELAY)
        hold = item.param1 if held and math.isfinite(item.param1) and item.param1 > 0.0 else 0.0
        return MissionItemFlown(item.command, east, north, up, hold)

    # ---- telemetry (what each message holds: streams.py) ----

    def statustext(self, severity: int, text: str) -> None:
        self._send(self.mav.statustext_encode(severity, text.encode()[:50]))

    async def _telemetry_loop(self) -> None:
        loop = asyncio.get_running_loop()
        sent = self.counters.telemetry_sent
        while True:
            due, wake = self.streams.due(loop.time())
            for msg_id in due:
                built = streams.build(self, msg_id)
                if built is not None:
                    self._send(built)
                    sent[msg_id] = sent.get(msg_id, 0) + 1
            if self.state.crashed:
                return
            await asyncio.sleep(max(0.0, wake - loop.time()))

    def geodetic(self) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_m AMSL) now."""
        return self.geo.to_geodetic(self.state.east_m, self.state.north_m, self.state.up_m)

    def wind_ne_m_s(self) -> tuple[float, float]:
        """The wind at the vehicle now (north, east): the scenario's mean plus its gust."""
        return self._wind_n + float(self._gust[1]), self._wind_e + float(self._gust[0])

    def air_velocity_ne_m_s(self) -> tuple[float, float]:
        """Velocity through the air (north, east): ground velocity less the wind."""
        wind_n, wind_e = self.wind_ne_m_s()
        return self.state.vel_north_m_s - wind_n, self.state.vel_east_m_s - wind_e

    def attitude(self) -> Attitude:
        """Level on the ground; in the air, tilted to balance weight and drag (sensors.py)."""
        if not self.state.airborne:
            return Attitude(0.0, 0.0, math.radians(self.state.heading_deg))
        air_n, air_e = self.air_velocity_ne_m_s()
        return steady_attitude(air_n, air_e, self.state.heading_deg, self.rotor)


def _is_nav(cmd: int) -> bool:
    return cmd < M.MAV_CMD_NAV_LAST
