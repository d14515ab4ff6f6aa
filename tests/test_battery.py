"""Battery: internal-resistance discharge, OCV curve, state of health."""

from __future__ import annotations

import numpy as np
import pytest

from mock_vehicle.physics.battery import (
    LIPO_OCV_CELL_V,
    BatteryParams,
    battery_drain_rate_w,
    discharge_current_a,
    discharge_efficiency,
    open_circuit_voltage_v,
    soc_after,
    terminal_voltage_v,
    time_to_soc_s,
    usable_capacity_wh,
)
from mock_vehicle.physics.power import REFERENCE_ROTORCRAFT

PACK = BatteryParams()  # 80 Wh, 4S, 50 mΩ
HOVER_W = REFERENCE_ROTORCRAFT.hover_power_w


def test_ocv_is_monotone_in_soc() -> None:
    soc = np.linspace(0.0, 1.0, 1001)
    ocv = open_circuit_voltage_v(soc, PACK)
    assert np.all(np.diff(ocv) > 0.0)


def test_ocv_end_points_and_clipping() -> None:
    cells = PACK.cells_in_series
    assert float(open_circuit_voltage_v(1.0, PACK)) == pytest.approx(LIPO_OCV_CELL_V[-1] * cells)
    assert float(open_circuit_voltage_v(0.0, PACK)) == pytest.approx(LIPO_OCV_CELL_V[0] * cells)
    # A full 4S LiPo rests at 16.8 V; outside [0, 1] the curve is held at its ends.
    assert float(open_circuit_voltage_v(1.0, PACK)) == pytest.approx(16.8)
    assert float(open_circuit_voltage_v(1.2, PACK)) == float(open_circuit_voltage_v(1.0, PACK))
    assert float(open_circuit_voltage_v(-0.3, PACK)) == float(open_circuit_voltage_v(0.0, PACK))


def test_ocv_scales_with_cell_count() -> None:
    six = BatteryParams(cells_in_series=6)
    np.testing.assert_allclose(
        open_circuit_voltage_v([0.2, 0.7], six), open_circuit_voltage_v([0.2, 0.7], PACK) * 1.5
    )


def test_efficiency_is_one_at_no_load_and_falls_with_power() -> None:
    assert float(discharge_efficiency(0.0, PACK)) == 1.0
    power = np.linspace(1.0, 0.99 * PACK.max_power_w, 200)
    eff = discharge_efficiency(power, PACK)
    assert np.all(np.diff(eff) < 0.0)
    assert np.all((eff > 0.5) & (eff < 1.0))


def test_efficiency_follows_the_internal_resistance_model() -> None:
    # V·I − R·I² = P at the nominal 14.8 V; efficiency = P / (V·I).
    v, r, p = 14.8, 0.05, HOVER_W
    current = (v - np.sqrt(v * v - 4 * r * p)) / (2 * r)
    assert v * current - r * current**2 == pytest.approx(p)
    assert float(discharge_efficiency(p, PACK)) == pytest.approx(p / (v * current))
    assert float(battery_drain_rate_w(p, PACK)) == pytest.approx(v * current)
    assert float(discharge_efficiency(p, PACK)) == pytest.approx(0.960, abs=1e-3)


def test_load_beyond_the_pack_limit_raises() -> None:
    assert PACK.max_power_w == pytest.approx(14.8**2 / (4 * 0.05))
    with pytest.raises(ValueError, match="exceeds what the pack can deliver"):
        discharge_efficiency(1.01 * PACK.max_power_w, PACK)


def test_hover_endurance() -> None:
    # 80 Wh at 168.5 W with 96 % efficiency: about 27 minutes to empty.
    t = time_to_soc_s(1.0, 0.0, HOVER_W, PACK, 1.0)
    assert t == pytest.approx(80.0 * 3600.0 * float(discharge_efficiency(HOVER_W, PACK)) / HOVER_W)
    assert 26 * 60 < t < 28 * 60


@pytest.mark.parametrize(
    ("soc", "power_w", "duration_s", "soh"),
    [
        (1.0, 168.5, 600.0, 1.0),
        (0.8, 126.0, 123.4, 0.85),
        (0.55, 400.0, 240.0, 0.6),
        (0.3, 20.0, 5.0, 1.0),
    ],
)
def test_soc_after_and_time_to_soc_are_inverse(
    soc: float, power_w: float, duration_s: float, soh: float
) -> None:
    after = soc_after(soc, power_w, duration_s, PACK, soh)
    assert after < soc
    assert time_to_soc_s(soc, after, power_w, PACK, soh) == pytest.approx(duration_s, rel=1e-12)
    t = time_to_soc_s(soc, 0.25 * soc, power_w, PACK, soh)
    assert soc_after(soc, power_w, t, PACK, soh) == pytest.approx(0.25 * soc, rel=1e-12)


def test_soc_falls_linearly_at_constant_power() -> None:
    steps = [soc_after(1.0, HOVER_W, t, PACK, 1.0) for t in (0.0, 100.0, 200.0, 300.0)]
    np.testing.assert_allclose(np.diff(steps), np.diff(steps)[0])
    # Two phases back to back equal one phase of the summed duration.
    half = soc_after(1.0, HOVER_W, 150.0, PACK, 1.0)
    assert soc_after(half, HOVER_W, 150.0, PACK, 1.0) == pytest.approx(steps[3])


def test_depletion_goes_negative() -> None:
    empty_s = time_to_soc_s(1.0, 0.0, HOVER_W, PACK, 1.0)
    assert soc_after(1.0, HOVER_W, empty_s, PACK, 1.0) == pytest.approx(0.0, abs=1e-12)
    assert soc_after(1.0, HOVER_W, 2.0 * empty_s, PACK, 1.0) == pytest.approx(-1.0)


def test_state_of_health_shortens_flights() -> None:
    assert usable_capacity_wh(PACK, 0.8) == pytest.approx(64.0)
    full = time_to_soc_s(1.0, 0.2, HOVER_W, PACK, 1.0)
    aged = time_to_soc_s(1.0, 0.2, HOVER_W, PACK, 0.8)
    assert aged == pytest.approx(0.8 * full)
    assert soc_after(1.0, HOVER_W, 300.0, PACK, 0.8) < soc_after(1.0, HOVER_W, 300.0, PACK, 1.0)


@pytest.mark.parametrize("soh", [0.0, -0.1, 1.01, 2.0])
def test_invalid_state_of_health_raises(soh: float) -> None:
    with pytest.raises(ValueError, match="state_of_health"):
        usable_capacity_wh(PACK, soh)
    with pytest.raises(ValueError, match="state_of_health"):
        soc_after(1.0, HOVER_W, 10.0, PACK, soh)
    with pytest.raises(ValueError, match="state_of_health"):
        time_to_soc_s(1.0, 0.5, HOVER_W, PACK, soh)


def test_time_to_soc_edge_cases() -> None:
    assert time_to_soc_s(0.5, 0.2, 0.0, PACK, 1.0) == float("inf")
    assert time_to_soc_s(0.5, 0.6, HOVER_W, PACK, 1.0) == 0.0


@pytest.mark.parametrize("soc", [0.05, 0.5, 1.0])
def test_terminal_voltage_sags_below_ocv_under_load(soc: float) -> None:
    ocv = float(open_circuit_voltage_v(soc, PACK))
    assert terminal_voltage_v(soc, 0.0, PACK) == pytest.approx(ocv)
    loads = [50.0, 168.5, 400.0, 800.0]
    volts = [terminal_voltage_v(soc, p, PACK) for p in loads]
    assert all(v < ocv for v in volts)
    assert np.all(np.diff(volts) < 0.0)
    # The terminals deliver the load: V_t · I = P.
    for p, v in zip(loads, volts, strict=True):
        assert v * float(discharge_current_a(p, ocv, PACK)) == pytest.approx(p)
