"""A straight leg flown at a chosen airspeed along a fixed ground track.

The drone crabs into the wind to hold its track: its air velocity is
v_a = V_g·d − w (d the unit track, w the wind), so with the along-track wind
w_∥ = d·w and the crosswind w_⊥,

    V_g = w_∥ + sqrt(V_a² − w_⊥²).

The rotors pay P(V_a) for the whole leg; the ground speed sets its duration.
A leg is infeasible when |w_⊥| ≥ V_a (the drone cannot hold the track) or
V_g ≤ 0 (a headwind at least as fast as the airspeed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mock_vehicle.physics.power import (
    REFERENCE_ROTORCRAFT,
    RotorcraftParams,
    forward_power_w,
    golden_section_min,
)
from mock_vehicle.physics.wind import WindParams, ou_mean_variance, sample_mean_gust

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

J_PER_WH = 3600.0
# Below this ground speed a leg is treated as infeasible: it would take hours.
MIN_GROUND_SPEED_M_S = 0.1


@dataclass(frozen=True)
class LegResult:
    """Duration and energy of one leg; `feasible` is False with a `reason` otherwise."""

    feasible: bool
    distance_m: float
    airspeed_m_s: float
    ground_speed_m_s: float
    duration_s: float
    power_w: float
    energy_j: float
    reason: str | None = None

    @property
    def energy_wh(self) -> float:
        return self.energy_j / J_PER_WH


def ground_speed_m_s(
    track_east: ArrayLike,
    track_north: ArrayLike,
    airspeed_m_s: ArrayLike,
    wind_east_m_s: ArrayLike,
    wind_north_m_s: ArrayLike,
) -> tuple[FloatArray, BoolArray]:
    """Ground speed along unit track(s) (vectorised) and whether each is flyable.

    Infeasible entries get a ground speed of 0.0 (never NaN); check the mask.
    """
    de = np.asarray(track_east, dtype=np.float64)
    dn = np.asarray(track_north, dtype=np.float64)
    va = np.asarray(airspeed_m_s, dtype=np.float64)
    we = np.asarray(wind_east_m_s, dtype=np.float64)
    wn = np.asarray(wind_north_m_s, dtype=np.float64)
    along = de * we + dn * wn
    cross = de * wn - dn * we
    disc = va**2 - cross**2
    root = np.sqrt(np.maximum(disc, 0.0))
    vg = along + root
    feasible = (disc > 0.0) & (vg > MIN_GROUND_SPEED_M_S)
    return np.where(feasible, vg, 0.0), feasible


def fly_leg(
    start_m: ArrayLike,
    end_m: ArrayLike,
    airspeed_m_s: float,
    wind_m_s: ArrayLike,
    params: RotorcraftParams = REFERENCE_ROTORCRAFT,
) -> LegResult:
    """Closed-form leg from start to end (ENU metres, first two components) in a constant wind."""
    start = np.asarray(start_m, dtype=np.float64)[:2]
    end = np.asarray(end_m, dtype=np.float64)[:2]
    wind = np.asarray(wind_m_s, dtype=np.float64)
    delta = end - start
    distance = float(np.hypot(delta[0], delta[1]))
    power = float(forward_power_w(airspeed_m_s, params))
    if distance == 0.0:
        return LegResult(True, 0.0, airspeed_m_s, 0.0, 0.0, power, 0.0)
    if airspeed_m_s <= 0.0:
        return LegResult(False, distance, airspeed_m_s, 0.0, 0.0, power, 0.0, "airspeed must be positive")
    d = delta / distance
    vg_arr, ok_arr = ground_speed_m_s(d[0], d[1], airspeed_m_s, wind[0], wind[1])
    if not bool(ok_arr):
        along = float(d @ wind)
        cross = float(d[0] * wind[1] - d[1] * wind[0])
        if abs(cross) >= airspeed_m_s:
            reason = f"crosswind {abs(cross):.1f} m/s ≥ airspeed {airspeed_m_s:.1f} m/s"
        else:
            reason = f"headwind {-along:.1f} m/s leaves no ground speed at airspeed {airspeed_m_s:.1f} m/s"
        return LegResult(False, distance, airspeed_m_s, 0.0, 0.0, power, 0.0, reason)
    vg = float(vg_arr)
    duration = distance / vg
    return LegResult(True, distance, airspeed_m_s, vg, duration, power, power * duration)


def eco_airspeed_m_s(
    track_unit: ArrayLike,
    wind_m_s: ArrayLike,
    max_airspeed_m_s: float,
    params: RotorcraftParams = REFERENCE_ROTORCRAFT,
) -> float:
    """Airspeed minimising energy per metre of *ground* for this track and wind.

    In still air this is the max-range speed (≈ 18.3 m/s for the reference
    airframe); a headwind raises it, a tailwind lowers it. Returns
    `max_airspeed_m_s` when no lower speed can hold the track.
    """
    d = np.asarray(track_unit, dtype=np.float64)
    w = np.asarray(wind_m_s, dtype=np.float64)
    cross = abs(float(d[0] * w[1] - d[1] * w[0]))
    along = float(d @ w)
    # The lowest airspeed with a positive ground speed, plus a small margin.
    min_va = max(cross, np.hypot(cross, along) if along < 0 else cross) + 0.5
    if min_va >= max_airspeed_m_s:
        return max_airspeed_m_s

    def cost(va: float) -> float:
        vg = along + np.sqrt(max(va**2 - cross**2, 0.0))
        return float(forward_power_w(va, params)) / max(float(vg), 1e-9)

    return float(golden_section_min(cost, min_va, max_airspeed_m_s, tol=1e-3))


def track_ground_speed_m_s(
    track_east: float,
    track_north: float,
    airspeed_m_s: float,
    wind_east_m_s: float,
    wind_north_m_s: float,
) -> float:
    """Scalar `ground_speed_m_s` for the simulators' hot loops: 0.0 when the track cannot be held."""
    along = track_east * wind_east_m_s + track_north * wind_north_m_s
    cross = track_east * wind_north_m_s - track_north * wind_east_m_s
    disc = airspeed_m_s * airspeed_m_s - cross * cross
    if disc <= 0.0:
        return 0.0
    vg = along + math.sqrt(disc)
    return vg if vg > MIN_GROUND_SPEED_M_S else 0.0


def sample_leg_duration_s(
    distance_m: float,
    track_east: float,
    track_north: float,
    airspeed_m_s: float,
    wind: WindParams,
    rng: np.random.Generator,
) -> float:
    """One draw of a leg's duration in gusty wind, as the event-driven simulator flies it.

    The gust averaged over the leg, ḡ, is drawn from its exact law for the
    leg's mean-wind duration (`wind.sample_mean_gust`). The leg is flown at the
    ground speed of the wind plus ḡ, with one second-order correction: the
    crosswind's fluctuation about ḡ (variance σ² − Var ḡ) costs ground speed
    on average, since V_g = w_∥ + sqrt(V_a² − w_⊥²) is concave in w_⊥. If the
    draw would stop the drone, the mean wind's ground speed is used. Returns
    inf for a leg the mean wind makes unflyable.
    """
    we, wn = wind.mean_east_m_s, wind.mean_north_m_s
    vg_mean = track_ground_speed_m_s(track_east, track_north, airspeed_m_s, we, wn)
    if vg_mean <= 0.0:
        return math.inf
    duration_mean = distance_m / vg_mean
    gust = sample_mean_gust(duration_mean, wind, rng)
    residual_var = max(0.0, wind.gust_std_m_s**2 - ou_mean_variance(duration_mean, wind))
    ge, gn = we + gust[0], wn + gust[1]
    along = track_east * ge + track_north * gn
    cross = track_east * gn - track_north * ge
    disc = airspeed_m_s * airspeed_m_s - cross * cross - residual_var
    vg = along + math.sqrt(disc) if disc > 0.0 else 0.0
    return distance_m / (vg if vg > MIN_GROUND_SPEED_M_S else vg_mean)
