"""What the mock's sensors and estimator read, derived from its physics.

A quadrotor in steady flight tilts its thrust until it balances weight and
the fuselage drag of the power model (`½ d0 ρ s A V²`, the force whose power
is the parasite term of Zeng et al.'s P(V)), so the attitude follows the
airspeed — forward flight pitches nose-down, hovering in wind leans into it.
The accelerometer then reads that thrust per unit mass along body −z. The
barometer reads the ICAO standard atmosphere at the vehicle's altitude, the
magnetometer a fixed Earth field rotated into the body frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

from mock_vehicle.physics.power import RotorcraftParams

G_M_S2: Final = 9.80665
# ICAO standard atmosphere, troposphere.
SEA_LEVEL_PA: Final = 101325.0
SEA_LEVEL_K: Final = 288.15
LAPSE_K_PER_M: Final = 0.0065
_BARO_EXPONENT: Final = 5.25588
# Earth's field (gauss, north/east/down), roughly central Europe's: only its direction matters to clients.
EARTH_FIELD_NED_GAUSS: Final = (0.216, 0.006, 0.424)


def pressure_pa(alt_amsl_m: float) -> float:
    """Static pressure of the standard atmosphere at an altitude above sea level."""
    return SEA_LEVEL_PA * (1.0 - LAPSE_K_PER_M * alt_amsl_m / SEA_LEVEL_K) ** _BARO_EXPONENT


def temperature_c(alt_amsl_m: float) -> float:
    return SEA_LEVEL_K - LAPSE_K_PER_M * alt_amsl_m - 273.15


@dataclass(frozen=True)
class Attitude:
    """Euler angles (rad, PX4's FRD body, NED world): roll right-wing-down, pitch nose-up, yaw from north."""

    roll_rad: float
    pitch_rad: float
    yaw_rad: float

    def quaternion(self) -> tuple[float, float, float, float]:
        """(w, x, y, z), Hamilton convention, ZYX order (as MAVLink's ATTITUDE_QUATERNION)."""
        cr, sr = math.cos(self.roll_rad / 2), math.sin(self.roll_rad / 2)
        cp, sp = math.cos(self.pitch_rad / 2), math.sin(self.pitch_rad / 2)
        cy, sy = math.cos(self.yaw_rad / 2), math.sin(self.yaw_rad / 2)
        return (
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        )

    def to_body(self, north: float, east: float, down: float) -> tuple[float, float, float]:
        """A world NED vector in body FRD axes."""
        cr, sr = math.cos(self.roll_rad), math.sin(self.roll_rad)
        cp, sp = math.cos(self.pitch_rad), math.sin(self.pitch_rad)
        cy, sy = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        # yaw, then pitch, then roll (the transpose of body-to-world)
        x1, y1 = cy * north + sy * east, -sy * north + cy * east
        x2, z2 = cp * x1 - sp * down, sp * x1 + cp * down
        return x2, cr * y1 + sr * z2, -sr * y1 + cr * z2


def drag_n(airspeed_m_s: float, rotor: RotorcraftParams) -> float:
    """Fuselage drag of the power model at this airspeed."""
    return (
        0.5
        * rotor.fuselage_drag_ratio
        * rotor.air_density_kg_m3
        * rotor.rotor_solidity
        * rotor.rotor_disc_area_m2
        * airspeed_m_s**2
    )


def steady_attitude(
    air_north_m_s: float, air_east_m_s: float, heading_deg: float, rotor: RotorcraftParams
) -> Attitude:
    """The attitude that balances weight and drag for this air-relative velocity and heading."""
    yaw = math.radians(heading_deg)
    yaw = math.atan2(math.sin(yaw), math.cos(yaw))
    airspeed = math.hypot(air_north_m_s, air_east_m_s)
    if airspeed < 1e-6:
        return Attitude(0.0, 0.0, yaw)
    ratio = drag_n(airspeed, rotor) / rotor.weight_n / airspeed  # drag/weight per m/s of each component
    forward = air_north_m_s * math.cos(yaw) + air_east_m_s * math.sin(yaw)
    right = -air_north_m_s * math.sin(yaw) + air_east_m_s * math.cos(yaw)
    return Attitude(math.atan(ratio * right), -math.atan(ratio * forward), yaw)


def specific_force_z_m_s2(attitude: Attitude) -> float:
    """What the accelerometer reads along body z in steady flight: thrust per unit mass, upward."""
    return -G_M_S2 / max(math.cos(attitude.roll_rad) * math.cos(attitude.pitch_rad), 1e-3)
