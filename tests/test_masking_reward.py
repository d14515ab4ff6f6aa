"""The adaptive reward weights of Table A1 and the three tiers of Algorithm 1 (paper §3.5)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from policies.masking import MaskingConfig, Tier, micro_mask, micro_tier
from policies.micro import MAX_HOVERS_PER_LEG, N_MICRO_ACTIONS, MicroAction
from policies.reward import RewardConfig, omega_energy, omega_time, running_cost

DEFAULT = RewardConfig()
STATIC = RewardConfig(adaptive=False)
MASK = MaskingConfig()
NO_MASK = MaskingConfig(enabled=False)

ECO, CRUISE, FAST, HOVER, DIVERT = (int(a) for a in MicroAction)


def _open(mask: np.ndarray) -> set[int]:
    return {int(i) for i in np.flatnonzero(mask)}


# ---------------------------------------------------------------- Table A1 defaults


def test_table_a1_defaults() -> None:
    r = DEFAULT
    assert (r.omega_e_min, r.omega_e_max, r.kappa_e) == (1.0, 10.0, 5.0)
    assert (r.omega_t_min, r.omega_t_max, r.kappa_t, r.rho_threshold) == (1.0, 5.0, 10.0, 0.6)
    assert r.adaptive is True


# ω_e(E) = 1 + 9·exp(−5E), the numbers worked out by hand.
@pytest.mark.parametrize(
    ("e_ratio", "expected"),
    [
        (0.0, 10.0),
        (1.0, 1.0606415229917692),  # 1 + 9e^-5
        (0.2, 4.3109149705429815),  # 1 + 9e^-1
        (0.1, 6.458775937413701),  # 1 + 9e^-0.5
        (0.15, 5.251298974669132),  # 1 + 9e^-0.75
    ],
)
def test_omega_energy_at_chosen_points(e_ratio: float, expected: float) -> None:
    assert omega_energy(e_ratio, DEFAULT) == pytest.approx(expected, rel=1e-12)


# ω_t(ρ) = 1 + 4 / (1 + exp(−10(ρ − 0.6))).
@pytest.mark.parametrize(
    ("rho", "expected"),
    [
        (0.6, 3.0),
        (0.0, 1.009890492626539),  # 1 + 4/(1 + e^6)
        (1.0, 4.928055160151634),  # 1 + 4/(1 + e^-4)
        (0.7, 3.9242343145200196),  # 1 + 4/(1 + e^-1)
        (0.5, 2.0757656854799804),  # 1 + 4/(1 + e)
    ],
)
def test_omega_time_at_chosen_points(rho: float, expected: float) -> None:
    assert omega_time(rho, DEFAULT) == pytest.approx(expected, rel=1e-12)


@given(a=st.floats(0.0, 1.0), b=st.floats(0.0, 1.0))
@settings(max_examples=200, deadline=None)
def test_omega_energy_decreases_with_charge(a: float, b: float) -> None:
    lo, hi = min(a, b), max(a, b)
    assert omega_energy(lo, DEFAULT) >= omega_energy(hi, DEFAULT)
    for e in (lo, hi):
        assert DEFAULT.omega_e_min <= omega_energy(e, DEFAULT) <= DEFAULT.omega_e_max


@given(a=st.floats(0.0, 1.5), b=st.floats(0.0, 1.5))
@settings(max_examples=200, deadline=None)
def test_omega_time_increases_with_urgency(a: float, b: float) -> None:
    lo, hi = min(a, b), max(a, b)
    assert omega_time(lo, DEFAULT) <= omega_time(hi, DEFAULT)
    for rho in (lo, hi):
        assert DEFAULT.omega_t_min <= omega_time(rho, DEFAULT) <= DEFAULT.omega_t_max


def test_strictly_monotone_on_a_grid() -> None:
    grid = np.linspace(0.0, 1.0, 21)
    we = [omega_energy(float(e), DEFAULT) for e in grid]
    wt = [omega_time(float(r), DEFAULT) for r in grid]
    assert all(x > y for x, y in itertools.pairwise(we))
    assert all(x < y for x, y in itertools.pairwise(wt))


@pytest.mark.parametrize("x", [0.0, 0.05, 0.3, 0.6, 0.95, 1.0, 1.4])
def test_static_weights_when_not_adaptive(x: float) -> None:
    assert omega_energy(x, STATIC) == STATIC.omega_e_min == 1.0
    assert omega_time(x, STATIC) == STATIC.omega_t_min == 1.0


# ---------------------------------------------------------------- running cost


def test_running_cost_closed_form() -> None:
    # E_ratio 1, ρ 0.6, 200 W against the 400 W reference (c_energy 0.5), 30 s = 3 control periods,
    # γ = 0.99 per second: g = 0.99^10 per period and Σ_{k<3} g^k = 1 + g + g².
    g = 0.9043820750088044
    periods = 1.0 + g + g * g
    assert periods == pytest.approx(2.7222890126060353, rel=1e-12)
    expected = -0.01 * (1.0606415229917692 * 0.5 + 3.0) * periods
    got = running_cost(1.0, 0.6, 200.0, 30.0, 0.99, DEFAULT)
    assert got == pytest.approx(expected, rel=1e-9)
    assert got == pytest.approx(-0.0961055342, rel=1e-8)


def test_running_cost_undiscounted_and_static() -> None:
    # γ = 1: the plain number of periods; static weights: ω_e = ω_t = 1.
    got = running_cost(0.3, 0.95, 100.0, 45.0, 1.0, STATIC)
    assert got == pytest.approx(-0.01 * (1.0 * 0.25 + 1.0) * 4.5, rel=1e-12)


def test_running_cost_sign_and_shape() -> None:
    assert running_cost(0.5, 0.5, 300.0, 0.0, 0.99, DEFAULT) == 0.0
    assert running_cost(0.5, 0.5, 300.0, -5.0, 0.99, DEFAULT) == 0.0
    costs = [running_cost(0.5, 0.5, 300.0, d, 0.999, DEFAULT) for d in (1.0, 10.0, 60.0, 600.0)]
    assert all(c < 0.0 for c in costs)
    assert all(a > b for a, b in itertools.pairwise(costs))  # longer: costlier
    # Discounting shrinks the magnitude; more drain, lower charge and more urgency cost more.
    assert running_cost(0.5, 0.5, 300.0, 600.0, 0.99, DEFAULT) > running_cost(
        0.5, 0.5, 300.0, 600.0, 1.0, DEFAULT
    )
    assert running_cost(0.5, 0.5, 350.0, 60.0, 0.99, DEFAULT) < running_cost(
        0.5, 0.5, 100.0, 60.0, 0.99, DEFAULT
    )
    assert running_cost(0.1, 0.5, 300.0, 60.0, 0.99, DEFAULT) < running_cost(
        0.9, 0.5, 300.0, 60.0, 0.99, DEFAULT
    )
    assert running_cost(0.5, 0.9, 300.0, 60.0, 0.99, DEFAULT) < running_cost(
        0.5, 0.1, 300.0, 60.0, 0.99, DEFAULT
    )
    # c_energy is capped at 1: above the reference power the draw no longer matters.
    assert running_cost(0.5, 0.5, 800.0, 60.0, 0.99, DEFAULT) == running_cost(
        0.5, 0.5, 400.0, 60.0, 0.99, DEFAULT
    )


# ---------------------------------------------------------------- Algorithm 1


def test_default_thresholds() -> None:
    assert (MASK.e_critical, MASK.e_low, MASK.omega_e_threshold, MASK.rho_urgent) == (0.08, 0.15, 5.0, 0.9)


@pytest.mark.parametrize("rho", [0.0, 0.5, 0.95, 1.4])
@pytest.mark.parametrize("e_ratio", [0.0, 0.03, 0.08])
def test_critical_battery_recharges_only(e_ratio: float, rho: float) -> None:
    assert micro_tier(e_ratio, rho, MASK, DEFAULT) == Tier.SAFETY
    assert _open(micro_mask(e_ratio, rho, False, MASK, DEFAULT)) == {DIVERT}  # task leg: divert to charge
    assert _open(micro_mask(e_ratio, rho, True, MASK, DEFAULT)) == {ECO}  # charge leg: best range on


def test_low_battery_with_high_energy_weight_recharges() -> None:
    # E_ratio 0.12 ≤ E_low and ω_e(0.12) = 1 + 9e^-0.6 ≈ 5.94 > 5.
    assert omega_energy(0.12, DEFAULT) > MASK.omega_e_threshold
    assert micro_tier(0.12, 0.2, MASK, DEFAULT) == Tier.SAFETY
    assert _open(micro_mask(0.12, 0.2, False, MASK, DEFAULT)) == {DIVERT}
    assert _open(micro_mask(0.12, 0.2, True, MASK, DEFAULT)) == {ECO}


def test_low_battery_needs_the_energy_weight_above_threshold() -> None:
    # With a threshold of 5.5, E = 0.15 (ω_e ≈ 5.25) is low but not alarming; E = 0.10 (ω_e ≈ 6.46) is.
    cfg = MaskingConfig(omega_e_threshold=5.5)
    assert micro_tier(0.15, 0.2, cfg, DEFAULT) == Tier.FREE
    assert micro_tier(0.10, 0.2, cfg, DEFAULT) == Tier.SAFETY
    assert _open(micro_mask(0.15, 0.2, False, cfg, DEFAULT)) == set(range(N_MICRO_ACTIONS))
    # Static reward weights (the H-SMDP ablation) leave the shield as it is: it reads the
    # adaptive ω_e curve, so the ablation changes the reward and nothing else.
    assert micro_tier(0.12, 0.2, MASK, STATIC) == micro_tier(0.12, 0.2, MASK, DEFAULT) == Tier.SAFETY
    assert micro_tier(0.08, 0.2, MASK, STATIC) == Tier.SAFETY
    assert micro_tier(0.1501, 0.2, MASK, STATIC) == Tier.FREE
    # Just above E_low the shield is off whatever ω_e is.
    assert micro_tier(0.1501, 0.2, MASK, DEFAULT) == Tier.FREE


@pytest.mark.parametrize("rho", [0.9001, 0.95, 1.2, 1.5])
def test_urgent_deadline_takes_the_fast_path(rho: float) -> None:
    assert micro_tier(0.6, rho, MASK, DEFAULT) == Tier.DEADLINE
    assert _open(micro_mask(0.6, rho, False, MASK, DEFAULT)) == {FAST, DIVERT}


def test_urgency_boundary_and_charge_legs() -> None:
    assert micro_tier(0.6, 0.9, MASK, DEFAULT) == Tier.FREE  # strictly above 0.9
    # A charge leg has no deadline: ρ is ignored there, divert and hover are structurally closed.
    assert _open(micro_mask(0.6, 0.95, True, MASK, DEFAULT)) == {ECO, CRUISE, FAST}


def test_otherwise_everything_is_open() -> None:
    assert micro_tier(0.6, 0.5, MASK, DEFAULT) == Tier.FREE
    assert _open(micro_mask(0.6, 0.5, False, MASK, DEFAULT)) == set(range(N_MICRO_ACTIONS))
    assert _open(micro_mask(0.6, 0.5, True, MASK, DEFAULT)) == {ECO, CRUISE, FAST}


def test_hover_limit_is_structural() -> None:
    for hovers in range(MAX_HOVERS_PER_LEG + 3):
        for cfg in (MASK, NO_MASK):
            mask = micro_mask(0.6, 0.5, False, cfg, DEFAULT, hovers_on_leg=hovers)
            assert bool(mask[HOVER]) is (hovers < MAX_HOVERS_PER_LEG)


@pytest.mark.parametrize(("e_ratio", "rho"), [(0.0, 0.0), (0.05, 1.2), (0.12, 0.5), (0.6, 0.95), (0.9, 0.1)])
def test_masking_disabled_leaves_only_the_structural_mask(e_ratio: float, rho: float) -> None:
    assert _open(micro_mask(e_ratio, rho, False, NO_MASK, DEFAULT)) == set(range(N_MICRO_ACTIONS))
    assert _open(micro_mask(e_ratio, rho, True, NO_MASK, DEFAULT)) == {ECO, CRUISE, FAST}


@given(
    e_ratio=st.floats(0.0, 1.0),
    rho=st.floats(0.0, 1.5),
    on_charge_leg=st.booleans(),
    hovers=st.integers(0, MAX_HOVERS_PER_LEG + 2),
    enabled=st.booleans(),
    adaptive=st.booleans(),
)
@settings(max_examples=400, deadline=None)
def test_mask_is_never_empty(
    e_ratio: float, rho: float, on_charge_leg: bool, hovers: int, enabled: bool, adaptive: bool
) -> None:
    mask_cfg = MaskingConfig(enabled=enabled)
    reward_cfg = RewardConfig(adaptive=adaptive)
    mask = micro_mask(e_ratio, rho, on_charge_leg, mask_cfg, reward_cfg, hovers_on_leg=hovers)
    assert mask.shape == (N_MICRO_ACTIONS,)
    assert mask.dtype == np.bool_
    assert mask.any()
    # Structural rules hold in every tier.
    if on_charge_leg:
        assert not mask[DIVERT]
        assert not mask[HOVER]
    if hovers >= MAX_HOVERS_PER_LEG:
        assert not mask[HOVER]
    # The shield tier is exactly one recharge action.
    tier = micro_tier(e_ratio, 0.0 if on_charge_leg else rho, mask_cfg, reward_cfg)
    if enabled and tier == Tier.SAFETY:
        assert _open(mask) == ({ECO} if on_charge_leg else {DIVERT})
    if enabled and tier == Tier.DEADLINE:
        assert not mask[[ECO, CRUISE, HOVER]].any()
        assert mask[FAST]
    if not enabled:
        assert mask[[ECO, CRUISE, FAST]].all()


def test_kappa_changes_the_curve() -> None:
    # The weights really read their config (a guard against hard-coded constants).
    steep = RewardConfig(kappa_e=10.0, kappa_t=20.0)
    assert omega_energy(0.2, steep) == pytest.approx(1.0 + 9.0 * math.exp(-2.0))
    assert omega_time(0.65, steep) == pytest.approx(1.0 + 4.0 / (1.0 + math.exp(-1.0)))
