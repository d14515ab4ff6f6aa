"""What the bridge knows of a vehicle: a current-state record and a stream of events."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import weakref
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any


class LandedState(StrEnum):
    UNKNOWN = "unknown"
    ON_GROUND = "on_ground"
    IN_AIR = "in_air"
    TAKING_OFF = "taking_off"
    LANDING = "landing"


LANDED_FROM_MAVLINK = {
    0: LandedState.UNKNOWN,
    1: LandedState.ON_GROUND,
    2: LandedState.IN_AIR,
    3: LandedState.TAKING_OFF,
    4: LandedState.LANDING,
}


@dataclass(frozen=True)
class VehicleState:
    """The newest state of one vehicle, replaced whole on every update (safe to keep a reference).
    `nan` means not reported yet."""

    system_id: int
    lat_deg: float = math.nan
    lon_deg: float = math.nan
    alt_amsl_m: float = math.nan
    rel_alt_m: float = math.nan
    vel_north_m_s: float = math.nan
    vel_east_m_s: float = math.nan
    vel_down_m_s: float = math.nan
    heading_deg: float = math.nan
    armed: bool = False
    mode: str = "UNKNOWN"  # PX4 mode name, e.g. AUTO.MISSION
    custom_mode: int = 0
    system_status: int = 0
    landed_state: LandedState = LandedState.UNKNOWN
    battery_remaining_pct: float = math.nan
    battery_voltage_v: float = math.nan
    battery_current_a: float = math.nan
    battery_charge_state: int = 0
    gps_fix_type: int = 0
    mission_seq: int = -1
    mission_total: int = 0
    mission_state: int = 0
    healthy: bool = False  # sensors present are healthy
    armable: bool = False  # PREARM_CHECK healthy
    home_lat_deg: float = math.nan
    home_lon_deg: float = math.nan
    home_alt_amsl_m: float = math.nan
    # PX4's wind estimate (WIND_COV): the velocity of the air, towards north and east.
    wind_north_m_s: float = math.nan
    wind_east_m_s: float = math.nan
    wind_var_horiz_m2_s2: float = math.nan
    last_heard_s: float = 0.0  # monotonic clock
    # When each group of fields was last reported (monotonic clock; NaN: never). A reading is
    # only as good as its age: the daemon's staleness rules (scheduler/freshness.py) read these.
    position_at_s: float = math.nan  # GLOBAL_POSITION_INT: lat/lon/alt, velocities, heading
    position_boot_ms: int = -1  # that report's own time (the autopilot's clock, time_boot_ms)
    battery_at_s: float = math.nan  # BATTERY_STATUS (or SYS_STATUS until one is seen)
    landed_at_s: float = math.nan  # EXTENDED_SYS_STATE: landed_state
    mission_at_s: float = math.nan  # MISSION_CURRENT
    heartbeat_at_s: float = math.nan  # HEARTBEAT: armed, mode
    link_up: bool = True
    # The autopilot's clock (time_boot_ms of GLOBAL_POSITION_INT and SYSTEM_TIME), and how many
    # times it went back since the link first heard the vehicle: a reboot, however quick.
    time_boot_ms: int = -1
    boot_count: int = 0
    # Why this system id seems to be two vehicles (a second source address, two clocks, an
    # impossible position jump; docs/bridge.md); None while it is one. Nothing is sent to a
    # vehicle in conflict; it stays until `Vehicle.clear_conflict()`.
    conflict: str | None = None

    @property
    def in_air(self) -> bool:
        return self.landed_state in (LandedState.IN_AIR, LandedState.TAKING_OFF, LandedState.LANDING)

    def evolve(self, **changes: Any) -> VehicleState:
        """A copy with `changes` (as `dataclasses.replace`, at a tenth of its cost: the
        receive path makes one per telemetry message)."""
        if not changes.keys() <= _STATE_FIELDS:
            raise TypeError(f"VehicleState has no field {sorted(changes.keys() - _STATE_FIELDS)}")
        new = object.__new__(VehicleState)
        # One merged dict set in one go: filling the new instance's own dict key by key is
        # three times slower (frozen: its __setattr__ refuses, so object's is used).
        object.__setattr__(new, "__dict__", self.__dict__ | changes)
        return new


_STATE_FIELDS = frozenset(f.name for f in dataclasses.fields(VehicleState))


class EventKind(StrEnum):
    ARMED = "armed"
    DISARMED = "disarmed"
    MODE_CHANGED = "mode_changed"
    IN_AIR = "in_air"
    LANDED = "landed"
    MISSION_ITEM_REACHED = "mission_item_reached"
    MISSION_COMPLETE = "mission_complete"
    BATTERY_LOW = "battery_low"
    BATTERY_CRITICAL = "battery_critical"
    LINK_LOST = "link_lost"
    LINK_REGAINED = "link_regained"
    STATUSTEXT = "statustext"
    REBOOTED = "rebooted"  # time_boot_ms went back
    CONFLICT = "conflict"  # a second source for this system id (text: the reason)
    CONFLICT_CLEARED = "conflict_cleared"  # Vehicle.clear_conflict()


@dataclass(frozen=True)
class VehicleEvent:
    kind: EventKind
    system_id: int
    time_s: float  # monotonic clock
    seq: int | None = None  # mission item
    mode: str | None = None
    text: str | None = None
    severity: int | None = None


@dataclass
class Subscription:
    """One consumer's bounded queue: when it is full the oldest event goes, and is counted."""

    queue: asyncio.Queue[VehicleEvent] = field(default_factory=lambda: asyncio.Queue(maxsize=256))
    dropped: int = 0

    def offer(self, event: VehicleEvent) -> None:
        if self.queue.full():
            self.queue.get_nowait()
            self.dropped += 1
        self.queue.put_nowait(event)


class EventHub:
    def __init__(self) -> None:
        self._subs: list[Subscription] = []

    def publish(self, event: VehicleEvent) -> None:
        for sub in self._subs:
            sub.offer(event)

    def stream(self, maxsize: int = 256) -> AsyncIterator[VehicleEvent]:
        """Subscribe now (not at the first `__anext__`), so that events published between
        this call and the first read are kept; unsubscribed when the iterator is closed or
        garbage-collected, even if it was never started."""
        sub = Subscription(asyncio.Queue(maxsize=maxsize))
        self._subs.append(sub)
        events = self._drain(sub)
        weakref.finalize(events, self._unsubscribe, sub)
        return events

    async def _drain(self, sub: Subscription) -> AsyncIterator[VehicleEvent]:
        try:
            while True:
                yield await sub.queue.get()
        finally:
            self._unsubscribe(sub)

    def _unsubscribe(self, sub: Subscription) -> None:
        self._subs = [s for s in self._subs if s is not sub]

    @property
    def subscribers(self) -> int:
        return len(self._subs)

    @property
    def dropped(self) -> int:
        return sum(s.dropped for s in self._subs)
