"""What one mock vehicle actually flew: the ground truth a test checks a scheduler against.

The vehicle appends as it flies (`MockVehicle.record`); nothing is ever changed
or removed, so another thread may read it while the vehicle flies (the
queries copy the list they scan first) and after the fleet has stopped. Times
are mission (simulated) seconds, positions the scenario's local frame (east,
north, up above the ground at the origin, metres).

- `missions`: every mission plan the vehicle accepted (an upload, or a clear:
  no items), with its items as the vehicle flies them;
- `track`: a sample at least every `TRACK_INTERVAL_S` of mission time, and on
  every change of mode, armed or airborne, and when a mission item's hold
  begins and ends (so a stay at a waypoint is measured to its edges);
- `landings`: every touchdown, with the station under the vehicle if any;
- `crashes`: every crash (the vehicle is silent after one).

`stranded` is the state a scheduler must never leave a vehicle in: down (on
the ground, disarmed) away from every station, with a charge below its arming
floor `BAT_LOW_THR`. The mock refuses to arm it, and no station will charge
it where it is, so it can never leave by itself. A crashed vehicle is lost
too, but is counted apart (`crashed`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

TRACK_INTERVAL_S = 1.0  # mission seconds between two track samples, at most


class MissionItemFlown(NamedTuple):
    """One mission item: its MAV_CMD and, for items with a position, where it sends the vehicle.

    `up_m` is the altitude above home the item asks for (NaN: keep the current one), `east_m`
    and `north_m` are NaN for items without a position; `hold_s` is the hold (waypoint, loiter
    time) or delay, 0 for the others."""

    command: int
    east_m: float
    north_m: float
    up_m: float
    hold_s: float


class MissionReceived(NamedTuple):
    at_s: float
    items: tuple[MissionItemFlown, ...]


class TrackPoint(NamedTuple):
    at_s: float
    east_m: float
    north_m: float
    up_m: float
    soc: float
    airborne: bool
    armed: bool
    mode: str  # the PX4 mode's name (Px4Mode.name: HOLD, MISSION, RTL, LAND…)


class Landing(NamedTuple):
    at_s: float
    east_m: float
    north_m: float
    soc: float
    station_id: str | None  # the station it came down on (within its radius), if any


class Crash(NamedTuple):
    at_s: float
    east_m: float
    north_m: float
    up_m: float
    soc: float
    why: str


@dataclass(frozen=True)
class GroundState:
    """Where a vehicle on the ground is, as its record needs it for `stranded`."""

    station_id: str | None
    arming_floor_soc: float  # BAT_LOW_THR when it was last on the ground


@dataclass
class FlightRecord:
    """Append-only log of one vehicle's flight (module docstring)."""

    system_id: int
    name: str
    missions: list[MissionReceived] = field(default_factory=list)
    track: list[TrackPoint] = field(default_factory=list)
    landings: list[Landing] = field(default_factory=list)
    crashes: list[Crash] = field(default_factory=list)
    ground: GroundState | None = None  # None until the vehicle reports it (while it flies: stale)

    # ---- written by the vehicle ----

    def sample(self, point: TrackPoint) -> None:
        """The vehicle samples at least every TRACK_INTERVAL_S and on every change."""
        self.track.append(point)

    # ---- queries (any thread) ----

    @property
    def crashed(self) -> bool:
        return bool(self.crashes)

    @property
    def last(self) -> TrackPoint | None:
        track = self.track
        return track[-1] if track else None

    @property
    def stranded(self) -> bool:
        """Down and disarmed away from every station, below the arming floor (module docstring)."""
        last, ground = self.last, self.ground
        if self.crashed or last is None or ground is None:
            return False
        if last.airborne or last.armed or ground.station_id is not None:
            return False
        return last.soc < ground.arming_floor_soc

    def time_within_s(
        self, east_m: float, north_m: float, radius_m: float, *, airborne: bool = True
    ) -> float:
        """The longest continuous stay within radius_m of (east_m, north_m), in mission seconds
        (from its first sample inside to its last: at most one sample interval short at an edge
        that is not a hold's). With `airborne` only samples in the air count."""
        best = 0.0
        start: float | None = None
        for p in list(self.track):
            inside = math.hypot(p.east_m - east_m, p.north_m - north_m) <= radius_m and (
                p.airborne or not airborne
            )
            if inside:
                if start is None:
                    start = p.at_s
                best = max(best, p.at_s - start)
            else:
                start = None
        return best

    def visited(self, east_m: float, north_m: float, radius_m: float) -> bool:
        """Whether any track sample lies within radius_m (a pass quicker than the sampling may be
        missed; a stay is not)."""
        return any(math.hypot(p.east_m - east_m, p.north_m - north_m) <= radius_m for p in list(self.track))
