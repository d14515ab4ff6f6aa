"""Mean wind plus Ornstein–Uhlenbeck gusts: the exact step and the law of the leg-mean gust."""

from __future__ import annotations

import numpy as np
import pytest

from mock_vehicle.physics.wind import (
    WindParams,
    ou_mean_variance,
    ou_stationary_sample,
    ou_step,
    sample_mean_gust,
)

GUSTY = WindParams(mean_east_m_s=3.0, mean_north_m_s=-2.0, gust_std_m_s=1.5, gust_time_constant_s=15.0)
CALM = WindParams(mean_east_m_s=3.0, mean_north_m_s=-2.0)


def test_mean_vector() -> None:
    np.testing.assert_array_equal(GUSTY.mean_m_s, [3.0, -2.0])


def test_ou_step_reaches_and_keeps_the_stationary_std() -> None:
    rng = np.random.default_rng(1)
    n_paths, dt = 4000, 0.5
    g = np.zeros((n_paths, 2))  # start far from stationarity (no gust at all)
    for _ in range(int(10 * GUSTY.gust_time_constant_s / dt)):  # 10 θ: memory of g=0 is e^-10
        g = ou_step(g, dt, GUSTY, rng)
    for _ in range(5):
        std = g.std(axis=0)
        np.testing.assert_allclose(std, GUSTY.gust_std_m_s, rtol=0.04)
        np.testing.assert_allclose(g.mean(axis=0), 0.0, atol=0.1)
        for _ in range(60):
            g = ou_step(g, dt, GUSTY, rng)


def test_ou_step_is_the_exact_transition_for_any_dt() -> None:
    # An Euler step would give correlation 1 − dt/θ and an inflated variance for large dt;
    # the exact transition gives e^(−dt/θ) and keeps the std, whatever dt.
    rng = np.random.default_rng(2)
    g0 = ou_stationary_sample(GUSTY, rng, size=20_000)
    for dt in (0.1, 5.0, 15.0, 45.0):
        g1 = ou_step(g0, dt, GUSTY, rng)
        corr = np.corrcoef(g0[:, 0], g1[:, 0])[0, 1]
        assert corr == pytest.approx(np.exp(-dt / GUSTY.gust_time_constant_s), abs=0.015)
        assert g1.std() == pytest.approx(GUSTY.gust_std_m_s, rel=0.02)


def test_axes_are_independent() -> None:
    rng = np.random.default_rng(3)
    g = ou_stationary_sample(GUSTY, rng, size=20_000)
    g = ou_step(g, 1.0, GUSTY, rng)
    assert abs(np.corrcoef(g[:, 0], g[:, 1])[0, 1]) < 0.03


def test_no_gusts_means_zero_state() -> None:
    rng = np.random.default_rng(4)
    assert ou_stationary_sample(CALM, rng).shape == (2,)
    np.testing.assert_array_equal(ou_stationary_sample(CALM, rng, size=3), np.zeros((3, 2)))
    np.testing.assert_array_equal(ou_step(np.ones((5, 2)), 0.1, CALM, rng), np.zeros((5, 2)))
    assert ou_mean_variance(100.0, CALM) == 0.0
    np.testing.assert_array_equal(sample_mean_gust(100.0, CALM, rng), np.zeros(2))


def test_stationary_sample_shape_and_std() -> None:
    rng = np.random.default_rng(5)
    assert ou_stationary_sample(GUSTY, rng).shape == (2,)
    g = ou_stationary_sample(GUSTY, rng, size=40_000)
    assert g.shape == (40_000, 2)
    np.testing.assert_allclose(g.std(axis=0), GUSTY.gust_std_m_s, rtol=0.02)


# --- the time-averaged gust --------------------------------------------------------------------


@pytest.mark.parametrize("fraction", [1e-2, 1e-4, 1e-6, 1e-9, 1e-12])
def test_mean_variance_short_window_tends_to_sigma2(fraction: float) -> None:
    sigma2 = GUSTY.gust_std_m_s**2
    t = fraction * GUSTY.gust_time_constant_s
    # Series: σ²(1 − u/3 + u²/12 − …), u = T/θ.
    assert ou_mean_variance(t, GUSTY) == pytest.approx(
        sigma2 * (1 - fraction / 3 + fraction**2 / 12), rel=1e-6
    )
    assert ou_mean_variance(t, GUSTY) <= sigma2


def test_mean_variance_zero_window_is_sigma2() -> None:
    assert ou_mean_variance(0.0, GUSTY) == GUSTY.gust_std_m_s**2


@pytest.mark.parametrize("multiple", [100.0, 1e3, 1e5])
def test_mean_variance_long_window_tends_to_2_sigma2_theta_over_t(multiple: float) -> None:
    theta, sigma2 = GUSTY.gust_time_constant_s, GUSTY.gust_std_m_s**2
    t = multiple * theta
    limit = 2.0 * sigma2 * theta / t
    assert ou_mean_variance(t, GUSTY) == pytest.approx(limit, rel=1.5 / multiple)
    assert ou_mean_variance(t, GUSTY) < limit


def test_mean_variance_decreases_with_window() -> None:
    t = np.geomspace(1e-3, 1e5, 200)
    var = np.array([ou_mean_variance(float(x), GUSTY) for x in t])
    assert np.all(np.diff(var) < 0.0)


@pytest.mark.parametrize("window_s", [2.0, 15.0, 120.0])
def test_mean_variance_matches_the_autocovariance_double_integral(window_s: float) -> None:
    # Var = (1/T²) ∫∫ σ² e^{−|t−s|/θ} ds dt, evaluated by brute-force quadrature.
    n = 2000
    t = (np.arange(n) + 0.5) * window_s / n
    cov = GUSTY.gust_std_m_s**2 * np.exp(-np.abs(t[:, None] - t[None, :]) / GUSTY.gust_time_constant_s)
    assert ou_mean_variance(window_s, GUSTY) == pytest.approx(cov.mean(), rel=1e-4)


@pytest.mark.parametrize("window_s", [6.0, 60.0])
def test_mean_variance_matches_simulated_paths(window_s: float) -> None:
    rng = np.random.default_rng(6)
    dt = 0.1
    n_steps = round(window_s / dt)
    g = ou_stationary_sample(GUSTY, rng, size=3000)  # 6000 scalar paths
    integral = 0.5 * g * dt
    for i in range(n_steps):
        g = ou_step(g, dt, GUSTY, rng)
        integral += g * dt * (0.5 if i == n_steps - 1 else 1.0)  # trapezoid rule
    empirical = (integral / window_s).var()
    # Sampling error of a variance from 6000 draws is about sqrt(2/6000) ≈ 1.8 %.
    assert empirical == pytest.approx(ou_mean_variance(window_s, GUSTY), rel=0.07)


def test_sample_mean_gust_has_the_closed_form_spread() -> None:
    rng = np.random.default_rng(7)
    window_s = 120.0
    draws = np.array([sample_mean_gust(window_s, GUSTY, rng) for _ in range(8000)])
    assert draws.shape == (8000, 2)
    expected_std = np.sqrt(ou_mean_variance(window_s, GUSTY))
    np.testing.assert_allclose(draws.std(axis=0), expected_std, rtol=0.04)
    np.testing.assert_allclose(draws.mean(axis=0), 0.0, atol=4 * expected_std / np.sqrt(8000))


def test_seeded_draws_reproduce() -> None:
    a = sample_mean_gust(50.0, GUSTY, np.random.default_rng(42))
    b = sample_mean_gust(50.0, GUSTY, np.random.default_rng(42))
    np.testing.assert_array_equal(a, b)
    g0 = np.zeros((4, 2))
    np.testing.assert_array_equal(
        ou_step(g0, 1.0, GUSTY, np.random.default_rng(9)),
        ou_step(g0, 1.0, GUSTY, np.random.default_rng(9)),
    )
