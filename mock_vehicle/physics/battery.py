"""Battery: usable capacity × state of health, a power-dependent discharge
efficiency, and an open-circuit-voltage curve for telemetry.

The pack is an ideal source V_oc behind an internal resistance R. Delivering a
load P takes the current I = (V − sqrt(V² − 4RP)) / 2R, so the chemical energy
drawn is V·I ≥ P: efficiency P/(V·I) falls as the load grows. The efficiency
is evaluated at the nominal voltage so that the state of charge falls linearly
during a constant-power phase, which keeps the event-driven simulator's legs
in closed form; the terminal voltage reported in telemetry uses the OCV curve.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mock_vehicle.physics.leg import J_PER_WH

FloatArray = NDArray[np.float64]

# Open-circuit voltage of one LiPo cell against state of charge: typical values
# from resting-voltage discharge tables for LiCoO2/graphite hobby cells.
LIPO_OCV_SOC = (0.0, 0.05, 0.10, 0.20, 0.30, 0.40, 0.50, 0.60, 0.70, 0.80, 0.90, 1.0)
LIPO_OCV_CELL_V = (3.27, 3.61, 3.69, 3.73, 3.77, 3.79, 3.82, 3.87, 3.92, 3.97, 4.06, 4.20)
LIPO_NOMINAL_CELL_V = 3.7


@dataclass(frozen=True)
class BatteryParams:
    capacity_wh: float = 80.0
    cells_in_series: int = 4
    internal_resistance_ohm: float = 0.05

    @property
    def nominal_voltage_v(self) -> float:
        return LIPO_NOMINAL_CELL_V * self.cells_in_series

    @property
    def max_power_w(self) -> float:
        """The largest load the pack can deliver at nominal voltage (V²/4R)."""
        v = self.nominal_voltage_v
        return v * v / (4.0 * self.internal_resistance_ohm)


def usable_capacity_wh(params: BatteryParams, state_of_health: float) -> float:
    """Capacity of an aged pack: nominal capacity × state of health (0–1]."""
    if not 0.0 < state_of_health <= 1.0:
        raise ValueError(f"state_of_health must be in (0, 1], got {state_of_health}")
    return params.capacity_wh * state_of_health


def open_circuit_voltage_v(soc: ArrayLike, params: BatteryParams) -> FloatArray:
    s = np.clip(np.asarray(soc, dtype=np.float64), 0.0, 1.0)
    return np.asarray(np.interp(s, LIPO_OCV_SOC, LIPO_OCV_CELL_V) * params.cells_in_series)


def discharge_current_a(power_w: ArrayLike, voltage_v: ArrayLike, params: BatteryParams) -> FloatArray:
    """Current that delivers `power_w` to the load from a source `voltage_v` behind R."""
    p = np.asarray(power_w, dtype=np.float64)
    v = np.asarray(voltage_v, dtype=np.float64)
    r = params.internal_resistance_ohm
    disc = v * v - 4.0 * r * p
    if np.any(disc < 0.0):
        raise ValueError(f"load {np.max(p):.0f} W exceeds what the pack can deliver")
    return np.asarray((v - np.sqrt(disc)) / (2.0 * r))


def discharge_efficiency(power_w: ArrayLike, params: BatteryParams) -> FloatArray:
    """Fraction of the chemical energy drawn that reaches the load (1 at zero load)."""
    p = np.asarray(power_w, dtype=np.float64)
    v = params.nominal_voltage_v
    current = discharge_current_a(p, v, params)
    with np.errstate(invalid="ignore", divide="ignore"):
        eff = np.where(p > 0.0, p / (v * np.maximum(current, 1e-12)), 1.0)
    return np.asarray(eff)


def battery_drain_rate_w(power_w: ArrayLike, params: BatteryParams) -> FloatArray:
    """Chemical power drawn from the pack to deliver `power_w` to the motors."""
    p = np.asarray(power_w, dtype=np.float64)
    return np.asarray(p / discharge_efficiency(p, params))


def soc_after(
    soc: float, power_w: float, duration_s: float, params: BatteryParams, state_of_health: float
) -> float:
    """State of charge after a constant-power phase (may go negative: depleted)."""
    drawn_wh = float(battery_drain_rate_w(power_w, params)) * duration_s / J_PER_WH
    return soc - drawn_wh / usable_capacity_wh(params, state_of_health)


def time_to_soc_s(
    soc: float, soc_target: float, power_w: float, params: BatteryParams, state_of_health: float
) -> float:
    """Time at constant power until the state of charge falls to `soc_target` (inf at zero load)."""
    rate_w = float(battery_drain_rate_w(power_w, params))
    if rate_w <= 0.0:
        return float("inf")
    return max(0.0, (soc - soc_target) * usable_capacity_wh(params, state_of_health) * J_PER_WH / rate_w)


def terminal_voltage_v(soc: float, power_w: float, params: BatteryParams) -> float:
    """Voltage at the pack terminals under load: V_oc(soc) − R·I."""
    v_oc = float(open_circuit_voltage_v(soc, params))
    current = float(discharge_current_a(power_w, v_oc, params))
    return v_oc - params.internal_resistance_ohm * current
