"""The reserve, margins and charge thresholds every planner shares.

`GreedyConfig` holds greedy's values; the solver baselines and the distilled allocator
plan with them by default (`RoutingConfig`), so a route that fits its budget leaves a
vehicle the same way home greedy would insist on, and a vehicle without a task follows
one charging rule (`policies.planning.idle`) whichever policy sent it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeVar

from mock_vehicle.physics.leg import J_PER_WH
from policies.interface import FloatArray, SpeedLevel

# PX4's BAT_LOW_THR default (the mock's too): on the ground below it a vehicle refuses to
# arm. A vehicle that lands for a task's service below it cannot take off again, and is
# stranded away from every station, however much charge its way home needed.
ARM_FLOOR_SOC = 0.15

Capacity = TypeVar("Capacity", float, FloatArray)  # one battery, or one per vehicle


@dataclass(frozen=True)
class GreedyConfig:
    reserve_soc: float = 0.08
    energy_margin: float = 1.2
    time_margin: float = 1.08
    # Just past the CC–CV knee (0.8): the slow tail above it would hold a pad
    # far longer than the charge it adds is worth when pads are scarce.
    charge_target_soc: float = 0.85
    top_up_below_soc: float = 0.75
    # A landed service must leave at least this charge on the ground (`ARM_FLOOR_SOC`).
    arm_floor_soc: float = ARM_FLOOR_SOC


_GREEDY = GreedyConfig()


@dataclass(frozen=True)
class RoutingConfig:
    """Margins, reserve and the planned airspeed (greedy's values by default)."""

    reserve_soc: float = _GREEDY.reserve_soc
    energy_margin: float = _GREEDY.energy_margin
    time_margin: float = _GREEDY.time_margin
    charge_target_soc: float = _GREEDY.charge_target_soc
    arm_floor_soc: float = _GREEDY.arm_floor_soc
    speed: SpeedLevel = SpeedLevel.CRUISE

    def __post_init__(self) -> None:
        if self.speed is SpeedLevel.ECO:
            raise ValueError("RoutingConfig.speed: plan legs at cruise or fast (eco depends on the track)")
        if not 0.0 <= self.reserve_soc < 1.0:
            raise ValueError(f"RoutingConfig.reserve_soc must be in [0, 1), got {self.reserve_soc}")
        if self.energy_margin < 1.0 or self.time_margin < 1.0:
            raise ValueError("RoutingConfig margins must be ≥ 1")
        if not self.reserve_soc < self.charge_target_soc <= 1.0:
            raise ValueError("RoutingConfig.charge_target_soc must be in (reserve_soc, 1]")
        if not 0.0 <= self.arm_floor_soc < 1.0:
            raise ValueError(f"RoutingConfig.arm_floor_soc must be in [0, 1), got {self.arm_floor_soc}")

    def greedy_config(self) -> GreedyConfig:
        """Greedy's rule with these margins: the charging and idle fallback every solver uses."""
        return GreedyConfig(
            reserve_soc=self.reserve_soc,
            energy_margin=self.energy_margin,
            time_margin=self.time_margin,
            charge_target_soc=self.charge_target_soc,
            arm_floor_soc=self.arm_floor_soc,
        )


def landed_floor_j(cfg: GreedyConfig | RoutingConfig, landing_j: float, capacity_wh: Capacity) -> Capacity:
    """The least energy (J, above the reserve) a plan must keep for what follows a landed
    service, for a battery of `capacity_wh` (a number or one per vehicle): the landing, with
    the margin, and the charge from the reserve up to the arming floor, so the vehicle is
    still above the floor on the ground. 0 when the floor is not above the reserve. Every
    planner's energy test of a landed task takes the larger of this and the way home it
    already needs."""
    gap = max(0.0, cfg.arm_floor_soc - cfg.reserve_soc)
    if gap == 0.0:
        return 0.0 * capacity_wh
    return landing_j * cfg.energy_margin + gap * capacity_wh * J_PER_WH
