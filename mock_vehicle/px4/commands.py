"""MAV_CMD semantics as PX4 applies them: what each command means, and what "not given" is.

A field a client leaves out keeps the vehicle's current value, as in PX4's
`mavlink_receiver` and navigator: NaN in a COMMAND_LONG parameter, and
INT32_MAX in both of COMMAND_INT's x and y (QGroundControl's "change
altitude" is a DO_REPOSITION with x = y = INT32_MAX: same place, new
altitude). A COMMAND_INT with x = y = 0 is also read as "no position" — no
client means the Gulf of Guinea.

What PX4 refuses is refused (DENIED, with a STATUSTEXT, nothing flown): its
receiver's checks for a float sent in the wrong message (a COMMAND_INT whose
x and y are both a NaN's bit pattern as an integer, a COMMAND_LONG whose
param5 and param6 are both INT32_MAX as a float), and, so that the mock never
flies toward a place that is not one, a command that goes somewhere
(`POSITION_COMMANDS`) with a latitude outside ±90°, a longitude outside ±180°
(one of x / y at INT32_MAX is such a coordinate, 214.7°) or an altitude
outside the mission items' range (`mission.MIN_ALT_M`…`MAX_ALT_M`). The
flight state machine in `vehicle.py` carries the commands out: a command sees the
vehicle as a `CommandTarget`, its state and the operations it may ask for.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Final, Protocol

from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.codec import MavMessage
from mock_vehicle.geo import GeoOrigin
from mock_vehicle.px4 import streams
from mock_vehicle.px4.calibration import GyroCalibration
from mock_vehicle.px4.flight_state import FlightState
from mock_vehicle.px4.mission import MAX_ALT_M, MIN_ALT_M, NAN_AS_INT32, RELATIVE_FRAMES, MissionServer
from mock_vehicle.px4.modes import Px4Mode
from mock_vehicle.px4.params import ParamTable

log = logging.getLogger(__name__)

M = mavlink2
INT32_MAX: Final = 2**31 - 1
FORCE_MAGIC: Final = 21196  # MAV_CMD_COMPONENT_ARM_DISARM p2: force
# Commands that send the vehicle somewhere: their coordinates and altitude must be ones.
POSITION_COMMANDS: Final = frozenset(
    {
        M.MAV_CMD_DO_REPOSITION,
        M.MAV_CMD_NAV_TAKEOFF,
        M.MAV_CMD_NAV_LAND,
        M.MAV_CMD_NAV_LOITER_UNLIM,
    }
)


@dataclass(frozen=True)
class CommandArgs:
    """A command's arguments with "not given" as NaN: p1…p4, then position and frame."""

    params: tuple[float, float, float, float]
    lat_deg: float = math.nan
    lon_deg: float = math.nan
    z_m: float = math.nan
    frame: int = M.MAV_FRAME_GLOBAL
    refusal: str | None = None  # why the message itself is refused, whatever the command

    @property
    def has_position(self) -> bool:
        return math.isfinite(self.lat_deg) and math.isfinite(self.lon_deg)

    @classmethod
    def of(
        cls,
        params: Sequence[float] = (),
        lat_deg: float = math.nan,
        lon_deg: float = math.nan,
        z_m: float = math.nan,
        frame: int = M.MAV_FRAME_GLOBAL,
    ) -> CommandArgs:
        p = [*params, *([math.nan] * 4)][:4]
        return cls((p[0], p[1], p[2], p[3]), lat_deg, lon_deg, z_m, frame)


def _is_int32_max(value: float) -> bool:
    # A float32 holds INT32_MAX as 2**31: either is COMMAND_INT's "not given" in the wrong message.
    return math.isclose(value, 2.0**31, rel_tol=1e-7)


def decode(msg: MavMessage) -> CommandArgs:
    """The arguments of a COMMAND_LONG or COMMAND_INT."""
    p = (msg.param1, msg.param2, msg.param3, msg.param4)
    if msg.get_type() == "COMMAND_INT":
        x, y = int(msg.x), int(msg.y)
        if x in NAN_AS_INT32 and y in NAN_AS_INT32:  # a NaN sent as an integer: not a place, not "keep"
            return CommandArgs(p, frame=msg.frame, refusal="x/y are a NaN sent as integers")
        if (x, y) in ((INT32_MAX, INT32_MAX), (0, 0)):
            return CommandArgs(p, math.nan, math.nan, msg.z, msg.frame)
        return CommandArgs(p, x / 1e7, y / 1e7, msg.z, msg.frame)
    if _is_int32_max(msg.param5) and _is_int32_max(msg.param6):
        # COMMAND_INT's "not given" sent in a COMMAND_LONG: not a place either.
        return CommandArgs(p, refusal="param5/param6 are INT32_MAX sent as floats")
    return CommandArgs(p, msg.param5, msg.param6, msg.param7, M.MAV_FRAME_GLOBAL)


def invalid_place(a: CommandArgs) -> str | None:
    """Why these coordinates or this altitude are not a place to fly to; None when they are
    (or are not given)."""
    if math.isfinite(a.lat_deg) and not -90.0 <= a.lat_deg <= 90.0:
        return f"latitude {a.lat_deg:g} out of range"
    if math.isfinite(a.lon_deg) and not -180.0 <= a.lon_deg <= 180.0:
        return f"longitude {a.lon_deg:g} out of range"
    if math.isfinite(a.z_m) and not MIN_ALT_M <= a.z_m <= MAX_ALT_M:
        return f"altitude {a.z_m:g} m out of range"
    return None


def as_int(value: float, default: int = 0) -> int:
    """A command parameter as an integer; NaN (unset, as clients send it) gives the default."""
    return int(value) if math.isfinite(value) else default


class CommandTarget(Protocol):
    """What a command reads and what it asks of the vehicle's state machine (`vehicle.py`
    carries each out: the mock vehicle is one)."""

    state: FlightState

    @property
    def name(self) -> str: ...
    @property
    def params(self) -> ParamTable: ...
    @property
    def geo(self) -> GeoOrigin: ...
    @property
    def missions(self) -> MissionServer: ...
    @property
    def calibration(self) -> GyroCalibration | None: ...
    def arm(self, arm: bool, force: bool) -> int: ...
    def set_mode(self, mode: Px4Mode) -> int: ...
    def takeoff(self, alt_m: float) -> int: ...
    def reposition(self, target: tuple[float, float, float], yaw_deg: float | None) -> int: ...
    def set_current(self, seq: int) -> bool: ...
    def set_message_interval(self, msg_id: int, interval_us: float) -> None: ...
    def start_gyro_calibration(self) -> MavMessage: ...
    def cancel_calibration(self) -> None: ...
    def statustext(self, severity: int, text: str) -> None: ...
    def message(self, msg_id: int) -> MavMessage | None: ...


Handler = Callable[[CommandTarget, CommandArgs, list[MavMessage]], int]


def execute(v: CommandTarget, cmd: int, args: CommandArgs, follow_up: list[MavMessage]) -> int:
    """Carry out one command; the MAV_RESULT. Messages to send after the ACK go to follow_up."""
    refusal = args.refusal or (invalid_place(args) if cmd in POSITION_COMMANDS else None)
    if refusal is not None:
        log.info("%s: command %d denied: %s", v.name, cmd, refusal)
        v.statustext(M.MAV_SEVERITY_CRITICAL, f"Command {cmd} denied: {refusal}")
        return M.MAV_RESULT_DENIED
    handler = _HANDLERS.get(cmd)
    if handler is None:
        return M.MAV_RESULT_UNSUPPORTED
    return handler(v, args, follow_up)


def _arm(v: CommandTarget, a: CommandArgs, _: list[MavMessage]) -> int:
    return v.arm(a.params[0] >= 0.5, as_int(a.params[1]) == FORCE_MAGIC)


def _set_mode(v: CommandTarget, a: CommandArgs, _: list[MavMessage]) -> int:
    mode = Px4Mode.from_main_sub(as_int(a.params[1]), as_int(a.params[2]))
    return M.MAV_RESULT_UNSUPPORTED if mode is None else v.set_mode(mode)


def _takeoff(v: CommandTarget, a: CommandArgs, _: list[MavMessage]) -> int:
    if not v.state.armed:
        v.statustext(M.MAV_SEVERITY_CRITICAL, "Takeoff denied: disarmed")
        return M.MAV_RESULT_DENIED
    minimum = v.params["MIS_TAKEOFF_ALT"]
    if math.isfinite(a.z_m):
        alt = a.z_m if a.frame in RELATIVE_FRAMES else a.z_m - v.geo.alt_m
        if alt < minimum:
            # PX4's navigator raises a take-off below MIS_TAKEOFF_ALT to it, and says so.
            v.statustext(M.MAV_SEVERITY_CRITICAL, f"Using minimum takeoff altitude: {minimum:.2f} m")
            alt = minimum
    else:
        alt = minimum
    return v.takeoff(alt)


def _land(v: CommandTarget, a: CommandArgs, _: list[MavMessage]) -> int:
    return v.set_mode(Px4Mode.LAND)


def _rtl(v: CommandTarget, a: CommandArgs, _: list[MavMessage]) -> int:
    return v.set_mode(Px4Mode.RTL)


def _loiter(v: CommandTarget, a: CommandArgs, _: list[MavMessage]) -> int:
    return v.set_mode(Px4Mode.HOLD)


def _reposition(v: CommandTarget, a: CommandArgs, _: list[MavMessage]) -> int:
    """DO_REPOSITION: each of position and altitude given or kept; p1 ground speed (< 0: keep)."""
    if not (v.state.armed and v.state.airborne):
        return M.MAV_RESULT_DENIED
    east, north, up = (
        v.state.east_m,
        v.state.north_m,
        v.state.up_m,
    )  # PX4: what is not given is where it is now
    if a.has_position:
        east, north = v.geo.to_local(a.lat_deg, a.lon_deg)[:2]
    if math.isfinite(a.z_m):
        up = a.z_m if a.frame in RELATIVE_FRAMES else a.z_m - v.geo.alt_m
    speed = a.params[0]
    if math.isfinite(speed) and speed > 0.0:
        v.state.speed_m_s = min(speed, v.params["MPC_XY_VEL_MAX"])
    yaw = a.params[3]
    return v.reposition((east, north, max(1.0, up)), yaw if math.isfinite(yaw) else None)


def _change_speed(v: CommandTarget, a: CommandArgs, _: list[MavMessage]) -> int:
    speed = a.params[1]
    if speed == -1.0 or math.isnan(speed):
        return M.MAV_RESULT_ACCEPTED  # no change
    if speed == -2.0:
        v.state.speed_m_s = v.params["MPC_XY_CRUISE"]
        return M.MAV_RESULT_ACCEPTED
    if not 0.0 < speed <= v.params["MPC_XY_VEL_MAX"]:
        return M.MAV_RESULT_DENIED
    v.state.speed_m_s = speed
    return M.MAV_RESULT_ACCEPTED


def _mission_start(v: CommandTarget, a: CommandArgs, _: list[MavMessage]) -> int:
    if not v.missions.mission:
        return M.MAV_RESULT_DENIED
    first = as_int(a.params[0], 0)
    if 0 <= first < len(v.missions.mission):
        v.set_current(first)
    return v.set_mode(Px4Mode.MISSION)


def _set_mission_current(v: CommandTarget, a: CommandArgs, _: list[MavMessage]) -> int:
    return M.MAV_RESULT_ACCEPTED if v.set_current(as_int(a.params[0], -1)) else M.MAV_RESULT_DENIED


def _send_once(v: CommandTarget, msg_id: int, follow_up: list[MavMessage]) -> int:
    built = v.message(msg_id)
    if built is None:
        return M.MAV_RESULT_DENIED
    follow_up.append(built)
    return M.MAV_RESULT_ACCEPTED


def _request_message(v: CommandTarget, a: CommandArgs, follow_up: list[MavMessage]) -> int:
    return _send_once(v, as_int(a.params[0], -1), follow_up)


def _capabilities(v: CommandTarget, a: CommandArgs, follow_up: list[MavMessage]) -> int:
    return _send_once(v, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, follow_up)


def _home(v: CommandTarget, a: CommandArgs, follow_up: list[MavMessage]) -> int:
    return _send_once(v, M.MAVLINK_MSG_ID_HOME_POSITION, follow_up)


def _message_interval(v: CommandTarget, a: CommandArgs, _: list[MavMessage]) -> int:
    msg_id = as_int(a.params[0], -1)
    if not streams.can_build(msg_id):
        return M.MAV_RESULT_DENIED
    v.set_message_interval(msg_id, a.params[1])
    return M.MAV_RESULT_ACCEPTED


def _preflight_calibration(v: CommandTarget, a: CommandArgs, follow_up: list[MavMessage]) -> int:
    """As PX4's commander: refused while armed or calibrating (all parameters 0 then cancels),
    a gyro calibration (p1 = 1) run; of the others the mock runs none."""
    # COMMAND_LONG's p5 and p6 (accelerometer/level, airspeed) arrive decoded as a position.
    p = [as_int(x) for x in (*a.params, a.lat_deg, a.lon_deg)]
    if v.calibration is not None:
        if not any(p):
            v.cancel_calibration()
            return M.MAV_RESULT_ACCEPTED
        return M.MAV_RESULT_TEMPORARILY_REJECTED
    if v.state.armed:
        return M.MAV_RESULT_TEMPORARILY_REJECTED
    if p[0] == 1:
        follow_up.append(v.start_gyro_calibration())
        return M.MAV_RESULT_ACCEPTED
    if not any(p):
        return M.MAV_RESULT_ACCEPTED  # PX4: "RC calibration ended", nothing to end
    return M.MAV_RESULT_UNSUPPORTED


_HANDLERS: Final[dict[int, Handler]] = {
    M.MAV_CMD_COMPONENT_ARM_DISARM: _arm,
    M.MAV_CMD_DO_SET_MODE: _set_mode,
    M.MAV_CMD_NAV_TAKEOFF: _takeoff,
    M.MAV_CMD_NAV_LAND: _land,
    M.MAV_CMD_NAV_RETURN_TO_LAUNCH: _rtl,
    M.MAV_CMD_NAV_LOITER_UNLIM: _loiter,
    M.MAV_CMD_DO_REPOSITION: _reposition,
    M.MAV_CMD_DO_CHANGE_SPEED: _change_speed,
    M.MAV_CMD_MISSION_START: _mission_start,
    M.MAV_CMD_DO_SET_MISSION_CURRENT: _set_mission_current,
    M.MAV_CMD_REQUEST_MESSAGE: _request_message,
    M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _capabilities,
    M.MAV_CMD_GET_HOME_POSITION: _home,
    M.MAV_CMD_SET_MESSAGE_INTERVAL: _message_interval,
    M.MAV_CMD_PREFLIGHT_CALIBRATION: _preflight_calibration,
}
