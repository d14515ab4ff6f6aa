"""The safety supervisor's rulings, one rule at a time."""

from __future__ import annotations

from dataclasses import replace

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.errors import (
    BridgeError,
    CommandDenied,
    CommandTemporarilyRejected,
    CommandTimeout,
    CommandUnsupported,
    MissionTimeout,
    MissionTransferError,
)
from scheduler.supervisor import (
    Override,
    OverrideKind,
    StationFacts,
    VehicleFacts,
    is_transient,
    retry_backoff_s,
    safety_override,
)

STATIONS = [StationFacts("near", 100.0, 0.0, pads_free=0), StationFacts("far", 900.0, 0.0, pads_free=1)]
BASE = VehicleFacts(
    id="uav0",
    link_up=True,
    in_service=True,
    airborne=True,
    battery_pct=50.0,
    east_m=0.0,
    north_m=0.0,
    charging_or_going_to_charge=False,
    consecutive_failures=0,
)


def rule(v: VehicleFacts) -> Override | None:
    return safety_override(v, STATIONS, battery_critical_pct=15.0, failures_out_of_service=3)


def test_a_healthy_vehicle_is_left_to_the_policy() -> None:
    assert rule(BASE) is None


def test_a_critical_vehicle_in_the_air_goes_to_the_nearest_station_with_a_free_pad() -> None:
    ruling = rule(replace(BASE, battery_pct=12.0))
    assert ruling is not None
    assert ruling.kind is OverrideKind.CHARGE
    assert ruling.station_id == "far"


def test_a_critical_vehicle_already_going_to_charge_is_left_alone() -> None:
    assert rule(replace(BASE, battery_pct=12.0, charging_or_going_to_charge=True)) is None


def test_a_critical_vehicle_landed_on_a_pad_charges_there_without_flying() -> None:
    ruling = rule(replace(BASE, battery_pct=2.0, airborne=False, at_station=True, east_m=100.0))
    assert ruling is not None
    assert ruling.kind is OverrideKind.CHARGE


def test_a_critical_vehicle_landed_in_the_field_is_not_sent_flying() -> None:
    ruling = rule(replace(BASE, battery_pct=2.0, airborne=False, at_station=False, east_m=500.0))
    assert ruling is not None
    assert ruling.kind is OverrideKind.OUT_OF_SERVICE
    assert "landed away from a station" in ruling.reason


def test_lost_link_releases_and_repeated_failures_take_it_out_of_service() -> None:
    lost = rule(replace(BASE, link_up=False))
    assert lost is not None
    assert lost.kind is OverrideKind.RELEASE
    failing = rule(replace(BASE, consecutive_failures=3))
    assert failing is not None
    assert failing.kind is OverrideKind.OUT_OF_SERVICE


def test_unanswered_commands_back_off_before_they_take_a_vehicle_out_of_service() -> None:
    def ruled(timeouts: int) -> Override | None:
        facts = replace(BASE, consecutive_timeouts=timeouts)
        return safety_override(
            facts, STATIONS, battery_critical_pct=15.0, failures_out_of_service=3, timeouts_out_of_service=8
        )

    assert ruled(7) is None  # 3 was the limit for any failure: packet loss took vehicles out
    out = ruled(8)
    assert out is not None
    assert out.kind is OverrideKind.OUT_OF_SERVICE
    assert "8 commands or uploads unanswered" in out.reason
    assert [retry_backoff_s(n, 5.0) for n in (1, 2, 3, 4, 5, 6, 9)] == [5, 10, 20, 40, 60, 60, 60]


@pytest.mark.parametrize(
    ("err", "transient"),
    [
        (CommandTimeout(400, 4, 0.5), True),
        (CommandTemporarilyRejected(400, mavlink2.MAV_RESULT_TEMPORARILY_REJECTED), True),
        (MissionTimeout("upload"), True),
        (MissionTransferError("upload", mavlink2.MAV_MISSION_ERROR, 0, "accepted before the end"), True),
        (CommandDenied(400, mavlink2.MAV_RESULT_DENIED), False),
        (CommandUnsupported(400, mavlink2.MAV_RESULT_UNSUPPORTED), False),
        (MissionTransferError("upload", mavlink2.MAV_MISSION_NO_SPACE), False),
        (MissionTransferError("upload", mavlink2.MAV_MISSION_INVALID_SEQUENCE), False),
    ],
)
def test_refusals_and_unanswered_commands_are_told_apart(err: BridgeError, transient: bool) -> None:
    assert is_transient(err) is transient


# ---- reach and silence (what PX4's own failsafe would otherwise do) ----


def test_a_vehicle_whose_way_home_nears_the_return_threshold_is_sent_there_now() -> None:
    # 40 % now, but the best pad would be reached with 8 %: within 2 points of PX4's 7 %.
    v = replace(BASE, battery_pct=40.0, arrival_pct=8.0, arrival_station_id="far", failsafe_critical_pct=7.0)
    ruling = rule(v)
    assert ruling is not None
    assert ruling.kind is OverrideKind.CHARGE
    assert ruling.station_id == "far"  # the station it reaches with the most left, not the nearest
    assert "would reach far with 8 %" in ruling.reason
    assert rule(replace(v, arrival_pct=12.0)) is None  # enough margin: the policy decides
    # The vehicle's own threshold counts: one that returns at 12 % is sent home at 14 % on arrival.
    assert rule(replace(v, arrival_pct=14.0, failsafe_critical_pct=12.0)) is not None


def test_a_silent_battery_in_the_air_sends_the_vehicle_to_charge_and_not_on_the_ground() -> None:
    v = replace(BASE, battery_stale=True, arrival_pct=60.0, arrival_station_id="near")
    ruling = rule(v)
    assert ruling is not None
    assert ruling.kind is OverrideKind.CHARGE
    assert "silent" in ruling.reason
    assert rule(replace(v, airborne=False)) is None  # on the ground: not dispatchable, nothing to fly


def test_a_vehicle_going_to_charge_beyond_its_reach_is_sent_to_a_better_station() -> None:
    going = replace(
        BASE,
        charging_or_going_to_charge=True,
        charge_station_id="near",
        charge_arrival_pct=6.0,
        arrival_station_id="far",
        arrival_pct=11.0,
    )
    ruling = rule(going)
    assert ruling is not None
    assert ruling.station_id == "far"
    # Not for a point or two: the policy's station stays.
    assert rule(replace(going, arrival_pct=7.0)) is None
    # Nor when its own station is safely within reach.
    assert rule(replace(going, charge_arrival_pct=20.0, arrival_pct=30.0)) is None


def test_arrival_soc_counts_the_costlier_speed_the_landing_and_the_margin() -> None:
    import numpy as np

    from mock_vehicle.scenarios import generate
    from policies.estimates import spec_costs
    from scheduler.supervisor import arrival_soc

    spec = generate("baseline", 1, 0).fleet.spec
    c = spec_costs(spec)
    cap_wh = spec.battery.capacity_wh
    left = arrival_soc(0.5, 0.0, 0.0, np.array([0.0, 3000.0]), np.array([0.0, 0.0]), c, cap_wh, 0.0, 0.0, 1.0)
    assert left[0] == pytest.approx(0.5 - c.landing_j / (cap_wh * 3600.0))
    cruise_j = 3000.0 / c.cruise_airspeed_m_s * c.cruise_w
    fast_j = 3000.0 / c.max_airspeed_m_s * c.max_w
    assert left[1] == pytest.approx(0.5 - (max(cruise_j, fast_j) + c.landing_j) / (cap_wh * 3600.0))
    margin = arrival_soc(0.5, 0.0, 0.0, np.array([3000.0]), np.array([0.0]), c, cap_wh, 0.0, 0.0, 1.2)
    assert margin[0] < left[1]
    # A leg the wind makes unflyable is -inf, never chosen.
    blown = arrival_soc(0.5, 0.0, 0.0, np.array([3000.0]), np.array([0.0]), c, cap_wh, -60.0, 0.0, 1.0)
    assert blown[0] == -np.inf


def test_a_vehicle_whose_system_id_is_in_conflict_is_put_out_of_service() -> None:
    ruling = rule(replace(BASE, conflict="a second source address 10.0.0.2:14550"))
    assert ruling is not None
    assert ruling.kind is OverrideKind.OUT_OF_SERVICE
    assert "conflict" in ruling.reason
