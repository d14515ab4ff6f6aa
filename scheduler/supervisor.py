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
- a vehicle whose commands or uploads keep failing is put out of service: after
  `failures_out_of_service` refusals in a row (the vehicle answered no), or after
  `timeouts_out_of_service` unanswered ones in a row (no ack: on a lossy link that is
  packet loss more often than a broken vehicle, so the daemon backs off and retries
  first — `retry_backoff_s`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.errors import (
    BridgeError,
    CommandTemporarilyRejected,
    CommandTimeout,
    MissionTransferError,
)

MAX_RETRY_BACKOFF_S = 60.0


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
    consecutive_failures: int  # refused (the vehicle answered, not ACCEPTED)
    at_station: bool = False  # landed on a station's pad
    consecutive_timeouts: int = 0  # unanswered (no ack, or a transfer the link broke)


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
    timeouts_out_of_service: int | None = None,
) -> Override | None:
    """The supervisor's ruling for one vehicle, or None to let the policy decide."""
    if not v.in_service:
        return None
    if v.consecutive_failures >= failures_out_of_service:
        return Override(
            OverrideKind.OUT_OF_SERVICE, f"{v.consecutive_failures} commands or uploads refused in a row"
        )
    if timeouts_out_of_service is not None and v.consecutive_timeouts >= timeouts_out_of_service:
        return Override(
            OverrideKind.OUT_OF_SERVICE,
            f"{v.consecutive_timeouts} commands or uploads unanswered in a row",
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


def is_transient(err: BridgeError) -> bool:
    """A failure worth retrying after a pause: no ack (a lost packet), "try again later", or a
    mission transfer broken off (timeout, or the generic error PX4 answers to an upload that
    lost its order). A refusal (denied, unsupported, invalid, no space) is not."""
    if isinstance(err, CommandTimeout | CommandTemporarilyRejected):
        return True
    if isinstance(err, MissionTransferError):
        broken_off = (mavlink2.MAV_MISSION_ERROR, mavlink2.MAV_MISSION_OPERATION_CANCELLED)
        return err.code is None or err.code in broken_off
    return False


def retry_backoff_s(consecutive_timeouts: int, base_s: float) -> float:
    """How long a vehicle is left alone after its n-th unanswered command in a row:
    base, 2 × base, 4 × base … up to a minute."""
    return min(MAX_RETRY_BACKOFF_S, base_s * 2.0 ** max(0, consecutive_timeouts - 1))
