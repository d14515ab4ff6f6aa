"""A small typed mission-item model, with units in names, and its MAVLink form.

Positions are WGS84 degrees with altitude relative to home (frame
GLOBAL_RELATIVE_ALT_INT). `RawItem` carries anything else unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

M = mavlink2
FRAME_REL = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
FRAME_MISSION = M.MAV_FRAME_MISSION
NAN = math.nan


@dataclass(frozen=True)
class Waypoint:
    lat_deg: float
    lon_deg: float
    rel_alt_m: float
    hold_s: float = 0.0
    acceptance_radius_m: float = 0.0  # 0: the vehicle's default (NAV_ACC_RAD)
    yaw_deg: float = NAN


@dataclass(frozen=True)
class Takeoff:
    rel_alt_m: float
    lat_deg: float = NAN
    lon_deg: float = NAN


@dataclass(frozen=True)
class Land:
    lat_deg: float = NAN  # NaN: where it is
    lon_deg: float = NAN


@dataclass(frozen=True)
class ReturnToLaunch:
    pass


@dataclass(frozen=True)
class ChangeSpeed:
    speed_m_s: float
    ground_speed: bool = True


@dataclass(frozen=True)
class LoiterTime:
    lat_deg: float
    lon_deg: float
    rel_alt_m: float
    time_s: float


@dataclass(frozen=True)
class RawItem:
    """Any MISSION_ITEM_INT, as its fields."""

    command: int
    frame: int = FRAME_MISSION
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    autocontinue: int = 1


MissionItem = Waypoint | Takeoff | Land | ReturnToLaunch | ChangeSpeed | LoiterTime | RawItem


def _e7(deg: float) -> int:
    return 0 if math.isnan(deg) else int(round(deg * 1e7))


def _deg(e7: int) -> float:
    return NAN if e7 == 0 else e7 / 1e7


def to_raw(item: MissionItem) -> RawItem:
    """The MAVLink fields of an item (frame, params, x/y in degE7, z)."""
    match item:
        case Waypoint():
            return RawItem(
                M.MAV_CMD_NAV_WAYPOINT, FRAME_REL, item.hold_s, item.acceptance_radius_m, 0.0, item.yaw_deg,
                _e7(item.lat_deg), _e7(item.lon_deg), item.rel_alt_m,
            )  # fmt: skip
        case Takeoff():
            return RawItem(
                M.MAV_CMD_NAV_TAKEOFF, FRAME_REL, 0.0, 0.0, 0.0, NAN, _e7(item.lat_deg), _e7(item.lon_deg),
                item.rel_alt_m,
            )  # fmt: skip
        case Land():
            return RawItem(
                M.MAV_CMD_NAV_LAND, FRAME_REL, 0.0, 0.0, 0.0, NAN, _e7(item.lat_deg), _e7(item.lon_deg), 0.0
            )
        case ReturnToLaunch():
            return RawItem(M.MAV_CMD_NAV_RETURN_TO_LAUNCH, FRAME_MISSION)
        case ChangeSpeed():
            return RawItem(
                M.MAV_CMD_DO_CHANGE_SPEED,
                FRAME_MISSION,
                1.0 if item.ground_speed else 0.0,
                item.speed_m_s,
                -1.0,
            )
        case LoiterTime():
            lat, lon = _e7(item.lat_deg), _e7(item.lon_deg)
            return RawItem(
                M.MAV_CMD_NAV_LOITER_TIME, FRAME_REL, item.time_s, 0.0, 0.0, NAN, lat, lon, item.rel_alt_m
            )
        case RawItem():
            return item
    raise TypeError(f"not a mission item: {item!r}")


def from_raw(raw: RawItem) -> MissionItem:
    """The typed item for known commands in relative frames; `RawItem` otherwise."""
    rel = raw.frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT)
    cmd = raw.command
    if cmd == M.MAV_CMD_NAV_WAYPOINT and rel:
        return Waypoint(_deg(raw.x), _deg(raw.y), raw.z, raw.param1, raw.param2, raw.param4)
    if cmd == M.MAV_CMD_NAV_TAKEOFF and rel:
        return Takeoff(raw.z, _deg(raw.x), _deg(raw.y))
    if cmd == M.MAV_CMD_NAV_LAND and (rel or raw.frame == FRAME_MISSION):
        return Land(_deg(raw.x), _deg(raw.y))
    if cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
        return ReturnToLaunch()
    if cmd == M.MAV_CMD_DO_CHANGE_SPEED:
        return ChangeSpeed(raw.param2, raw.param1 != 0.0)
    if cmd == M.MAV_CMD_NAV_LOITER_TIME and rel:
        return LoiterTime(_deg(raw.x), _deg(raw.y), raw.z, raw.param1)
    return raw
