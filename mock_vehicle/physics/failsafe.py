"""PX4's low-battery failsafe as plain numbers, for whoever models a PX4 vehicle.

PX4 watches the pack's state of charge against three thresholds: below
`BAT_LOW_THR` it warns (and, on the ground, refuses to arm), below
`BAT_CRIT_THR` and `BAT_EMERGEN_THR` it acts as `COM_LOW_BAT_ACT` says: 2 lands
where it is, 3 returns to launch at the critical level and lands where it is
at the emergency level; 0 only warns. A return climbs to `RTL_RETURN_ALT`
(or keeps a higher altitude), flies to home and lands there.

The numbers are the mock vehicle's airframe defaults (mock_vehicle/px4/params.py,
a test holds them equal) kept here, outside the PX4 layer, so that the fast
simulator reads the same thresholds without importing the MAVLink side.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum, IntEnum
from typing import Protocol


class LowBatteryAction(IntEnum):
    """COM_LOW_BAT_ACT's values that the mock acts on (any other value only warns)."""

    WARNING = 0
    LAND = 2
    RETURN_THEN_LAND = 3


class FailsafeResponse(Enum):
    """What the failsafe makes a flying vehicle do."""

    RETURN = "return"  # RTL: home at the return altitude, then land
    LAND = "land"  # land where it is


class FailsafeConfigError(ValueError):
    """Thresholds out of order or outside [0, 1], or a return altitude that is not positive."""


class ParamReader(Protocol):
    """Anything that gives a parameter's value by name (the mock's `ParamTable`, a dict)."""

    def __getitem__(self, name: str, /) -> float: ...


@dataclass(frozen=True, slots=True)
class BatteryFailsafe:
    """PX4's battery thresholds (state of charge, 0–1) and its low-battery action.

    - `low_soc` (BAT_LOW_THR): a warning in the air; on the ground below it the
      vehicle refuses to arm, so it cannot take off.
    - `critical_soc` (BAT_CRIT_THR): RETURN_THEN_LAND returns home, LAND lands.
    - `emergency_soc` (BAT_EMERGEN_THR): RETURN_THEN_LAND lands where it is.
    - `action` (COM_LOW_BAT_ACT), `return_alt_m` (RTL_RETURN_ALT, above home).
    """

    low_soc: float
    critical_soc: float
    emergency_soc: float
    action: LowBatteryAction
    return_alt_m: float = 30.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.emergency_soc <= self.critical_soc <= self.low_soc <= 1.0:
            raise FailsafeConfigError(
                "thresholds must satisfy 0 <= emergency <= critical <= low <= 1, got "
                f"{self.emergency_soc}, {self.critical_soc}, {self.low_soc}"
            )
        if not (math.isfinite(self.return_alt_m) and self.return_alt_m > 0.0):
            raise FailsafeConfigError(f"return_alt_m must be positive, got {self.return_alt_m}")

    @classmethod
    def px4_default(cls) -> BatteryFailsafe:
        """PX4's default thresholds with the mock airframe's action (3) and return altitude (30 m)."""
        return cls(0.15, 0.07, 0.05, LowBatteryAction.RETURN_THEN_LAND, 30.0)

    @classmethod
    def from_params(cls, params: ParamReader) -> BatteryFailsafe:
        """From a PX4 parameter table; an action other than 2 or 3 only warns, as in the mock."""
        raw_action = round(params["COM_LOW_BAT_ACT"])
        action = (
            LowBatteryAction(raw_action)
            if raw_action in (LowBatteryAction.LAND, LowBatteryAction.RETURN_THEN_LAND)
            else LowBatteryAction.WARNING
        )
        return cls(
            low_soc=float(params["BAT_LOW_THR"]),
            critical_soc=float(params["BAT_CRIT_THR"]),
            emergency_soc=float(params["BAT_EMERGEN_THR"]),
            action=action,
            return_alt_m=float(params["RTL_RETURN_ALT"]),
        )

    def can_arm(self, soc: float) -> bool:
        """Whether a vehicle on the ground with this charge may arm (take off)."""
        return soc >= self.low_soc

    def next_response(self, done: FailsafeResponse | None) -> tuple[float, FailsafeResponse] | None:
        """The next action in this flight: (the charge at which it fires, what it does), given
        what the failsafe has already done since take-off (`done`); None when nothing is left."""
        if self.action is LowBatteryAction.RETURN_THEN_LAND:
            if done is None:
                return self.critical_soc, FailsafeResponse.RETURN
            if done is FailsafeResponse.RETURN:
                return self.emergency_soc, FailsafeResponse.LAND
            return None
        if self.action is LowBatteryAction.LAND and done is None:
            return self.critical_soc, FailsafeResponse.LAND
        return None
