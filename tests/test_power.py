"""Rotary-wing power model (Zeng, Xu & Zhang 2019) and axial (vertical) flight."""

from __future__ import annotations

import numpy as np
import pytest

from mock_vehicle.physics.power import (
    MAX_DESCENT_RATIO,
    REFERENCE_ROTORCRAFT,
    RotorcraftParams,
    energy_per_metre_j_m,
    forward_power_w,
    max_endurance_airspeed_m_s,
    max_range_airspeed_m_s,
    vertical_power_w,
)

REL = 0.005  # reference figures are quoted to about three significant digits

P = REFERENCE_ROTORCRAFT
V0 = P.mean_induced_velocity_hover_m_s


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        (P.blade_profile_power_w, 79.9),
        (P.induced_power_w, 88.6),
        (P.mean_induced_velocity_hover_m_s, 4.03),
        (P.tip_speed_m_s, 120.0),
        (P.hover_power_w, 168.5),
    ],
    ids=["P0", "Pi", "v0", "U_tip", "hover"],
)
def test_derived_parameters_match_reference(value: float, expected: float) -> None:
    assert value == pytest.approx(expected, rel=REL)


def test_derived_parameters_follow_their_formulas() -> None:
    # Recomputed from Table I by hand, independently of the cached properties.
    w, rho, r, a, omega, s, k, delta = 20.0, 1.225, 0.4, 0.503, 300.0, 0.05, 0.1, 0.012
    assert P.blade_profile_power_w == pytest.approx(delta / 8 * rho * s * a * omega**3 * r**3)
    assert P.induced_power_w == pytest.approx((1 + k) * w**1.5 / np.sqrt(2 * rho * a))
    assert P.mean_induced_velocity_hover_m_s == pytest.approx(np.sqrt(w / (2 * rho * a)))
    assert P.hover_power_w == pytest.approx(P.blade_profile_power_w + P.induced_power_w)


def test_max_endurance_speed_and_power() -> None:
    v_me = max_endurance_airspeed_m_s()
    assert v_me == pytest.approx(10.2, rel=REL)
    assert float(forward_power_w(v_me)) == pytest.approx(126.0, rel=REL)


def test_max_range_speed_and_energy_per_metre() -> None:
    v_mr = max_range_airspeed_m_s()
    assert v_mr == pytest.approx(18.3, rel=REL)
    assert float(energy_per_metre_j_m(v_mr)) == pytest.approx(8.83, rel=REL)


def test_optima_agree_with_a_grid_search() -> None:
    v = np.linspace(0.5, 40.0, 39_501)  # 1 mm/s steps
    power = forward_power_w(v)
    epm = energy_per_metre_j_m(v)
    assert max_endurance_airspeed_m_s() == pytest.approx(v[np.argmin(power)], abs=2e-3)
    assert max_range_airspeed_m_s() == pytest.approx(v[np.argmin(epm)], abs=2e-3)
    # The optimisers return true minima: no grid point does better.
    assert float(forward_power_w(max_endurance_airspeed_m_s())) <= power.min() + 1e-9
    assert float(energy_per_metre_j_m(max_range_airspeed_m_s())) <= epm.min() + 1e-9


def test_forward_power_is_vectorised_and_shaped() -> None:
    v = np.array([[0.0, 5.0], [10.0, 20.0]])
    out = forward_power_w(v)
    assert out.shape == v.shape
    assert out[0, 0] == pytest.approx(P.hover_power_w)
    scalar = np.array([float(forward_power_w(x)) for x in v.ravel()])
    np.testing.assert_allclose(out.ravel(), scalar)


def test_power_falls_then_rises_with_airspeed() -> None:
    v_me = max_endurance_airspeed_m_s()
    below = forward_power_w(np.linspace(0.0, v_me - 0.1, 50))
    above = forward_power_w(np.linspace(v_me + 0.1, 35.0, 50))
    assert np.all(np.diff(below) < 0.0)
    assert np.all(np.diff(above) > 0.0)


def test_energy_per_metre_infinite_in_hover() -> None:
    assert np.isposinf(energy_per_metre_j_m(0.0))


def test_heavier_airframe_needs_more_power() -> None:
    heavy = RotorcraftParams(weight_n=30.0)
    assert heavy.hover_power_w > P.hover_power_w
    assert float(forward_power_w(15.0, heavy)) > float(forward_power_w(15.0))


# --- vertical flight -------------------------------------------------------------------------


def test_vertical_power_is_hover_at_zero() -> None:
    assert vertical_power_w(0.0) == pytest.approx(P.hover_power_w, rel=1e-12)


@pytest.mark.parametrize("eps", [1e-3, 1e-5, 1e-7])
def test_vertical_power_continuous_at_zero_from_both_sides(eps: float) -> None:
    hover = P.hover_power_w
    # Both one-sided slopes are bounded by the weight times a small factor (~0.45 W climbing,
    # ~0.14 W descending, per m/s per newton), so the jump must shrink linearly with eps.
    assert abs(vertical_power_w(eps) - hover) < P.weight_n * eps
    assert abs(vertical_power_w(-eps) - hover) < P.weight_n * eps


def test_climb_costs_more_than_hover_and_grows_with_rate() -> None:
    rates = np.linspace(0.1, 6.0, 30)
    power = np.array([vertical_power_w(float(vz)) for vz in rates])
    assert np.all(power > P.hover_power_w)
    assert np.all(np.diff(power) > 0.0)


def test_climb_follows_axial_momentum_theory() -> None:
    vz = 1.5
    vi = -vz / 2 + np.sqrt((vz / 2) ** 2 + V0**2)
    expected = P.blade_profile_power_w + P.weight_n * vz + 1.1 * P.weight_n * vi
    assert vertical_power_w(vz) == pytest.approx(expected, rel=1e-12)


def test_slow_descent_costs_about_hover() -> None:
    # PX4 landing speeds (0.7–1 m/s) sit in the vortex-ring onset: close to hover power.
    for vz in (-0.7, -1.0):
        assert vertical_power_w(vz) == pytest.approx(P.hover_power_w, rel=0.01)
    # Faster descents cost less, down to the blade profile power, never below it.
    assert vertical_power_w(-3.0) < vertical_power_w(-1.0)
    powers = [vertical_power_w(float(vz)) for vz in np.linspace(-MAX_DESCENT_RATIO * V0, 0.0, 41)]
    assert min(powers) >= P.blade_profile_power_w
    assert vertical_power_w(-MAX_DESCENT_RATIO * V0) == pytest.approx(P.blade_profile_power_w)


def test_descent_within_range_is_finite() -> None:
    for vz in np.linspace(-MAX_DESCENT_RATIO * V0, 0.0, 41):
        assert np.isfinite(vertical_power_w(float(vz)))


@pytest.mark.parametrize("excess", [1e-6, 0.5, 20.0])
def test_descent_beyond_modelled_range_raises(excess: float) -> None:
    with pytest.raises(ValueError, match="exceeds the modelled range"):
        vertical_power_w(-MAX_DESCENT_RATIO * V0 - excess)
