"""The safety supervisor's rulings, one rule at a time."""

from __future__ import annotations

from dataclasses import replace

from scheduler.supervisor import Override, OverrideKind, StationFacts, VehicleFacts, safety_override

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
