"""The age of the daemon's readings and the charge between two battery reports (scheduler/freshness.py)."""

from __future__ import annotations

import math

import pytest

from mavlink_bridge.state import LandedState, VehicleState
from mock_vehicle.physics.battery import BatteryParams, battery_drain_rate_w
from scheduler.freshness import FreshnessRules, age_s, estimated_soc, stale_reason

RULES = FreshnessRules(battery_max_age_s=30.0, position_max_age_s=10.0, min_wall_s=0.1)
BATTERY = BatteryParams()


def state(**fields: object) -> VehicleState:
    base = VehicleState(
        1,
        lat_deg=47.0,
        lon_deg=8.0,
        battery_remaining_pct=50.0,
        battery_at_s=100.0,
        position_at_s=100.0,
        landed_state=LandedState.IN_AIR,
        armed=True,
    )
    return base.evolve(**fields)


def test_ages_are_mission_seconds_and_never_heard_is_infinitely_old() -> None:
    assert age_s(100.0, 100.5, 100.0) == pytest.approx(50.0)  # half a wall second at 100x
    assert age_s(math.nan, 100.0, 1.0) == math.inf


def test_a_reading_older_than_its_bound_makes_the_vehicle_stale() -> None:
    assert stale_reason(state(), 100.05, 100.0, RULES) is None  # 5 mission s: fresh
    why = stale_reason(state(), 100.4, 100.0, RULES)  # 40 s since the battery report
    assert why is not None
    assert "battery reading 40 s old" in why
    position = stale_reason(state(battery_at_s=100.4), 100.4, 100.0, RULES)
    assert position is not None
    assert "position" in position
    assert stale_reason(state(battery_at_s=math.nan), 100.0, 1.0, RULES) == "no battery reading yet"


def test_at_a_high_time_scale_a_reading_is_stale_only_after_a_wall_second_too() -> None:
    rules = FreshnessRules(battery_max_age_s=30.0, position_max_age_s=10.0, min_wall_s=1.0)
    assert stale_reason(state(), 100.5, 100.0, rules) is None  # 50 mission s, but half a wall second
    assert stale_reason(state(), 101.1, 100.0, rules) is not None
    assert stale_reason(state(), 131.0, 1.0, rules) is not None  # at 1x the mission bound rules


def test_the_charge_falls_between_reports_at_the_reported_load_or_hover() -> None:
    cap_wh = 80.0
    # 12 A at 16 V reported: 60 mission s later the estimate is down by that load's drain.
    loaded = state(battery_voltage_v=16.0, battery_current_a=12.0)
    drain_w = float(battery_drain_rate_w(192.0, BATTERY))
    soc = estimated_soc(loaded, 100.6, 100.0, capacity_wh=cap_wh, battery=BATTERY, hover_drain_w=150.0)
    assert soc == pytest.approx(0.5 - drain_w * 60.0 / (cap_wh * 3600.0))
    # No load reported: hover power.
    bare = state()
    soc = estimated_soc(bare, 100.6, 100.0, capacity_wh=cap_wh, battery=BATTERY, hover_drain_w=150.0)
    assert soc == pytest.approx(0.5 - 150.0 * 60.0 / (cap_wh * 3600.0))
    # On the ground, disarmed: nothing drawn, the report stands.
    parked = state(landed_state=LandedState.ON_GROUND, armed=False)
    assert (
        estimated_soc(parked, 200.0, 100.0, capacity_wh=cap_wh, battery=BATTERY, hover_drain_w=150.0) == 0.5
    )
    assert math.isnan(
        estimated_soc(
            state(battery_remaining_pct=math.nan),
            100.0,
            1.0,
            capacity_wh=cap_wh,
            battery=BATTERY,
            hover_drain_w=1.0,
        )
    )
