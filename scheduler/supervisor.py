"""The safety supervisor: rules that stand outside the policy and override it.

Pure functions over what the daemon knows, so they are tested on their own:
- a vehicle at or below the critical battery level that is not already going
  to charge is sent to the nearest station with a free pad (the nearest
  station when all are full), whatever the policy said, and its task is
  released for the others — unless it sits landed away from every station
  (PX4's own failsafe put it down in the field): taking off on a critical
  pack would risk a crash, so it is put out of service for recovery by hand;
- a vehicle in the air that is not going to charge is sent to its best station now
  (task released) when its estimated charge on arrival there (`arrival_soc`, the way
  flown at the costlier of the cruise and the fast speed the micro level may pick, in the
  mean wind, landing included, with a margin on the energy) falls within a margin of the
  vehicle's own critical threshold (PX4's BAT_CRIT_THR, read from the vehicle): PX4 would
  otherwise return it to its launch point or land it wherever it is, short of any pad;
- a vehicle flying to charge at a station it would reach within that margin of its critical
  threshold is sent to the station it reaches with the most left, when that is clearly more;
- a vehicle in the air whose battery has been silent longer than the freshness bound
  (scheduler/freshness.py) is sent to its best station: its charge can no longer be told;
- a vehicle whose system id is in conflict (two airframes answer to it: mavlink_bridge
  refuses to command it) is put out of service, its task released;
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

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.errors import (
    BridgeError,
    CommandTemporarilyRejected,
    CommandTimeout,
    MissionTransferError,
)
from mock_vehicle.physics.leg import J_PER_WH
from policies.estimates import SpecCosts, leg_durations_s
from policies.interface import FloatArray

MAX_RETRY_BACKOFF_S = 60.0
# A vehicle on its way to charge is sent to another station only for this much more on arrival.
REROUTE_GAIN_PCT = 2.0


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
    battery_stale: bool = False  # the battery reading is older than the freshness bound
    # The estimated charge (%) on arrival at the station it reaches with the most left, and
    # that station; NaN / None when not known (on the ground, or no station).
    arrival_pct: float = math.nan
    arrival_station_id: str | None = None
    failsafe_critical_pct: float = 7.0  # the vehicle's own BAT_CRIT_THR, in %
    # On a charge job: its station, and the estimated charge on arrival there (%).
    charge_station_id: str | None = None
    charge_arrival_pct: float = math.nan
    # Two sources speak for its system id (mavlink_bridge: VehicleState.conflict), the reason.
    conflict: str | None = None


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
    reach_margin_pct: float = 2.0,
) -> Override | None:
    """The supervisor's ruling for one vehicle, or None to let the policy decide."""
    if not v.in_service:
        return None
    if v.conflict is not None:
        return Override(
            OverrideKind.OUT_OF_SERVICE,
            f"its system id is in conflict ({v.conflict}): nothing is sent to either vehicle; "
            "remove the duplicate and restart the daemon",
        )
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
        station = _station_by_id(stations, v.arrival_station_id) or nearest_station(v, stations)
        if station is not None:
            return Override(
                OverrideKind.CHARGE, f"battery critical ({v.battery_pct:.0f} %)", station_id=station.id
            )
    return _reach_override(v, stations, reach_margin_pct)


def _reach_override(v: VehicleFacts, stations: Sequence[StationFacts], margin_pct: float) -> Override | None:
    """In the air and not going to charge: home now when the battery went silent, or when the
    charge on arrival at the best station nears the vehicle's own critical threshold."""
    if not v.airborne:
        return None
    if v.charging_or_going_to_charge:
        return _reroute(v, stations, margin_pct)
    station = _station_by_id(stations, v.arrival_station_id) or nearest_station(v, stations)
    if station is None:
        return None
    if v.battery_stale:
        return Override(OverrideKind.CHARGE, "battery reading silent in the air", station_id=station.id)
    if not math.isnan(v.arrival_pct) and v.arrival_pct <= v.failsafe_critical_pct + margin_pct:
        return Override(
            OverrideKind.CHARGE,
            f"would reach {station.id} with {v.arrival_pct:.0f} % (the vehicle returns at "
            f"{v.failsafe_critical_pct:.0f} %)",
            station_id=station.id,
        )
    return None


def _reroute(v: VehicleFacts, stations: Sequence[StationFacts], margin_pct: float) -> Override | None:
    """A vehicle flying to charge at a station it would reach near its critical threshold goes
    to the one it reaches with the most left, when that is clearly better (`REROUTE_GAIN_PCT`)."""
    best = _station_by_id(stations, v.arrival_station_id)
    if (
        best is None
        or v.charge_station_id is None
        or best.id == v.charge_station_id
        or math.isnan(v.charge_arrival_pct)
        or v.charge_arrival_pct > v.failsafe_critical_pct + margin_pct
        or v.arrival_pct < v.charge_arrival_pct + REROUTE_GAIN_PCT
    ):
        return None
    return Override(
        OverrideKind.CHARGE,
        f"would reach {v.charge_station_id} with {v.charge_arrival_pct:.0f} %, {best.id} with "
        f"{v.arrival_pct:.0f} % (the vehicle returns at {v.failsafe_critical_pct:.0f} %)",
        station_id=best.id,
    )


def _station_by_id(stations: Sequence[StationFacts], station_id: str | None) -> StationFacts | None:
    return next((s for s in stations if s.id == station_id), None) if station_id is not None else None


def arrival_soc(
    soc: float,
    east_m: float,
    north_m: float,
    station_east_m: FloatArray,
    station_north_m: FloatArray,
    costs: SpecCosts,
    capacity_wh: float,
    wind_east_m_s: float,
    wind_north_m_s: float,
    energy_margin: float,
) -> FloatArray:
    """The charge (0–1) left on landing at each station from (east, north) at cruise altitude:
    the leg at the costlier of the cruise and the fast airspeed (the micro level may fly
    either) in the mean wind, plus the landing, the energy times `energy_margin`. -inf where
    the wind makes a leg unflyable."""
    origin_e, origin_n = np.array([east_m]), np.array([north_m])
    worst_j = np.zeros(len(station_east_m))
    for airspeed, power_w in (
        (costs.cruise_airspeed_m_s, costs.cruise_w),
        (costs.max_airspeed_m_s, costs.max_w),
    ):
        dur_s, _ = leg_durations_s(
            origin_e, origin_n, station_east_m, station_north_m, airspeed, wind_east_m_s, wind_north_m_s
        )
        worst_j = np.maximum(worst_j, dur_s * power_w)
    energy_j = (worst_j + costs.landing_j) * energy_margin
    return np.where(np.isfinite(energy_j), soc - energy_j / (capacity_wh * J_PER_WH), -np.inf)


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
