"""The telemetry a PX4 link streams unrequested, at PX4's rates, and how each message is built.

Rates are PX4's defaults (`mavlink_main.cpp`, `streams_mode_normal` and
`streams_mode_onboard`) for the messages the mock can fill: a GCS link runs in
normal mode; PX4 SITL's 14540 + i API links run in onboard mode. Rates are in
the vehicle's time (mission time), as everything else it reports: at speedup k
a stream of r Hz goes at r·k wall Hz, so a client hears as many reports per
mission second as from a PX4 flying in real time. A client changes a rate with
SET_MESSAGE_INTERVAL (the interval is the vehicle's time too). Two ceilings
keep a fast mock within what a machine can carry: `MAX_STREAM_HZ` wall Hz per
stream and `LINK_WALL_BUDGET_HZ` frames per wall second per link, shared out by
`allocate_wall_hz` (battery and position first). Values come from the
vehicle's physics (`sensors.py`); times in messages are simulated.

Beyond PX4's tables: HEARTBEAT (1 Hz, its own timer in PX4), MISSION_CURRENT
(1 Hz, PX4's mission manager), and SYSTEM_TIME at 1 Hz in normal mode as well
(PX4 streams it in onboard mode only).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Mapping
from enum import StrEnum
from typing import Final, Protocol

from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.codec import MavMessage
from mock_vehicle.geo import GeoOrigin, deg_to_e7
from mock_vehicle.physics.battery import (
    BatteryParams,
    discharge_current_a,
    open_circuit_voltage_v,
    terminal_voltage_v,
)
from mock_vehicle.physics.leg import J_PER_WH
from mock_vehicle.physics.power import RotorcraftParams
from mock_vehicle.px4 import sensors
from mock_vehicle.px4.faults import FaultState
from mock_vehicle.px4.flight_state import FlightState
from mock_vehicle.px4.mission import MissionServer
from mock_vehicle.px4.modes import Px4Mode
from mock_vehicle.px4.params import ParamTable
from mock_vehicle.scenarios.model import Wind

M = mavlink2
UINT16_MAX: Final = 65535
# The fastest one stream goes, in wall Hz (and the fastest a client may ask for, in the vehicle's time).
MAX_STREAM_HZ: Final = 50.0
# Frames per wall second one link carries at most once the speedup multiplies the rates (never less
# than it carries at speedup 1). Sized for 50 vehicles at 100x on a 2-core machine (docs/mock-vehicle.md,
# "How fast"): at 100x battery and position still come about every 2 mission seconds (2.2).
LINK_WALL_BUDGET_HZ: Final = 150.0
FLOOR_HZ: Final = 1.0  # wall Hz every stream keeps (at most its own rate) however short the budget
# PX4's "unlimited" streams (sent on every new sample): the mock's GPS gives a sample at 10 Hz.
UNLIMITED_HZ: Final = 10.0
BATCH_S: Final = 0.01  # streams due this close together go in one wake-up of the telemetry loop


BatteryReading = tuple[tuple[float, float], tuple[float, float]]  # (soc, power W) → (volts, amps)


class TelemetrySource(Protocol):
    """What the messages are built from: the vehicle's flight state, who it is and what it
    is made of, and what its physics says now (the mock vehicle is one)."""

    state: FlightState
    battery_reading: BatteryReading | None  # the last `battery_now` result (numpy is slow per call)

    @property
    def sysid(self) -> int: ...
    @property
    def mav(self) -> mavlink2.MAVLink: ...
    @property
    def geo(self) -> GeoOrigin: ...
    @property
    def battery(self) -> BatteryParams: ...
    @property
    def capacity_wh(self) -> float: ...
    @property
    def rotor(self) -> RotorcraftParams: ...
    @property
    def wind(self) -> Wind: ...
    @property
    def faults(self) -> FaultState: ...
    @property
    def params(self) -> ParamTable: ...
    @property
    def missions(self) -> MissionServer: ...
    @property
    def boot_unix_s(self) -> float: ...
    def geodetic(self) -> tuple[float, float, float]: ...
    def attitude(self) -> sensors.Attitude: ...
    def air_velocity_ne_m_s(self) -> tuple[float, float]: ...
    def wind_ne_m_s(self) -> tuple[float, float]: ...
    def drain_w(self, power_w: float) -> float: ...


class StreamMode(StrEnum):
    """PX4's MAVLink mode for a link (`mavlink start -m`)."""

    NORMAL = "normal"
    ONBOARD = "onboard"


_COMMON_HZ: Final[dict[int, float]] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
}

RATES_HZ: Final[Mapping[StreamMode, Mapping[int, float]]] = {
    StreamMode.NORMAL: {
        **_COMMON_HZ,
        M.MAVLINK_MSG_ID_ALTITUDE: 1.0,
        M.MAVLINK_MSG_ID_ATTITUDE: 15.0,
        M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 10.0,
        M.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
        M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
        M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
        M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: 1.0,
        M.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
        M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
        M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0,
        M.MAVLINK_MSG_ID_SCALED_PRESSURE: 1.0,
        M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
        M.MAVLINK_MSG_ID_VFR_HUD: 4.0,
        M.MAVLINK_MSG_ID_WIND_COV: 0.5,
    },
    StreamMode.ONBOARD: {
        **_COMMON_HZ,
        M.MAVLINK_MSG_ID_ALTITUDE: 10.0,
        M.MAVLINK_MSG_ID_ATTITUDE: 100.0,
        M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
        M.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
        M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
        M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
        M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: 1.0,
        M.MAVLINK_MSG_ID_GPS_RAW_INT: UNLIMITED_HZ,
        M.MAVLINK_MSG_ID_HIGHRES_IMU: 50.0,
        M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
        M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
        M.MAVLINK_MSG_ID_ODOMETRY: 30.0,
        M.MAVLINK_MSG_ID_SCALED_PRESSURE: 1.0,
        M.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
        M.MAVLINK_MSG_ID_VFR_HUD: 10.0,
        M.MAVLINK_MSG_ID_WIND_COV: 10.0,
    },
}


def default_rates_hz(mode: StreamMode) -> dict[int, float]:
    """The stream rates a link in this mode starts with, capped at MAX_STREAM_HZ."""
    return {msg_id: min(hz, MAX_STREAM_HZ) for msg_id, hz in RATES_HZ[mode].items()}


# What the scheduler reads, in the order the speedup's extra frames go to when the link's budget
# is short: first the values that change all the time (charge, position), then the state messages
# the vehicle also sends at once on every change (armed and mode, mission item, landed state), so
# their periodic copies only make up for a lost frame. Everything else comes last.
PRIORITY_TIERS: Final[tuple[frozenset[int], ...]] = (
    frozenset(
        {M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_BATTERY_STATUS, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT}
    ),
    frozenset(
        {M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_MISSION_CURRENT, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE}
    ),
)


def allocate_wall_hz(
    rates_hz: Mapping[int, float], speedup: float, budget_hz: float = LINK_WALL_BUDGET_HZ
) -> dict[int, float]:
    """Each stream's wall rate for mission-time rates `rates_hz` at `speedup`.

    A stream wants r·speedup wall Hz, at most MAX_STREAM_HZ. The link carries at most
    max(budget_hz, what it carries at speedup 1), so at speedup 1 nothing is cut. When the
    streams want more, each keeps a floor of r·min(speedup, 1), at most FLOOR_HZ (HEARTBEAT at
    least min(r, FLOOR_HZ): clients time the link out on the wall clock), and the rest of the
    budget goes to the tiers of PRIORITY_TIERS in order, then to the other streams; a tier that
    cannot have all it wants shares what is left max-min fairly (equal wall Hz each, none more
    than it wants), and the tiers after it stay at their floors.
    """
    floor: dict[int, float] = {}
    want: dict[int, float] = {}
    speed_1: dict[int, float] = {}
    for m, r in rates_hz.items():
        if r <= 0.0:
            continue
        scale = 1.0 if m == M.MAVLINK_MSG_ID_HEARTBEAT else min(speedup, 1.0)
        floor[m] = min(r * scale, FLOOR_HZ)
        want[m] = max(floor[m], min(r * speedup, MAX_STREAM_HZ))
        speed_1[m] = min(r, MAX_STREAM_HZ)
    budget = max(budget_hz, sum(speed_1.values()))
    if sum(want.values()) <= budget:
        return want
    wall = dict(floor)
    left = budget - sum(floor.values())
    ranked = frozenset().union(*PRIORITY_TIERS)
    for tier in (*PRIORITY_TIERS, frozenset(want) - ranked):
        members = [m for m in want if m in tier]
        needed = sum(want[m] - floor[m] for m in members)
        if not members or needed <= left:
            wall.update((m, want[m]) for m in members)
            left -= needed
            continue
        level = _water_level([(floor[m], want[m]) for m in members], left + sum(floor[m] for m in members))
        wall.update((m, min(max(level, floor[m]), want[m])) for m in members)
        break
    return wall


def _water_level(bounds: list[tuple[float, float]], supply: float) -> float:
    """The level L with sum(clamp(L, low, high)) == supply, for supply within the bounds' sums."""
    low_l, high_l = 0.0, max(high for _, high in bounds)
    for _ in range(60):  # bisection: a few dozen streams, called only when a rate changes
        mid = (low_l + high_l) / 2.0
        if sum(min(max(mid, lo), hi) for lo, hi in bounds) > supply:
            high_l = mid
        else:
            low_l = mid
    return low_l


SENSORS: Final = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_GPS
    | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | M.MAV_SYS_STATUS_SENSOR_BATTERY
)
CAPABILITIES: Final = (
    M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
)
_NAN_COVARIANCE: Final = [math.nan] + [0.0] * 20  # MAVLink: a NaN first element means "unknown"
_IMU_FIELDS_ALL: Final = 0x1FFF  # every HIGHRES_IMU field is fresh


def build(v: TelemetrySource, msg_id: int) -> MavMessage | None:
    """The message `msg_id` as the vehicle would send it now; None if it cannot build it
    (unknown id, or no GPS fix for a position message)."""
    builder = _BUILDERS.get(msg_id)
    if builder is None or (msg_id in _BATTERY_MESSAGES and v.faults.battery_is_silent(v.state.sim_time_s)):
        return None
    return builder(v)


def can_build(msg_id: int) -> bool:
    return msg_id in _BUILDERS


def _time_boot_ms(v: TelemetrySource) -> int:
    return int(v.state.sim_time_s * 1000.0) & 0xFFFFFFFF


def _time_usec(v: TelemetrySource) -> int:
    return int(v.state.sim_time_s * 1e6)


def heartbeat(v: TelemetrySource) -> MavMessage:
    base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if v.state.armed:
        base |= M.MAV_MODE_FLAG_SAFETY_ARMED
    if v.state.mode.is_auto:
        base |= (
            M.MAV_MODE_FLAG_AUTO_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        )
    else:
        base |= M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
    level = v.state.battery_level
    status = (
        M.MAV_STATE_EMERGENCY
        if level >= 3
        else M.MAV_STATE_CRITICAL
        if level == 2
        else M.MAV_STATE_ACTIVE
        if v.state.airborne
        else M.MAV_STATE_STANDBY
    )
    return v.mav.heartbeat_encode(
        M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base, v.state.mode.custom_mode, status
    )


def _sys_status(v: TelemetrySource) -> MavMessage:
    gps_lost = v.faults.gps_lost(v.state.sim_time_s)
    health = SENSORS & ~M.MAV_SYS_STATUS_SENSOR_GPS if gps_lost else SENSORS
    armable = not v.state.crashed and v.state.soc >= v.params["BAT_LOW_THR"] and not gps_lost
    if armable:
        health |= M.MAV_SYS_STATUS_PREARM_CHECK
    volts, amps = battery_now(v)
    present = SENSORS | M.MAV_SYS_STATUS_PREARM_CHECK
    return v.mav.sys_status_encode(
        present,
        present,
        health,
        100,
        int(volts * 1000),
        int(amps * 100),
        _percent(v.state.soc),
        0,
        0,
        0,
        0,
        0,
        0,
    )


def _percent(soc: float) -> int:
    return max(0, min(100, round(soc * 100)))


def battery_now(v: TelemetrySource) -> tuple[float, float]:
    """(terminal voltage V, current A) under the present load."""
    soc, power_w = max(v.state.soc, 0.0), v.state.power_w
    key = (soc, power_w)
    cached = v.battery_reading
    if cached is not None and cached[0] == key:
        return cached[1]  # SYS_STATUS and BATTERY_STATUS of one wake-up: computed once
    v_oc = float(open_circuit_voltage_v(soc, v.battery))
    if power_w <= 0.0:
        reading = (v_oc, 0.0)
    else:
        reading = (
            terminal_voltage_v(soc, power_w, v.battery),
            float(discharge_current_a(power_w, v_oc, v.battery)),
        )
    v.battery_reading = (key, reading)
    return reading


def _battery_status(v: TelemetrySource) -> MavMessage:
    volts, amps = battery_now(v)
    cells = min(v.battery.cells_in_series, 10)
    voltages = [int(volts * 1000 / v.battery.cells_in_series)] * cells + [UINT16_MAX] * (10 - cells)
    drain = v.drain_w(v.state.power_w) if v.state.power_w > 0 else 0.0
    remaining_s = int(max(v.state.soc, 0.0) * v.capacity_wh * J_PER_WH / drain) if drain > 0 else 0
    state = (
        M.MAV_BATTERY_CHARGE_STATE_CHARGING
        if v.state.charging
        else (
            M.MAV_BATTERY_CHARGE_STATE_OK,
            M.MAV_BATTERY_CHARGE_STATE_LOW,
            M.MAV_BATTERY_CHARGE_STATE_CRITICAL,
            M.MAV_BATTERY_CHARGE_STATE_EMERGENCY,
        )[v.state.battery_level]
    )
    return v.mav.battery_status_encode(
        0,
        M.MAV_BATTERY_FUNCTION_ALL,
        M.MAV_BATTERY_TYPE_LIPO,
        32767,
        voltages,
        int(amps * 100),
        int(v.state.charge_consumed_mah),
        int(v.state.energy_wh * J_PER_WH / 100.0),
        _percent(v.state.soc),
        remaining_s,
        state,
    )


def _heading_cdeg(v: TelemetrySource) -> int:
    # The yaw the vehicle holds, moving or not (PX4 reports its yaw estimate, never "unknown").
    return int(round(v.state.heading_deg * 100)) % 36000


def _global_position(v: TelemetrySource) -> MavMessage | None:
    if v.faults.gps_lost(v.state.sim_time_s):
        return None
    lat, lon, alt = v.geodetic()
    return v.mav.global_position_int_encode(
        _time_boot_ms(v),
        deg_to_e7(lat),
        deg_to_e7(lon),
        int(alt * 1000),
        int(v.state.up_m * 1000),
        int(v.state.vel_north_m_s * 100),
        int(v.state.vel_east_m_s * 100),
        int(-v.state.vel_up_m_s * 100),
        _heading_cdeg(v),
    )


def _gps_raw(v: TelemetrySource) -> MavMessage:
    lost = v.faults.gps_lost(v.state.sim_time_s)
    lat, lon, alt = v.geodetic()
    return v.mav.gps_raw_int_encode(
        _time_usec(v),
        M.GPS_FIX_TYPE_NO_FIX if lost else M.GPS_FIX_TYPE_3D_FIX,
        0 if lost else deg_to_e7(lat),
        0 if lost else deg_to_e7(lon),
        0 if lost else int(alt * 1000),
        UINT16_MAX if lost else 80,
        UINT16_MAX if lost else 120,
        int(math.hypot(v.state.vel_east_m_s, v.state.vel_north_m_s) * 100),
        _heading_cdeg(v),
        0 if lost else 14,
    )


def _local_ned(v: TelemetrySource, east_m: float, north_m: float, up_m: float) -> tuple[float, float, float]:
    """A point in the vehicle's local NED frame, whose origin is where it booted (PX4's EKF origin)."""
    e0, n0 = v.state.local_origin
    return north_m - n0, east_m - e0, -up_m


def _home_position(v: TelemetrySource) -> MavMessage | None:
    if v.faults.gps_lost(v.state.sim_time_s):
        return None
    lat, lon, alt = v.geo.to_geodetic(v.state.home[0], v.state.home[1], 0.0)
    x, y, z = _local_ned(v, v.state.home[0], v.state.home[1], 0.0)
    return v.mav.home_position_encode(
        deg_to_e7(lat),
        deg_to_e7(lon),
        int(alt * 1000),
        x,
        y,
        z,
        [1.0, 0.0, 0.0, 0.0],
        math.nan,
        math.nan,
        math.nan,
        _time_usec(v),
    )


def _gps_global_origin(v: TelemetrySource) -> MavMessage:
    lat, lon, alt = v.geo.to_geodetic(*v.state.local_origin, 0.0)
    return v.mav.gps_global_origin_encode(deg_to_e7(lat), deg_to_e7(lon), int(alt * 1000), _time_usec(v))


def _local_position(v: TelemetrySource) -> MavMessage:
    x, y, z = _local_ned(v, v.state.east_m, v.state.north_m, v.state.up_m)
    return v.mav.local_position_ned_encode(
        _time_boot_ms(v), x, y, z, v.state.vel_north_m_s, v.state.vel_east_m_s, -v.state.vel_up_m_s
    )


def _mission_current(v: TelemetrySource) -> MavMessage:
    total = len(v.missions.mission)
    state = M.MISSION_STATE_COMPLETE if total and v.faults.claims_mission_complete else v.state.mission_state
    return v.mav.mission_current_encode(
        v.state.mission_seq if total else 0, total, state, 1 if v.state.mode is Px4Mode.MISSION else 2
    )


def hardware_uid(system_id: int) -> list[int]:
    """AUTOPILOT_VERSION.uid2, the 18-byte hardware id MAVSDK reports as `hardware_uid` (PX4 puts
    the board's GUID there): derived from the system id, so each vehicle has its own and keeps
    it from run to run."""
    return list(hashlib.blake2b(f"uavsched-mock-px4-{system_id}".encode(), digest_size=18).digest())


def autopilot_version(v: TelemetrySource) -> MavMessage:
    return v.mav.autopilot_version_encode(
        CAPABILITIES,
        (1 << 24) | (15 << 16) | (0 << 8) | 255,  # 1.15.0 release
        0,
        0,
        0,
        [0] * 8,
        [0] * 8,
        [0] * 8,
        0,
        0,
        0x55AF_0000_0000_0000 | v.sysid,
        hardware_uid(v.sysid),
    )


def extended_sys_state(v: TelemetrySource) -> MavMessage:
    return v.mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, v.state.landed_state)


def _system_time(v: TelemetrySource) -> MavMessage:
    return v.mav.system_time_encode(int((v.boot_unix_s + v.state.sim_time_s) * 1e6), _time_boot_ms(v))


def _attitude(v: TelemetrySource) -> MavMessage:
    att = v.attitude()
    return v.mav.attitude_encode(_time_boot_ms(v), att.roll_rad, att.pitch_rad, att.yaw_rad, 0.0, 0.0, 0.0)


def _attitude_quaternion(v: TelemetrySource) -> MavMessage:
    w, x, y, z = v.attitude().quaternion()
    return v.mav.attitude_quaternion_encode(_time_boot_ms(v), w, x, y, z, 0.0, 0.0, 0.0)


def _odometry(v: TelemetrySource) -> MavMessage:
    att = v.attitude()
    x, y, z = _local_ned(v, v.state.east_m, v.state.north_m, v.state.up_m)
    vx, vy, vz = att.to_body(v.state.vel_north_m_s, v.state.vel_east_m_s, -v.state.vel_up_m_s)
    return v.mav.odometry_encode(
        _time_usec(v),
        M.MAV_FRAME_LOCAL_NED,
        M.MAV_FRAME_BODY_FRD,
        x,
        y,
        z,
        list(att.quaternion()),
        vx,
        vy,
        vz,
        0.0,
        0.0,
        0.0,
        _NAN_COVARIANCE,
        _NAN_COVARIANCE,
        0,
        M.MAV_ESTIMATOR_TYPE_GPS_INS,
        100,
    )


def _highres_imu(v: TelemetrySource) -> MavMessage:
    att = v.attitude()
    _, _, alt = v.geodetic()
    mag = att.to_body(*sensors.EARTH_FIELD_NED_GAUSS)
    return v.mav.highres_imu_encode(
        _time_usec(v),
        0.0,
        0.0,
        sensors.specific_force_z_m_s2(att),
        0.0,
        0.0,
        0.0,
        *mag,
        sensors.pressure_pa(alt) / 100.0,
        0.0,
        alt,
        sensors.temperature_c(alt),
        _IMU_FIELDS_ALL,
    )


def _scaled_pressure(v: TelemetrySource) -> MavMessage:
    _, _, alt = v.geodetic()
    return v.mav.scaled_pressure_encode(
        _time_boot_ms(v), sensors.pressure_pa(alt) / 100.0, 0.0, int(round(sensors.temperature_c(alt) * 100))
    )


def _altitude(v: TelemetrySource) -> MavMessage:
    _, _, alt = v.geodetic()
    return v.mav.altitude_encode(_time_usec(v), alt, alt, v.state.up_m, v.state.up_m, math.nan, math.nan)


def _vfr_hud(v: TelemetrySource) -> MavMessage:
    ground = math.hypot(v.state.vel_east_m_s, v.state.vel_north_m_s)
    air_n, air_e = v.air_velocity_ne_m_s() if v.state.airborne else (0.0, 0.0)
    throttle = int(min(100.0, v.state.power_w / (2.0 * v.rotor.hover_power_w) * 100.0))
    _, _, alt = v.geodetic()
    return v.mav.vfr_hud_encode(
        math.hypot(air_n, air_e), ground, int(v.state.heading_deg) % 360, throttle, alt, v.state.vel_up_m_s
    )


def _wind_cov(v: TelemetrySource) -> MavMessage:
    """PX4's wind estimate: the mock knows its wind exactly (mean plus its gust), so it sends that."""
    north, east = v.wind_ne_m_s()
    _, _, alt = v.geodetic()
    var = v.wind.gust_std_m_s**2
    return v.mav.wind_cov_encode(_time_usec(v), north, east, 0.0, var, 0.0, alt, 0.0, 0.0)


# Not sent while the vehicle's `battery_silent` fault is on.
_BATTERY_MESSAGES: Final = frozenset({M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_BATTERY_STATUS})

_BUILDERS: Final[dict[int, Callable[[TelemetrySource], MavMessage | None]]] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: heartbeat,
    M.MAVLINK_MSG_ID_SYS_STATUS: _sys_status,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: _system_time,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: _gps_raw,
    M.MAVLINK_MSG_ID_ATTITUDE: _attitude,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: _attitude_quaternion,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: _global_position,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: _local_position,
    M.MAVLINK_MSG_ID_MISSION_CURRENT: _mission_current,
    M.MAVLINK_MSG_ID_VFR_HUD: _vfr_hud,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: _battery_status,
    M.MAVLINK_MSG_ID_HOME_POSITION: _home_position,
    M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: _gps_global_origin,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: extended_sys_state,
    M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: autopilot_version,
    M.MAVLINK_MSG_ID_ODOMETRY: _odometry,
    M.MAVLINK_MSG_ID_HIGHRES_IMU: _highres_imu,
    M.MAVLINK_MSG_ID_SCALED_PRESSURE: _scaled_pressure,
    M.MAVLINK_MSG_ID_ALTITUDE: _altitude,
    M.MAVLINK_MSG_ID_WIND_COV: _wind_cov,
}


class StreamSchedule:
    """Which streams are due when: PX4's defaults for the link's mode, changed by
    SET_MESSAGE_INTERVAL. `rates_hz` are in the vehicle's time; `wall_hz` is what goes on the
    link at `speedup` (`allocate_wall_hz`). Times given to its methods are the event loop's."""

    def __init__(
        self, mode: StreamMode, speedup: float = 1.0, budget_hz: float = LINK_WALL_BUDGET_HZ
    ) -> None:
        self.mode = mode
        self.speedup = speedup
        self.budget_hz = budget_hz
        self.defaults = default_rates_hz(mode)
        self.rates_hz = dict(self.defaults)
        self.wall_hz = allocate_wall_hz(self.rates_hz, speedup, budget_hz)
        self._next_due: dict[int, float] = {}

    def start(self, now: float) -> None:
        self._next_due = dict.fromkeys(self.rates_hz, now)

    def set_rates(self, rates_hz: Mapping[int, float]) -> None:
        """Replace every stream's rate (vehicle's time) at once (benchmarks, tests)."""
        self.rates_hz = dict(rates_hz)
        self._reallocate()

    def set_interval(self, msg_id: int, interval_us: float, now: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL: < 0 stops the stream, 0 (or NaN) restores the default rate."""
        if not math.isfinite(interval_us) or interval_us == 0:
            if msg_id in self.defaults:
                self.rates_hz[msg_id] = self.defaults[msg_id]
            else:
                self.rates_hz.pop(msg_id, None)
        elif interval_us < 0:
            self.rates_hz.pop(msg_id, None)
        else:
            self.rates_hz[msg_id] = min(MAX_STREAM_HZ, 1e6 / interval_us)
            self._next_due[msg_id] = now
        self._reallocate()

    def _reallocate(self) -> None:
        self.wall_hz = allocate_wall_hz(self.rates_hz, self.speedup, self.budget_hz)

    def due(self, now: float) -> tuple[list[int], float]:
        """The streams due at `now` (their schedule advanced) and when the next one is due.

        A stream due within BATCH_S goes now, with the others: one wake-up for several streams,
        and no drift (its next time counts from when it was due)."""
        due: list[int] = []
        wake = now + 0.2
        horizon = now + BATCH_S
        next_due = self._next_due
        for msg_id, hz in self.wall_hz.items():
            at = next_due.get(msg_id, now)
            if at <= horizon:
                due.append(msg_id)
                # Keep the schedule (no drift); skip ahead if it fell far behind.
                at += 1.0 / hz
                if at < now:
                    at = now + 1.0 / hz
                next_due[msg_id] = at
            wake = min(wake, at)
        return due, wake
