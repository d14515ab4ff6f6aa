"""Closed-form estimates shared by the heuristics and the featurizer: the chemical
power of each flight regime of a vehicle type, and leg durations in the mean wind.

Both the greedy dispatcher and the learned policies' featurizer reason with
these, so a mask that says "unreachable" and the greedy rule agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mock_vehicle.physics.battery import battery_drain_rate_w
from mock_vehicle.physics.leg import ground_speed_m_s
from mock_vehicle.physics.power import forward_power_w, vertical_power_w
from mock_vehicle.scenarios.model import VehicleSpec
from policies.interface import FloatArray


@dataclass(frozen=True)
class SpecCosts:
    """Chemical power (W) drawn for each flight regime of one vehicle type."""

    cruise_airspeed_m_s: float
    max_airspeed_m_s: float
    climb_w: float
    land_w: float
    hover_w: float
    cruise_w: float
    max_w: float
    cruise_alt_m: float
    climb_rate_m_s: float
    descent_rate_m_s: float

    @staticmethod
    def of(spec: VehicleSpec) -> SpecCosts:
        rotor, bat = spec.rotorcraft, spec.battery

        def drain(p: float) -> float:
            return float(battery_drain_rate_w(p, bat))

        return SpecCosts(
            cruise_airspeed_m_s=spec.cruise_airspeed_m_s,
            max_airspeed_m_s=spec.max_airspeed_m_s,
            climb_w=drain(vertical_power_w(spec.climb_rate_m_s, rotor)),
            land_w=drain(vertical_power_w(-spec.descent_rate_m_s, rotor)),
            hover_w=drain(rotor.hover_power_w),
            cruise_w=drain(float(forward_power_w(spec.cruise_airspeed_m_s, rotor))),
            max_w=drain(float(forward_power_w(spec.max_airspeed_m_s, rotor))),
            cruise_alt_m=spec.cruise_alt_m,
            climb_rate_m_s=spec.climb_rate_m_s,
            descent_rate_m_s=spec.descent_rate_m_s,
        )

    @property
    def landing_j(self) -> float:
        return self.land_w * self.cruise_alt_m / self.descent_rate_m_s

    @property
    def landing_s(self) -> float:
        return self.cruise_alt_m / self.descent_rate_m_s

    @property
    def takeoff_j(self) -> float:
        return self.climb_w * self.cruise_alt_m / self.climb_rate_m_s

    def service_costs(
        self, service_s: FloatArray, landed: NDArray[np.bool_]
    ) -> tuple[FloatArray, FloatArray]:
        """(seconds from arriving over a task to the end of its service, chemical energy in J
        from arriving over it to being back at cruise altitude) for each task: hovering through
        the service, or landing, serving with the motors idle and taking off again."""
        time_s = service_s + np.where(landed, self.landing_s, 0.0)
        energy_j = np.where(landed, self.landing_j + self.takeoff_j, service_s * self.hover_w)
        return time_s, energy_j


_CACHE: dict[int, tuple[VehicleSpec, SpecCosts]] = {}


def spec_costs(spec: VehicleSpec) -> SpecCosts:
    """`SpecCosts.of(spec)`, memoised per spec object (specs are frozen)."""
    hit = _CACHE.get(id(spec))
    if hit is not None and hit[0] is spec:
        return hit[1]
    costs = SpecCosts.of(spec)
    _CACHE[id(spec)] = (spec, costs)
    return costs


def leg_durations_s(
    from_e: FloatArray,
    from_n: FloatArray,
    to_e: FloatArray,
    to_n: FloatArray,
    airspeed: float | FloatArray,
    we: float,
    wn: float,
) -> tuple[FloatArray, FloatArray]:
    """(durations in s, distances in m) of legs between broadcastable points; inf where unflyable."""
    de = to_e - from_e
    dn = to_n - from_n
    dist = np.hypot(de, dn)
    safe = np.where(dist > 0.0, dist, 1.0)
    vg, ok = ground_speed_m_s(de / safe, dn / safe, airspeed, we, wn)
    dur = np.where(dist > 0.0, dist / np.where(ok, vg, 1.0), 0.0)
    return np.where(ok | (dist == 0.0), dur, np.inf), dist


def exit_energy_j(
    from_e: FloatArray,
    from_n: FloatArray,
    st_e: FloatArray,
    st_n: FloatArray,
    c: SpecCosts,
    we: float,
    wn: float,
) -> FloatArray:
    """Chemical energy (J) from each point (1-D arrays) to the quickest station at cruise,
    landing included: the way home every plan keeps in hand (greedy, the solver baselines)."""
    home_s, _ = leg_durations_s(
        from_e[:, None], from_n[:, None], st_e[None, :], st_n[None, :], c.cruise_airspeed_m_s, we, wn
    )
    exit_j: FloatArray = home_s.min(axis=1) * c.cruise_w + c.landing_j
    return exit_j
