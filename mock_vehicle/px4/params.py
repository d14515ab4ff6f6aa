"""PX4's parameters, served through PARAM_REQUEST_LIST / READ / SET.

The table is `data/px4_params.csv`: name, MAVLink type, default, range and unit of
every parameter a multicopter uses in PX4's SITL build, generated from
PX4-Autopilot's own definitions by `scripts/generate_px4_params.py` (the PX4
commit is in the file's header). At start the mock applies its airframe profile
over those defaults, as a PX4 airframe file does (`airframe_profile`): the speeds
come from the scenario's `VehicleSpec`, the battery from its pack, and the
take-off, return and battery-failsafe settings are the ones the mock flies with.
docs/mock-vehicle.md lists each difference and why.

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

from mock_vehicle.physics.battery import BatteryParams

REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32
INT32 = mavlink2.MAV_PARAM_TYPE_INT32
_TYPES: Final = {"REAL32": REAL32, "INT32": INT32}
MAX_NAME_LEN: Final = 16  # PARAM_VALUE.param_id


@dataclass(frozen=True)
class ProfileValue:
    """One airframe setting over PX4's default, and why the mock's vehicle differs."""

    value: float
    why: str


# The settings of the mock's airframe that do not depend on the scenario's vehicle.
AIRFRAME_FIXED: Final[Mapping[str, ProfileValue]] = {
    "MIS_TAKEOFF_ALT": ProfileValue(
        10.0, "the take-off height the mock's flights and their tests were written for"
    ),
    "RTL_RETURN_ALT": ProfileValue(
        30.0, "return at the fleet's cruise altitude (VehicleSpec.cruise_alt_m, 30 m)"
    ),
    "COM_LOW_BAT_ACT": ProfileValue(
        3,
        "return at critical, land at emergency battery: the scheduler plans around it (PX4: warn only)",
    ),
    "SYS_AUTOSTART": ProfileValue(
        4001, "PX4's generic quadcopter airframe, as SITL's x500 reports (PX4: none)"
    ),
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
    unit: str = ""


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


_COLUMNS: Final = ("name", "type", "default", "min", "max", "unit", "group")


def _spec(cells: Mapping[str, str], where: str) -> ParamSpec:
    name, type_name = cells["name"], cells["type"]
    if not name or len(name) > MAX_NAME_LEN:
        raise ParamDataError(f"{where}: name {name!r} must be 1–{MAX_NAME_LEN} characters")
    if type_name not in _TYPES:
        raise ParamDataError(f"{where}: type {type_name!r} must be REAL32 or INT32")
    param_type = _TYPES[type_name]
    low, high = cells["min"], cells["max"]
    return ParamSpec(
        name,
        param_type,
        _number(cells["default"], param_type, where, "default"),
        _number(low, param_type, where, "min") if low else None,
        _number(high, param_type, where, "max") if high else None,
        cells["group"],
        cells["unit"],
    )


def parse_param_specs(lines: Iterable[str], source: str = "params") -> list[ParamSpec]:
    """Specs from CSV lines (`#` comments; a header row naming the columns: name, type and
    default first, then any of min, max, unit, group)."""
    rows = csv.reader(line for line in lines if line.strip() and not line.lstrip().startswith("#"))
    header = [h.strip() for h in next(rows, [])]
    if header[:3] != ["name", "type", "default"] or not set(header) <= set(_COLUMNS):
        raise ParamDataError(
            f"{source}: the first row must be the header name,type,default[,min,max,unit,group]"
        )
    specs: list[ParamSpec] = []
    seen: set[str] = set()
    for i, row in enumerate(rows, start=2):
        where = f"{source} row {i}"
        if len(row) < 3:
            raise ParamDataError(f"{where}: needs at least name, type and default")
        cells = dict.fromkeys(_COLUMNS, "") | {h: c.strip() for h, c in zip(header, row, strict=False)}
        spec = _spec(cells, where)
        if spec.name in seen:
            raise ParamDataError(f"{where}: {spec.name} is listed twice")
        specs.append(spec)
        seen.add(spec.name)
    return specs


@cache
def px4_param_specs() -> tuple[ParamSpec, ...]:
    """The packaged PX4 parameter table (read once)."""
    text = resources.files("mock_vehicle.px4").joinpath("data/px4_params.csv").read_text("utf-8")
    return tuple(parse_param_specs(text.splitlines(), "px4_params.csv"))


def airframe_profile(
    cruise_m_s: float, max_m_s: float, climb_m_s: float, land_m_s: float, battery: BatteryParams | None = None
) -> dict[str, ProfileValue]:
    """The mock airframe's settings over PX4's defaults: `AIRFRAME_FIXED`, the speeds of
    the scenario's `VehicleSpec` and, given, its battery pack."""
    profile: dict[str, ProfileValue] = {
        **AIRFRAME_FIXED,
        "MPC_XY_CRUISE": ProfileValue(cruise_m_s, "the vehicle's cruise airspeed (VehicleSpec)"),
        "MPC_XY_VEL_MAX": ProfileValue(max_m_s, "the vehicle's top airspeed (VehicleSpec)"),
        "MPC_TKO_SPEED": ProfileValue(climb_m_s, "take-off at the vehicle's climb rate (VehicleSpec)"),
        "MPC_Z_VEL_MAX_UP": ProfileValue(climb_m_s, "the vehicle's climb rate (VehicleSpec)"),
        "MPC_LAND_SPEED": ProfileValue(land_m_s, "land at the vehicle's descent rate (VehicleSpec)"),
        "MPC_Z_VEL_MAX_DN": ProfileValue(land_m_s, "the vehicle's descent rate (VehicleSpec)"),
    }
    if battery is not None:
        capacity_mah = battery.capacity_wh / battery.nominal_voltage_v * 1000.0
        profile["BAT1_N_CELLS"] = ProfileValue(battery.cells_in_series, "the pack's cells in series")
        profile["BAT1_CAPACITY"] = ProfileValue(
            round(capacity_mah), "the pack's capacity at its nominal voltage"
        )
    return profile


def default_params(
    cruise_m_s: float, max_m_s: float, climb_m_s: float, land_m_s: float, battery: BatteryParams | None = None
) -> list[Param]:
    """PX4's table with the mock airframe's profile applied over its defaults."""
    profile = airframe_profile(cruise_m_s, max_m_s, climb_m_s, land_m_s, battery)
    specs = px4_param_specs()
    missing = set(profile) - {s.name for s in specs}
    if missing:
        raise ParamDataError(f"px4_params.csv lacks parameters the mock uses: {sorted(missing)}")
    by_name = {name: setting.value for name, setting in profile.items()}
    return [Param(s, float(by_name.get(s.name, s.default))) for s in specs]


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
