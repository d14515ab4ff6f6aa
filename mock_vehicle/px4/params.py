"""PX4's common parameters, served through PARAM_REQUEST_LIST / READ / SET.

The table is `data/px4_params.csv`: name, MAVLink type, PX4's default and range,
from PX4's published parameter metadata. The mock's airframe then overrides a
few defaults, as a PX4 airframe file does: the speeds come from the scenario's
`VehicleSpec`, and the take-off, return and battery-failsafe settings keep the
values the mock has always flown with (`AIRFRAME_DEFAULTS`).

PX4 does not enforce the metadata ranges on a PARAM_SET (they guide the ground
station); neither does the mock. The wire format (INT32 carried bytewise) is
`mavlink_bridge.params`, shared with the client.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Final

from pymavlink.dialects.v20 import common as mavlink2

REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32
INT32 = mavlink2.MAV_PARAM_TYPE_INT32
_TYPES: Final = {"REAL32": REAL32, "INT32": INT32}
MAX_NAME_LEN: Final = 16  # PARAM_VALUE.param_id

# The mock airframe's own defaults (PX4's in brackets): a 10 m take-off [2.5], a 30 m
# return altitude [60], return at critical and land at emergency battery [0: warn only],
# the generic quadrotor airframe [0].
AIRFRAME_DEFAULTS: Final[Mapping[str, float]] = {
    "MIS_TAKEOFF_ALT": 10.0,
    "RTL_RETURN_ALT": 30.0,
    "COM_LOW_BAT_ACT": 3,
    "SYS_AUTOSTART": 4001,
}


@dataclass(frozen=True)
class ParamSpec:
    """One parameter as PX4's metadata describes it; min/max None where PX4 gives none."""

    name: str
    param_type: int
    default: float
    min: float | None = None
    max: float | None = None
    group: str = ""


@dataclass
class Param:
    spec: ParamSpec
    value: float

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def param_type(self) -> int:
        return self.spec.param_type


class ParamDataError(ValueError):
    """The parameter data file is malformed (names the line and the field)."""


def _number(text: str, param_type: int, where: str, field: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ParamDataError(f"{where}: {field} {text!r} is not a number") from None
    if not math.isfinite(value):
        raise ParamDataError(f"{where}: {field} must be finite")
    if param_type == INT32 and value != round(value):
        raise ParamDataError(f"{where}: {field} {text!r} is not an integer (INT32)")
    return value


def parse_param_specs(lines: Iterable[str], source: str = "params") -> list[ParamSpec]:
    """Specs from CSV lines (`#` comments, a header row `name,type,default,min,max,group`)."""
    rows = csv.reader(line for line in lines if line.strip() and not line.lstrip().startswith("#"))
    header = next(rows, None)
    if header is None or [h.strip() for h in header[:3]] != ["name", "type", "default"]:
        raise ParamDataError(f"{source}: the first row must be the header name,type,default,min,max,group")
    specs: list[ParamSpec] = []
    seen: set[str] = set()
    for i, row in enumerate(rows, start=2):
        where = f"{source} row {i}"
        if len(row) < 3:
            raise ParamDataError(f"{where}: needs at least name, type and default")
        name, type_name, default = (c.strip() for c in row[:3])
        low, high, group = ([*row[3:], "", "", ""])[:3]
        if not name or len(name) > MAX_NAME_LEN:
            raise ParamDataError(f"{where}: name {name!r} must be 1–{MAX_NAME_LEN} characters")
        if name in seen:
            raise ParamDataError(f"{where}: {name} is listed twice")
        if type_name not in _TYPES:
            raise ParamDataError(f"{where}: type {type_name!r} must be REAL32 or INT32")
        param_type = _TYPES[type_name]
        specs.append(
            ParamSpec(
                name,
                param_type,
                _number(default, param_type, where, "default"),
                _number(low, param_type, where, "min") if low.strip() else None,
                _number(high, param_type, where, "max") if high.strip() else None,
                group.strip(),
            )
        )
        seen.add(name)
    return specs


@cache
def px4_param_specs() -> tuple[ParamSpec, ...]:
    """The packaged PX4 parameter table (read once)."""
    text = resources.files("mock_vehicle.px4").joinpath("data/px4_params.csv").read_text("utf-8")
    return tuple(parse_param_specs(text.splitlines(), "px4_params.csv"))


def default_params(cruise_m_s: float, max_m_s: float, climb_m_s: float, land_m_s: float) -> list[Param]:
    """PX4's table with the mock airframe's defaults: the speeds of its `VehicleSpec`."""
    overrides: dict[str, float] = {
        **AIRFRAME_DEFAULTS,
        "MPC_XY_CRUISE": cruise_m_s,
        "MPC_XY_VEL_MAX": max_m_s,
        "MPC_TKO_SPEED": climb_m_s,
        "MPC_Z_VEL_MAX_UP": climb_m_s,
        "MPC_LAND_SPEED": land_m_s,
        "MPC_Z_VEL_MAX_DN": land_m_s,
    }
    specs = px4_param_specs()
    missing = set(overrides) - {s.name for s in specs}
    if missing:
        raise ParamDataError(f"px4_params.csv lacks parameters the mock uses: {sorted(missing)}")
    return [Param(s, float(overrides.get(s.name, s.default))) for s in specs]


class ParamTable:
    """Parameters by name and by index (PARAM_VALUE's param_index is the table order)."""

    def __init__(self, params: list[Param]) -> None:
        self._params = {p.name: p for p in params}
        self._order = [p.name for p in params]
        self._index = {name: i for i, name in enumerate(self._order)}

    def __len__(self) -> int:
        return len(self._order)

    def __getitem__(self, name: str) -> float:
        return self._params[name].value

    def get(self, name: str) -> Param | None:
        return self._params.get(name)

    def by_index(self, index: int) -> Param | None:
        return self._params[self._order[index]] if 0 <= index < len(self._order) else None

    def index_of(self, name: str) -> int:
        return self._index[name]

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
