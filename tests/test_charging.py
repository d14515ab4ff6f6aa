"""Charging pads (CC–CV with a knee) and battery swaps."""

from __future__ import annotations

import numpy as np
import pytest

from mock_vehicle.physics.charging import ChargerParams, charge_time_s, soc_after_charge

CAPACITY_WH = 80.0
PAD = ChargerParams()  # 400 W, knee at 0.8
SWAP = ChargerParams(swap_time_s=90.0)
CC_RATE = PAD.charge_power_w / (CAPACITY_WH * 3600.0)  # soc per second below the knee


@pytest.mark.parametrize(
    ("soc_from", "soc_to"),
    [(0.2, 0.6), (0.0, 0.8), (0.8, 0.95), (0.85, 0.99), (0.3, 0.95), (0.1, 0.999)],
    ids=["cc", "cc-to-knee", "cv-from-knee", "cv", "across-knee", "nearly-full"],
)
def test_charge_time_and_soc_after_charge_are_inverse(soc_from: float, soc_to: float) -> None:
    t = charge_time_s(soc_from, soc_to, CAPACITY_WH, PAD)
    assert t > 0.0
    assert soc_after_charge(soc_from, t, CAPACITY_WH, PAD) == pytest.approx(soc_to, rel=1e-12)


@pytest.mark.parametrize("soc_from", [0.0, 0.5, 0.79, 0.8, 0.9])
@pytest.mark.parametrize("duration_s", [10.0, 300.0, 1000.0, 2500.0])
def test_soc_after_charge_then_charge_time_round_trips(soc_from: float, duration_s: float) -> None:
    soc = soc_after_charge(soc_from, duration_s, CAPACITY_WH, PAD)
    assert soc_from < soc < 1.0
    assert charge_time_s(soc_from, soc, CAPACITY_WH, PAD) == pytest.approx(duration_s, rel=1e-9)


def test_constant_current_phase_is_linear() -> None:
    # 0.4 of an 80 Wh pack at 400 W: 0.4 · 288 000 J / 400 W = 288 s.
    assert charge_time_s(0.2, 0.6, CAPACITY_WH, PAD) == pytest.approx(288.0)
    assert soc_after_charge(0.2, 144.0, CAPACITY_WH, PAD) == pytest.approx(0.4)


def test_cv_phase_is_slower_than_cc_for_the_same_soc_gain() -> None:
    cc = charge_time_s(0.6, 0.75, CAPACITY_WH, PAD)
    cv = charge_time_s(0.8, 0.95, CAPACITY_WH, PAD)
    assert cv > cc
    # Closed form above the knee: (1 − knee)/rate · ln((1 − a)/(1 − b)).
    assert cv == pytest.approx(0.2 / CC_RATE * np.log(0.2 / 0.05))


def test_closed_form_matches_integrating_the_charge_ode() -> None:
    # dsoc/dt = rate below the knee, rate · (1 − soc)/(1 − knee) above it; RK4 at 1 s.
    def rhs(s: float) -> float:
        return CC_RATE if s < PAD.cv_knee_soc else CC_RATE * (1.0 - s) / (1.0 - PAD.cv_knee_soc)

    soc, dt = 0.1, 1.0
    for _ in range(2000):
        k1 = rhs(soc)
        k2 = rhs(soc + 0.5 * dt * k1)
        k3 = rhs(soc + 0.5 * dt * k2)
        k4 = rhs(soc + dt * k3)
        soc += dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert soc_after_charge(0.1, 2000.0, CAPACITY_WH, PAD) == pytest.approx(soc, abs=1e-5)


def test_charge_rate_is_continuous_at_the_knee() -> None:
    knee, h = PAD.cv_knee_soc, 1e-3
    t_knee = charge_time_s(0.5, knee, CAPACITY_WH, PAD)
    before = soc_after_charge(0.5, t_knee - h, CAPACITY_WH, PAD)
    after = soc_after_charge(0.5, t_knee + h, CAPACITY_WH, PAD)
    assert (knee - before) / h == pytest.approx(CC_RATE, rel=1e-6)
    assert (after - knee) / h == pytest.approx(CC_RATE, rel=1e-4)


def test_soc_after_charge_is_monotone_and_bounded() -> None:
    # The CV time constant is (1 − knee)/rate = 144 s here; past ~5000 s soc rounds to 1.0.
    durations = np.linspace(0.0, 3000.0, 400)
    soc = np.array([soc_after_charge(0.05, float(t), CAPACITY_WH, PAD) for t in durations])
    assert np.all(np.diff(soc) > 0.0)
    assert np.all(soc < 1.0)
    assert soc_after_charge(0.05, 1e6, CAPACITY_WH, PAD) <= 1.0


def test_no_time_or_no_gain() -> None:
    assert soc_after_charge(0.4, 0.0, CAPACITY_WH, PAD) == 0.4
    assert charge_time_s(0.6, 0.6, CAPACITY_WH, PAD) == 0.0
    assert charge_time_s(0.6, 0.3, CAPACITY_WH, PAD) == 0.0


def test_more_power_charges_faster_and_bigger_packs_slower() -> None:
    fast = ChargerParams(charge_power_w=800.0)
    t = charge_time_s(0.2, 0.9, CAPACITY_WH, PAD)
    assert charge_time_s(0.2, 0.9, CAPACITY_WH, fast) == pytest.approx(t / 2)
    assert charge_time_s(0.2, 0.9, 2 * CAPACITY_WH, PAD) == pytest.approx(2 * t)


@pytest.mark.parametrize("soc_to", [1.0, 1.2])
def test_cc_cv_to_full_raises(soc_to: float) -> None:
    with pytest.raises(ValueError, match=r"never reaches soc 1\.0"):
        charge_time_s(0.3, soc_to, CAPACITY_WH, PAD)


def test_swap_returns_full_after_swap_time() -> None:
    assert charge_time_s(0.1, 1.0, CAPACITY_WH, SWAP) == 90.0
    assert charge_time_s(0.9, 0.95, CAPACITY_WH, SWAP) == 90.0  # a swap is all or nothing
    assert soc_after_charge(0.1, 90.0, CAPACITY_WH, SWAP) == 1.0
    assert soc_after_charge(0.1, 500.0, CAPACITY_WH, SWAP) == 1.0
    assert soc_after_charge(0.1, 89.9, CAPACITY_WH, SWAP) == 0.1  # interrupted: old pack still in
