"""The safety supervisor: rules that stand outside the policy and override it.

Pure functions over what the daemon knows, so they are tested on their own:
- a vehicle at or below the critical battery level that is not already going
  to charge is sent to the nearest station with a free pad (the nearest
  station when all are full), whatever the policy said, and its task is
  released for the others — unless it sits landed away from every station
  (PX4's own failsafe put it down in the field): taking off on a critical
  pack would risk a crash, so it is put out of service for recovery by hand;
- a vehicle whose link is lost has its task released and is not commanded
  until it is back;
- a vehicle whose commands or uploads keep failing is put out of service.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum


class OverrideKind(StrEnum):
    CHARGE = "charge"  # go to `station_id` and charge
    RELEASE = "release"  # drop the task, stop commanding (link lost)
    OUT_OF_SERVICE = "out_of_service"


@dataclass(frozen=True)
class Override:
    kind: OverrideKind
    reason: str
    station_id: str | None = None


@dataclass(frozen=True)
class VehicleFacts:
    """What the supervisor looks at for one vehicle."""

    id: str
    link_up: bool
    in_service: bool
    airborne: bool
    battery_pct: float
    east_m: float
    north_m: float
    charging_or_going_to_charge: bool
    consecutive_failures: int
    at_station: bool = False  # landed on a station's pad


@dataclass(frozen=True)
class StationFacts:
    id: str
    east_m: float
    north_m: float
    pads_free: int


def nearest_station(v: VehicleFacts, stations: Sequence[StationFacts]) -> StationFacts | None:
    """The nearest station with a free pad, or the nearest of all when none is free."""
    if not stations:
        return None

    def dist(s: StationFacts) -> float:
        return math.hypot(s.east_m - v.east_m, s.north_m - v.north_m)

    free = [s for s in stations if s.pads_free > 0]
    return min(free or list(stations), key=dist)


def safety_override(
    v: VehicleFacts,
    stations: Sequence[StationFacts],
    *,
    battery_critical_pct: float,
    failures_out_of_service: int,
) -> Override | None:
    """The supervisor's ruling for one vehicle, or None to let the policy decide."""
    if not v.in_service:
        return None
    if v.consecutive_failures >= failures_out_of_service:
        return Override(
            OverrideKind.OUT_OF_SERVICE, f"{v.consecutive_failures} commands or uploads failed in a row"
        )
    if not v.link_up:
        return Override(OverrideKind.RELEASE, "link lost")
    if (
        not math.isnan(v.battery_pct)
        and v.battery_pct <= battery_critical_pct
        and not v.charging_or_going_to_charge
    ):
        if not v.airborne and not v.at_station:
            return Override(
                OverrideKind.OUT_OF_SERVICE,
                f"landed away from a station with a critical battery ({v.battery_pct:.0f} %): "
                "recover it by hand",
            )
        station = nearest_station(v, stations)
        if station is not None:
            return Override(
                OverrideKind.CHARGE, f"battery critical ({v.battery_pct:.0f} %)", station_id=station.id
            )
    return None
