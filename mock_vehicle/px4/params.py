"""A small PX4-named parameter set, served through PARAM_REQUEST_LIST / READ / SET.

The wire format (INT32 bytewise) is `mavlink_bridge.params`, shared with the client.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32
INT32 = mavlink2.MAV_PARAM_TYPE_INT32


@dataclass
class Param:
    name: str
    value: float
    param_type: int
    description: str


def default_params(cruise_m_s: float, max_m_s: float, climb_m_s: float, land_m_s: float) -> list[Param]:
    """The parameters the mock honours, with PX4's defaults where PX4 has one."""
    return [
        Param("MIS_TAKEOFF_ALT", 10.0, REAL32, "take-off altitude above home (m)"),
        Param("MPC_XY_CRUISE", cruise_m_s, REAL32, "cruise speed in missions and goto (m/s)"),
        Param("MPC_XY_VEL_MAX", max_m_s, REAL32, "maximum horizontal speed (m/s)"),
        Param("MPC_TKO_SPEED", climb_m_s, REAL32, "take-off climb rate (m/s)"),
        Param("MPC_Z_VEL_MAX_UP", climb_m_s, REAL32, "climb rate (m/s)"),
        Param("MPC_LAND_SPEED", land_m_s, REAL32, "landing descent rate (m/s)"),
        Param("MPC_Z_VEL_MAX_DN", land_m_s, REAL32, "descent rate (m/s)"),
        Param("NAV_ACC_RAD", 10.0, REAL32, "default waypoint acceptance radius (m)"),
        Param("RTL_RETURN_ALT", 30.0, REAL32, "return altitude above home (m)"),
        Param("BAT_LOW_THR", 0.15, REAL32, "low battery: warning, and arming refused below it (fraction)"),
        Param("BAT_CRIT_THR", 0.07, REAL32, "critical battery: the failsafe acts (fraction)"),
        Param("BAT_EMERGEN_THR", 0.05, REAL32, "emergency battery: land now (fraction)"),
        Param(
            "COM_LOW_BAT_ACT",
            3,
            INT32,
            "0 warn only, 2 land at critical, 3 return at critical and land at emergency",
        ),
        Param("COM_DISARM_LAND", 2.0, REAL32, "auto-disarm this long after landing (s)"),
        Param("SYS_AUTOSTART", 4001, INT32, "airframe (generic quadrotor)"),
    ]


class ParamTable:
    def __init__(self, params: list[Param]) -> None:
        self._params = {p.name: p for p in params}
        self._order = [p.name for p in params]

    def __len__(self) -> int:
        return len(self._order)

    def __getitem__(self, name: str) -> float:
        return self._params[name].value

    def get(self, name: str) -> Param | None:
        return self._params.get(name)

    def by_index(self, index: int) -> Param | None:
        return self._params[self._order[index]] if 0 <= index < len(self._order) else None

    def index_of(self, name: str) -> int:
        return self._order.index(name)

    def set(self, name: str, value: float) -> Param | None:
        """Set a known parameter (INT32 values are rounded); None for an unknown name or a
        value that is not finite (refused, the old value stays)."""
        p = self._params.get(name)
        if p is None or not math.isfinite(value):
            return None
        p.value = float(round(value)) if p.param_type == INT32 else float(value)
        return p

    def __iter__(self) -> Iterator[Param]:
        return (self._params[n] for n in self._order)
