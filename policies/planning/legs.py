"""One leg's duration for scalars, and the airspeed and power a speed level plans with."""

from __future__ import annotations

import math

from mock_vehicle.physics.leg import MIN_GROUND_SPEED_M_S
from policies.estimates import SpecCosts
from policies.interface import Charge, MacroAction, Serve, SpeedLevel


def leg_time_s(
    c: SpecCosts, e0: float, n0: float, e1: float, n1: float, airspeed: float, we: float, wn: float
) -> float:
    """One leg's duration (s; inf if unflyable): `leg_durations_s` for scalars, without numpy's
    per-call cost (it runs once per busy vehicle per epoch)."""
    de, dn = e1 - e0, n1 - n0
    dist = math.hypot(de, dn)
    if dist <= 0.0:
        return 0.0
    ue, un = de / dist, dn / dist
    cross = ue * wn - un * we
    disc = airspeed * airspeed - cross * cross
    if disc <= 0.0:
        return math.inf
    vg = ue * we + un * wn + math.sqrt(disc)
    return dist / vg if vg > MIN_GROUND_SPEED_M_S else math.inf


def speed_of(action: MacroAction | None) -> SpeedLevel:
    """The speed a command flies its leg at (cruise when there is no leg to fly)."""
    return action.speed if isinstance(action, Serve | Charge) else SpeedLevel.CRUISE


def airspeed_power(c: SpecCosts, level: SpeedLevel) -> tuple[float, float]:
    """(airspeed in m/s, chemical power in W) a speed level is planned with."""
    if level is SpeedLevel.FAST:
        return c.max_airspeed_m_s, c.max_w
    return c.cruise_airspeed_m_s, c.cruise_w  # eco is close to cruise in time; cruise is the estimate
