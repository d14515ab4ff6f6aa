"""Legs flown at a fixed airspeed along a fixed ground track in wind.

The last tests hold the closed-form leg (what the event-driven simulator uses) to a
numerical integration of the same physics at a 0.1 s tick (what the mock vehicle does).
"""

from __future__ import annotations

from dataclasses import astuple

import numpy as np
import pytest

from mock_vehicle.physics.leg import (
    LegResult,
    eco_airspeed_m_s,
    fly_leg,
    ground_speed_m_s,
)
from mock_vehicle.physics.power import forward_power_w, max_range_airspeed_m_s
from mock_vehicle.physics.wind import (
    WindParams,
    ou_mean_variance,
    ou_stationary_sample,
    ou_step,
    sample_mean_gust,
)

AIRSPEED = 15.0
MAX_AIRSPEED = 23.0
EAST = np.array([0.0, 0.0])
EAST_END = np.array([1000.0, 0.0])


def _assert_no_nan(leg: LegResult) -> None:
    for value in astuple(leg):
        if isinstance(value, float):
            assert np.isfinite(value), leg


def _energy_per_ground_metre(wind: tuple[float, float]) -> float:
    leg = fly_leg(EAST, EAST_END, AIRSPEED, wind)
    assert leg.feasible
    return leg.energy_j / leg.distance_m


# --- closed-form kinematics --------------------------------------------------------------------


def test_still_air_leg() -> None:
    leg = fly_leg([0.0, 0.0, 30.0], [300.0, 400.0, 30.0], AIRSPEED, [0.0, 0.0])
    assert leg.feasible
    assert leg.reason is None
    assert leg.distance_m == pytest.approx(500.0)
    assert leg.ground_speed_m_s == pytest.approx(AIRSPEED)
    assert leg.duration_s == pytest.approx(500.0 / AIRSPEED)
    assert leg.power_w == pytest.approx(float(forward_power_w(AIRSPEED)))
    assert leg.energy_j == pytest.approx(leg.power_w * leg.duration_s)
    assert leg.energy_wh == pytest.approx(leg.energy_j / 3600.0)


def test_crab_angle_kinematics() -> None:
    # Track north-east, wind from the north-west quarter: V_g = w∥ + sqrt(V_a² − w⊥²).
    wind = np.array([4.0, -1.0])
    d = np.array([1.0, 1.0]) / np.sqrt(2.0)
    along = float(d @ wind)
    cross = float(d[0] * wind[1] - d[1] * wind[0])
    leg = fly_leg([0.0, 0.0], [700.0, 700.0], AIRSPEED, wind)
    vg = along + np.sqrt(AIRSPEED**2 - cross**2)
    assert leg.ground_speed_m_s == pytest.approx(vg)
    # The air velocity (ground velocity minus wind) has exactly the commanded airspeed.
    assert np.hypot(*(vg * d - wind)) == pytest.approx(AIRSPEED)


def test_energy_per_ground_metre_grows_with_headwind() -> None:
    headwinds = np.linspace(0.0, 12.0, 25)
    epm = [_energy_per_ground_metre((-h, 0.0)) for h in headwinds]
    assert np.all(np.diff(epm) > 0.0)


def test_energy_per_ground_metre_falls_with_tailwind() -> None:
    tailwinds = np.linspace(0.0, 12.0, 25)
    epm = [_energy_per_ground_metre((t, 0.0)) for t in tailwinds]
    assert np.all(np.diff(epm) < 0.0)


def test_crosswind_alone_costs_energy() -> None:
    crosswinds = np.linspace(0.0, 12.0, 13)
    epm = [_energy_per_ground_metre((0.0, c)) for c in crosswinds]
    assert np.all(np.diff(epm) > 0.0)
    # Symmetric in the side it blows from.
    assert _energy_per_ground_metre((0.0, 7.0)) == pytest.approx(_energy_per_ground_metre((0.0, -7.0)))


@pytest.mark.parametrize("crosswind", [AIRSPEED, AIRSPEED + 0.01, 2.0 * AIRSPEED, -AIRSPEED - 3.0])
def test_crosswind_at_least_airspeed_is_infeasible(crosswind: float) -> None:
    leg = fly_leg(EAST, EAST_END, AIRSPEED, [0.0, crosswind])
    assert not leg.feasible
    assert leg.reason is not None
    assert "crosswind" in leg.reason
    assert leg.duration_s == 0.0
    assert leg.energy_j == 0.0
    _assert_no_nan(leg)


@pytest.mark.parametrize("excess", [0.0, 0.01, 0.5, 10.0])
def test_crosswind_at_least_airspeed_is_infeasible_even_with_a_tailwind(excess: float) -> None:
    # The tailwind alone would carry the drone along, but it cannot hold the track.
    leg = fly_leg(EAST, EAST_END, AIRSPEED, [6.0, AIRSPEED + excess])
    assert not leg.feasible
    assert leg.reason is not None
    assert "crosswind" in leg.reason
    vg, ok = ground_speed_m_s(1.0, 0.0, AIRSPEED, 6.0, AIRSPEED + excess)
    assert not bool(ok)
    assert float(vg) == 0.0
    _assert_no_nan(leg)


@pytest.mark.parametrize("headwind", [AIRSPEED, AIRSPEED + 0.01, 2.0 * AIRSPEED])
def test_headwind_at_least_airspeed_is_infeasible(headwind: float) -> None:
    leg = fly_leg(EAST, EAST_END, AIRSPEED, [-headwind, 0.0])
    assert not leg.feasible
    assert leg.reason is not None
    assert "headwind" in leg.reason
    assert leg.ground_speed_m_s == 0.0
    _assert_no_nan(leg)


def test_oblique_headwind_without_ground_speed_is_infeasible() -> None:
    # |w⊥| < V_a, but w∥ + sqrt(V_a² − w⊥²) < 0.
    leg = fly_leg(EAST, EAST_END, AIRSPEED, [-14.0, 10.0])
    assert not leg.feasible
    assert leg.reason is not None
    assert "headwind" in leg.reason
    _assert_no_nan(leg)


def test_zero_airspeed_is_infeasible() -> None:
    leg = fly_leg(EAST, EAST_END, 0.0, [0.0, 0.0])
    assert not leg.feasible
    assert leg.reason is not None
    _assert_no_nan(leg)


def test_zero_length_leg() -> None:
    leg = fly_leg([5.0, 5.0], [5.0, 5.0], AIRSPEED, [30.0, 30.0])  # even in a gale
    assert leg.feasible
    assert leg.distance_m == 0.0
    assert leg.duration_s == 0.0
    assert leg.energy_j == 0.0
    _assert_no_nan(leg)


def test_altitude_is_ignored() -> None:
    flat = fly_leg([0.0, 0.0], [300.0, 400.0], AIRSPEED, [2.0, 1.0])
    high = fly_leg([0.0, 0.0, 10.0], [300.0, 400.0, 80.0], AIRSPEED, [2.0, 1.0])
    assert flat == high


def test_vectorised_ground_speed_agrees_with_fly_leg() -> None:
    rng = np.random.default_rng(11)
    n = 400
    heading = rng.uniform(0.0, 2.0 * np.pi, n)
    airspeed = rng.uniform(3.0, 23.0, n)
    wind = rng.normal(0.0, 9.0, (n, 2))  # plenty of infeasible cases
    vg, ok = ground_speed_m_s(np.cos(heading), np.sin(heading), airspeed, wind[:, 0], wind[:, 1])
    assert vg.shape == (n,)
    assert np.all(np.isfinite(vg))
    assert 0 < ok.sum() < n
    for i in range(n):
        end = 1000.0 * np.array([np.cos(heading[i]), np.sin(heading[i])])
        leg = fly_leg(EAST, end, float(airspeed[i]), wind[i])
        assert leg.feasible == bool(ok[i])
        assert leg.ground_speed_m_s == pytest.approx(vg[i], rel=1e-12, abs=1e-12)
    assert np.all(vg[~ok] == 0.0)


def test_vectorised_ground_speed_broadcasts() -> None:
    vg, ok = ground_speed_m_s(1.0, 0.0, np.array([5.0, 10.0, 15.0]), -8.0, 0.0)
    np.testing.assert_array_equal(ok, [False, True, True])
    np.testing.assert_allclose(vg, [0.0, 2.0, 7.0])


# --- eco airspeed ------------------------------------------------------------------------------


def test_eco_airspeed_in_still_air_is_max_range_speed() -> None:
    v = eco_airspeed_m_s([1.0, 0.0], [0.0, 0.0], MAX_AIRSPEED)
    assert v == pytest.approx(max_range_airspeed_m_s(), abs=2e-3)


def test_eco_airspeed_rises_with_headwind() -> None:
    speeds = [eco_airspeed_m_s([1.0, 0.0], [-h, 0.0], 40.0) for h in np.linspace(0.0, 10.0, 11)]
    assert np.all(np.diff(speeds) > 0.0)


def test_eco_airspeed_falls_with_tailwind() -> None:
    speeds = [eco_airspeed_m_s([1.0, 0.0], [t, 0.0], MAX_AIRSPEED) for t in np.linspace(0.0, 10.0, 11)]
    assert np.all(np.diff(speeds) < 0.0)


@pytest.mark.parametrize("wind", [(-6.0, 2.0), (5.0, -3.0), (0.0, 8.0)])
def test_eco_airspeed_minimises_energy_per_ground_metre(wind: tuple[float, float]) -> None:
    track = np.array([0.6, 0.8])
    end = 1000.0 * track
    eco = eco_airspeed_m_s(track, wind, MAX_AIRSPEED)
    best = fly_leg(EAST, end, eco, wind).energy_j
    for va in np.linspace(1.0, MAX_AIRSPEED, 300):
        leg = fly_leg(EAST, end, float(va), wind)
        if leg.feasible:
            assert best <= leg.energy_j * (1.0 + 1e-6)


def test_eco_airspeed_capped_when_nothing_slower_holds_the_track() -> None:
    assert eco_airspeed_m_s([1.0, 0.0], [-MAX_AIRSPEED, 0.0], MAX_AIRSPEED) == MAX_AIRSPEED


# --- closed form against a 0.1 s integration of the same physics --------------------------------

TICK_S = 0.1
START = np.array([0.0, 0.0])
END = np.array([1500.0, 1300.0])  # ≈ 1985 m, oblique to the wind
GUST_FREE = WindParams(mean_east_m_s=3.0, mean_north_m_s=-2.0)
GUSTY = WindParams(mean_east_m_s=3.0, mean_north_m_s=-2.0, gust_std_m_s=1.0, gust_time_constant_s=15.0)


def _integrate_leg(
    start: np.ndarray, end: np.ndarray, airspeed: float, wind: WindParams, n_runs: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Fly `n_runs` independent copies of a leg at a fixed tick; returns durations and energies.

    Each tick: the instantaneous wind (mean + OU gust) gives the ground speed along the
    track; the drone advances by it, pays P(V_a)·dt, and the gust takes its exact OU step.
    The last tick is cut where the distance is covered.
    """
    rng = np.random.default_rng(seed)
    delta = end - start
    distance = float(np.hypot(*delta))
    d = delta / distance
    power = float(forward_power_w(airspeed))
    gust = ou_stationary_sample(wind, rng, size=n_runs)
    covered = np.zeros(n_runs)
    duration = np.zeros(n_runs)
    energy = np.zeros(n_runs)
    active = np.ones(n_runs, dtype=bool)
    for _ in range(1_000_000):
        w = wind.mean_m_s + gust
        along = w @ d
        cross = d[0] * w[:, 1] - d[1] * w[:, 0]
        disc = airspeed**2 - cross**2
        assert np.all(disc[active] > 0.0), "a gust pushed the leg out of the flyable envelope"
        vg = along + np.sqrt(disc)
        assert np.all(vg[active] > 0.0)
        dt = np.where(active, np.minimum(TICK_S, (distance - covered) / vg), 0.0)
        covered += vg * dt
        duration += dt
        energy += power * dt
        active &= covered < distance * (1.0 - 1e-12)
        if not active.any():
            return duration, energy
        gust = ou_step(gust, TICK_S, wind, rng)
    raise AssertionError("the integration did not finish")


def test_integration_matches_closed_form_without_gusts() -> None:
    duration, energy = _integrate_leg(START, END, AIRSPEED, GUST_FREE, n_runs=1, seed=0)
    leg = fly_leg(START, END, AIRSPEED, GUST_FREE.mean_m_s)
    assert leg.duration_s > 100.0  # a real leg, over a thousand ticks
    assert duration[0] == pytest.approx(leg.duration_s, rel=1e-3)
    assert energy[0] == pytest.approx(leg.energy_j, rel=1e-3)


@pytest.mark.parametrize("airspeed", [8.0, 15.0, 21.0])
def test_integration_matches_closed_form_without_gusts_across_speeds(airspeed: float) -> None:
    duration, energy = _integrate_leg(START, END, airspeed, GUST_FREE, n_runs=1, seed=0)
    leg = fly_leg(START, END, airspeed, GUST_FREE.mean_m_s)
    assert duration[0] == pytest.approx(leg.duration_s, rel=1e-3)
    assert energy[0] == pytest.approx(leg.energy_j, rel=1e-3)


N_GUSTY_RUNS = 400


@pytest.fixture(scope="module")
def gusty_runs() -> tuple[np.ndarray, np.ndarray]:
    return _integrate_leg(START, END, AIRSPEED, GUSTY, n_runs=N_GUSTY_RUNS, seed=2024)


def test_integration_with_gusts_matches_closed_form_on_average(
    gusty_runs: tuple[np.ndarray, np.ndarray],
) -> None:
    duration, energy = gusty_runs
    leg = fly_leg(START, END, AIRSPEED, GUSTY.mean_m_s)
    # The spread is real: gusts make durations random (the semi-Markov part).
    assert duration.std() > 0.01 * leg.duration_s
    assert duration.mean() == pytest.approx(leg.duration_s, rel=0.01)
    assert energy.mean() == pytest.approx(leg.energy_j, rel=0.01)


def test_leg_mean_gust_law_gives_the_integrated_spread(
    gusty_runs: tuple[np.ndarray, np.ndarray],
) -> None:
    """The event-driven simulator draws the leg-mean gust from N(0, ou_mean_variance(T)) per
    axis and flies the leg in closed form; its durations must spread like the integrated ones."""
    duration, _ = gusty_runs
    nominal = fly_leg(START, END, AIRSPEED, GUSTY.mean_m_s)
    rng = np.random.default_rng(99)
    closed_form = np.array(
        [
            fly_leg(
                START,
                END,
                AIRSPEED,
                GUSTY.mean_m_s + sample_mean_gust(nominal.duration_s, GUSTY, rng),
            ).duration_s
            for _ in range(4000)
        ]
    )
    assert closed_form.std() == pytest.approx(duration.std(), rel=0.15)
    assert closed_form.mean() == pytest.approx(duration.mean(), rel=0.01)

    # The same spread by the delta method: T ≈ D / V_g, and V_g moves with the mean gust
    # by 1 along the track and by −w⊥/sqrt(V_a² − w⊥²) across it.
    d = (END - START) / np.hypot(*(END - START))
    w = GUSTY.mean_m_s
    cross = d[0] * w[1] - d[1] * w[0]
    slope_cross = -cross / np.sqrt(AIRSPEED**2 - cross**2)
    vg_std = np.sqrt(ou_mean_variance(nominal.duration_s, GUSTY) * (1.0 + slope_cross**2))
    implied_std = nominal.duration_s * vg_std / nominal.ground_speed_m_s
    assert implied_std == pytest.approx(duration.std(), rel=0.15)
