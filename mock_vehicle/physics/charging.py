"""Charging stations: pads that charge a landed drone (CC–CV) or swap its pack.

Charging is constant-power up to a knee state of charge, then the power tapers
linearly to zero at full charge, the usual CC–CV shape reduced to one
parameter. Above the knee dsoc/dt = (P/E)(1 − soc)/(1 − knee), so the state
of charge approaches 1 exponentially and every time has a closed form.
A swap station replaces the pack in a fixed time and returns a full one.
Pads serve first come, first served; the queue itself lives in the simulators.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mock_vehicle.physics.leg import J_PER_WH

DEFAULT_CV_KNEE_SOC = 0.8


@dataclass(frozen=True)
class ChargerParams:
    charge_power_w: float = 400.0
    swap_time_s: float | None = None
    cv_knee_soc: float = DEFAULT_CV_KNEE_SOC


def charge_time_s(soc_from: float, soc_to: float, capacity_wh: float, charger: ChargerParams) -> float:
    """Time on the pad to go from `soc_from` to `soc_to` (≤ 1; 1 itself only by swapping)."""
    if soc_to <= soc_from:
        return 0.0
    if charger.swap_time_s is not None:
        return charger.swap_time_s
    if soc_to >= 1.0:
        raise ValueError("a CC–CV charge never reaches soc 1.0 exactly; ask for ≤ 0.99")
    energy_j = capacity_wh * J_PER_WH
    knee = charger.cv_knee_soc
    rate = charger.charge_power_w / energy_j  # soc per second in the CC phase
    t = 0.0
    if soc_from < knee:
        top = min(soc_to, knee)
        t += (top - soc_from) / rate
        soc_from = top
    if soc_to > soc_from:
        t += (1.0 - knee) / rate * math.log((1.0 - soc_from) / (1.0 - soc_to))
    return t


def soc_after_charge(soc_from: float, duration_s: float, capacity_wh: float, charger: ChargerParams) -> float:
    """State of charge after `duration_s` on the pad (the inverse of `charge_time_s`)."""
    if duration_s <= 0.0:
        return soc_from
    if charger.swap_time_s is not None:
        return 1.0 if duration_s >= charger.swap_time_s else soc_from
    energy_j = capacity_wh * J_PER_WH
    knee = charger.cv_knee_soc
    rate = charger.charge_power_w / energy_j
    soc = soc_from
    t = duration_s
    if soc < knee:
        t_cc = (knee - soc) / rate
        if t <= t_cc:
            return soc + rate * t
        soc, t = knee, t - t_cc
    return 1.0 - (1.0 - soc) * math.exp(-t * rate / (1.0 - knee))
