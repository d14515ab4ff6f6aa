"""Rotary-wing propulsion power as a function of airspeed and vertical speed.

Forward flight follows Zeng, Xu & Zhang (2019), "Energy minimization for
wireless communication with rotary-wing UAV", IEEE TWC 18(4), eq. (12):

    P(V) = P0 (1 + 3 V²/U_tip²) + Pi (sqrt(1 + V⁴/(4 v0⁴)) − V²/(2 v0²))^½ + ½ d0 ρ s A V³

Vertical flight uses axial momentum theory for climb and Johnson's empirical
induced-velocity fit for descent (Leishman, "Principles of Helicopter
Aerodynamics", 2nd ed., §2.14, eq. 2.142), since momentum theory has no
solution in the vortex-ring range of slow descents. See docs/physics.md.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class RotorcraftParams:
    """Airframe and rotor parameters of the Zeng et al. (2019) model (their Table I)."""

    weight_n: float = 20.0
    air_density_kg_m3: float = 1.225
    rotor_radius_m: float = 0.4
    rotor_disc_area_m2: float = 0.503
    blade_angular_velocity_rad_s: float = 300.0
    rotor_solidity: float = 0.05
    fuselage_drag_ratio: float = 0.6
    induced_power_correction: float = 0.1
    profile_drag_coefficient: float = 0.012

    @cached_property
    def blade_profile_power_w(self) -> float:
        """P0 = δ/8 · ρ s A Ω³ R³ (≈ 79.9 W for the reference airframe)."""
        return (
            self.profile_drag_coefficient
            / 8.0
            * self.air_density_kg_m3
            * self.rotor_solidity
            * self.rotor_disc_area_m2
            * self.blade_angular_velocity_rad_s**3
            * self.rotor_radius_m**3
        )

    @cached_property
    def induced_power_w(self) -> float:
        """Pi = (1 + k) W^{3/2} / sqrt(2 ρ A) (≈ 88.6 W)."""
        return float(
            (1.0 + self.induced_power_correction)
            * self.weight_n**1.5
            / np.sqrt(2.0 * self.air_density_kg_m3 * self.rotor_disc_area_m2)
        )

    @cached_property
    def mean_induced_velocity_hover_m_s(self) -> float:
        """v0 = sqrt(W / (2 ρ A)) (≈ 4.03 m/s)."""
        return float(np.sqrt(self.weight_n / (2.0 * self.air_density_kg_m3 * self.rotor_disc_area_m2)))

    @cached_property
    def tip_speed_m_s(self) -> float:
        """U_tip = Ω R (120 m/s)."""
        return self.blade_angular_velocity_rad_s * self.rotor_radius_m

    @cached_property
    def hover_power_w(self) -> float:
        return float(forward_power_w(0.0, self))


REFERENCE_ROTORCRAFT = RotorcraftParams()


def forward_power_w(airspeed_m_s: ArrayLike, params: RotorcraftParams = REFERENCE_ROTORCRAFT) -> FloatArray:
    """Propulsion power in level flight at the given airspeed (vectorised)."""
    v = np.asarray(airspeed_m_s, dtype=np.float64)
    p0 = params.blade_profile_power_w
    pi = params.induced_power_w
    v0 = params.mean_induced_velocity_hover_m_s
    blade = p0 * (1.0 + 3.0 * v**2 / params.tip_speed_m_s**2)
    induced = pi * np.sqrt(np.sqrt(1.0 + v**4 / (4.0 * v0**4)) - v**2 / (2.0 * v0**2))
    parasite = (
        0.5
        * params.fuselage_drag_ratio
        * params.air_density_kg_m3
        * params.rotor_solidity
        * params.rotor_disc_area_m2
        * v**3
    )
    return np.asarray(blade + induced + parasite, dtype=np.float64)


def energy_per_metre_j_m(
    airspeed_m_s: ArrayLike, params: RotorcraftParams = REFERENCE_ROTORCRAFT
) -> FloatArray:
    """Energy per metre of air travelled, P(V)/V (still air). Infinite at V = 0."""
    v = np.asarray(airspeed_m_s, dtype=np.float64)
    with np.errstate(divide="ignore"):
        return np.asarray(forward_power_w(v, params) / v, dtype=np.float64)


# Johnson's fit of the induced velocity in descent, v_i/v_h as a quartic in
# x = v_z/v_h, valid for -2 <= x <= 0 (Leishman eq. 2.142).
_JOHNSON_DESCENT_COEFFS = (1.0, -1.125, -1.372, -1.718, -0.655)
MAX_DESCENT_RATIO = 2.0


def vertical_power_w(vertical_speed_m_s: float, params: RotorcraftParams = REFERENCE_ROTORCRAFT) -> float:
    """Power in axial (vertical) flight; positive speed is climb.

    Climb: P = P0 + W·v_z + (1+k)·W·v_i with v_i = −v_z/2 + sqrt((v_z/2)² + v0²).
    Descent (0 < −v_z ≤ 2 v0): the same form with v_i from Johnson's fit, floored at P0.
    Both reduce to the hover power at v_z = 0.
    """
    vz = float(vertical_speed_m_s)
    v0 = params.mean_induced_velocity_hover_m_s
    w = params.weight_n
    k = params.induced_power_correction
    p0 = params.blade_profile_power_w
    if vz >= 0.0:
        vi = -vz / 2.0 + np.sqrt((vz / 2.0) ** 2 + v0**2)
        return float(p0 + w * vz + (1.0 + k) * w * vi)
    x = vz / v0
    if x < -MAX_DESCENT_RATIO:
        raise ValueError(
            f"descent at {-vz:.2f} m/s exceeds the modelled range (≤ {MAX_DESCENT_RATIO * v0:.2f} m/s)"
        )
    vi = v0 * sum(c * x**i for i, c in enumerate(_JOHNSON_DESCENT_COEFFS))
    # Near 2·v0 the rotor windmills; motors recover nothing, the profile power stays.
    return float(max(p0, p0 + w * vz + (1.0 + k) * w * vi))


def golden_section_min(func: Callable[[float], float], lo: float, hi: float, tol: float = 1e-6) -> float:
    """Minimiser of a unimodal function on [lo, hi]."""
    g = (np.sqrt(5.0) - 1.0) / 2.0
    a, b = lo, hi
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = func(c), func(d)
    while b - a > tol:
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = func(c)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = func(d)
    return (a + b) / 2.0


def max_endurance_airspeed_m_s(params: RotorcraftParams = REFERENCE_ROTORCRAFT) -> float:
    """Airspeed minimising power (longest time aloft)."""
    return golden_section_min(lambda v: float(forward_power_w(v, params)), 0.0, 40.0)


def max_range_airspeed_m_s(params: RotorcraftParams = REFERENCE_ROTORCRAFT) -> float:
    """Airspeed minimising energy per metre in still air."""
    return golden_section_min(lambda v: float(energy_per_metre_j_m(v, params)), 1.0, 40.0)
