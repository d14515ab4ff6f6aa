"""Pure physics of the emulated world: power, wind, legs, battery, charging.

Every function here is pure over numpy values in SI units; randomness comes in
through an explicit `numpy.random.Generator`. docs/physics.md states each
formula and its source.
"""

from mock_vehicle.physics.battery import (
    BatteryParams,
    battery_drain_rate_w,
    discharge_efficiency,
    open_circuit_voltage_v,
    soc_after,
    terminal_voltage_v,
    time_to_soc_s,
    usable_capacity_wh,
)
from mock_vehicle.physics.charging import ChargerParams, charge_time_s, soc_after_charge
from mock_vehicle.physics.leg import (
    J_PER_WH,
    LegResult,
    eco_airspeed_m_s,
    fly_leg,
    ground_speed_m_s,
)
from mock_vehicle.physics.power import (
    REFERENCE_ROTORCRAFT,
    RotorcraftParams,
    energy_per_metre_j_m,
    forward_power_w,
    max_endurance_airspeed_m_s,
    max_range_airspeed_m_s,
    vertical_power_w,
)
from mock_vehicle.physics.vertical import landing, takeoff, vertical_leg
from mock_vehicle.physics.wind import (
    WindParams,
    ou_mean_variance,
    ou_stationary_sample,
    ou_step,
    sample_mean_gust,
)

__all__ = [
    "J_PER_WH",
    "REFERENCE_ROTORCRAFT",
    "BatteryParams",
    "ChargerParams",
    "LegResult",
    "RotorcraftParams",
    "WindParams",
    "battery_drain_rate_w",
    "charge_time_s",
    "discharge_efficiency",
    "eco_airspeed_m_s",
    "energy_per_metre_j_m",
    "fly_leg",
    "forward_power_w",
    "ground_speed_m_s",
    "landing",
    "max_endurance_airspeed_m_s",
    "max_range_airspeed_m_s",
    "open_circuit_voltage_v",
    "ou_mean_variance",
    "ou_stationary_sample",
    "ou_step",
    "sample_mean_gust",
    "soc_after",
    "soc_after_charge",
    "takeoff",
    "terminal_voltage_v",
    "time_to_soc_s",
    "usable_capacity_wh",
    "vertical_leg",
    "vertical_power_w",
]
