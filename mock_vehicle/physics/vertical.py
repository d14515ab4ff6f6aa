"""Take-off, landing and altitude changes: constant vertical speed, axial power."""

from __future__ import annotations

from mock_vehicle.physics.leg import LegResult
from mock_vehicle.physics.power import REFERENCE_ROTORCRAFT, RotorcraftParams, vertical_power_w

# PX4 defaults: MPC_TKO_SPEED 1.5 m/s. PX4 descends at MPC_Z_V_AUTO_DN (1.5 m/s)
# and slows to MPC_LAND_SPEED (0.7 m/s) near the ground; 1.0 m/s is the average
# we use over a 30 m descent.
DEFAULT_CLIMB_RATE_M_S = 1.5
DEFAULT_DESCENT_RATE_M_S = 1.0


def vertical_leg(
    alt_from_m: float,
    alt_to_m: float,
    climb_rate_m_s: float = DEFAULT_CLIMB_RATE_M_S,
    descent_rate_m_s: float = DEFAULT_DESCENT_RATE_M_S,
    params: RotorcraftParams = REFERENCE_ROTORCRAFT,
) -> LegResult:
    """Climb or descend between two altitudes; `distance_m` is the height change."""
    dz = alt_to_m - alt_from_m
    if dz == 0.0:
        return LegResult(True, 0.0, 0.0, 0.0, 0.0, params.hover_power_w, 0.0)
    rate = climb_rate_m_s if dz > 0 else descent_rate_m_s
    if rate <= 0.0:
        raise ValueError("vertical rates must be positive")
    vz = rate if dz > 0 else -rate
    power = vertical_power_w(vz, params)
    duration = abs(dz) / rate
    return LegResult(True, abs(dz), 0.0, rate, duration, power, power * duration)


def takeoff(
    alt_m: float,
    climb_rate_m_s: float = DEFAULT_CLIMB_RATE_M_S,
    params: RotorcraftParams = REFERENCE_ROTORCRAFT,
) -> LegResult:
    return vertical_leg(0.0, alt_m, climb_rate_m_s=climb_rate_m_s, params=params)


def landing(
    alt_m: float,
    descent_rate_m_s: float = DEFAULT_DESCENT_RATE_M_S,
    params: RotorcraftParams = REFERENCE_ROTORCRAFT,
) -> LegResult:
    return vertical_leg(alt_m, 0.0, descent_rate_m_s=descent_rate_m_s, params=params)
