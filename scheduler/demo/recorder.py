"""What the demo saw: every task's life, every vehicle's telemetry and track, the event log.

Three sources, each the one a real deployment would have:

- MQTT (the daemon's public API, `docs/mqtt-api.md`): task statuses, scheduling decisions,
  vehicle service states. Subscribed before the daemon starts, so no status is missed.
- MAVLink telemetry as the daemon receives it (`mavlink_bridge.VehicleState`: position,
  mode, battery, landed state, link), sampled by `sample()` about ten times a wall second;
  the tracks on the map are these positions.
- The vehicles' own reports (`MockVehicle`'s event lines, as PX4 would say them in a
  STATUSTEXT): charging on a pad, battery warnings, crashes. Charging is taken from here and
  not from BATTERY_STATUS, which comes once a wall second, 100 mission seconds at 100×.

Everything that changes becomes a `DemoEvent`, kept in order for `events.jsonl` and handed to
the listeners (the plain log lines of a non-terminal run).
"""

from __future__ import annotations

import json
import logging
import math
import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any, Final

from pydantic import ValidationError

from mavlink_bridge.state import VehicleState
from mock_vehicle.geo import GeoOrigin
from mock_vehicle.scenarios.model import Scenario, Task
from scheduler.bus import MqttBus
from scheduler.demo.clock import EpisodeClock
from scheduler.mqtt_api import DecisionMsg, TaskStatusMsg, Topics, VehicleStateMsg

log = logging.getLogger(__name__)

PENDING: Final = "pending"  # not released yet
SUBMITTED: Final = "submitted"  # sent, no answer yet
TERMINAL_STATES: Final = frozenset({"completed", "failed", "expired", "cancelled", "rejected"})
STATE_ORDER: Final = (
    PENDING,
    SUBMITTED,
    "accepted",
    "assigned",
    "in_progress",
    "completed",
    "failed",
    "expired",
    "cancelled",
    "rejected",
)


class Phase(StrEnum):
    """What a vehicle is doing, for the timeline."""

    FLYING = "flying"
    SERVING = "serving"
    CHARGING = "charging"
    WAITING = "waiting"  # on the ground, not charging: landed, or queued for a pad


@dataclass(frozen=True)
class DemoEvent:
    """One line of `events.jsonl`: mission time (episode seconds), kind, ids, details."""

    t: float
    kind: str
    vehicle: str | None = None
    task: str | None = None
    station: str | None = None
    details: Mapping[str, Any] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        return {
            "mission_s": round(self.t, 3),
            "kind": self.kind,
            "vehicle": self.vehicle,
            "task": self.task,
            "station": self.station,
            "details": {k: _json_value(v) for k, v in self.details.items()},
        }


def _json_value(value: Any) -> Any:
    """NaN (a battery not reported yet) is not JSON: null instead."""
    return None if isinstance(value, float) and not math.isfinite(value) else value


@dataclass
class TaskRecord:
    task: Task
    state: str = PENDING
    vehicle: str | None = None
    reason: str | None = None
    since_t: float = 0.0
    """Episode time of the last state change."""
    completed_t: float | None = None

    @property
    def id(self) -> str:
        return self.task.id

    @property
    def terminal(self) -> bool:
        return self.state in TERMINAL_STATES


@dataclass(frozen=True)
class TrackPoint:
    t: float
    east_m: float
    north_m: float
    alt_m: float


@dataclass
class VehicleRecord:
    id: str
    state_of_health: float
    mode: str = "UNKNOWN"
    soc_pct: float = math.nan
    in_air: bool = False
    link_up: bool = True
    heard: bool = False
    east_m: float = math.nan
    north_m: float = math.nan
    charging: bool = False
    station: str | None = None
    """The station it reported being at (cleared when it arms)."""
    in_service: bool = True
    service_reason: str | None = None
    crashed: bool = False
    last_decision: DecisionMsg | None = None
    track: list[TrackPoint] = field(default_factory=list)
    phases: list[tuple[float, Phase]] = field(default_factory=list)
    """(episode time, phase) at every change of phase."""
    _last_state: VehicleState | None = None

    @property
    def phase(self) -> Phase | None:
        return self.phases[-1][1] if self.phases else None


EventListener = Callable[[DemoEvent], None]

_STATION_REPORT = re.compile(r"^(at station|charging on|charged on) (\S+)$")
_BATTERY_REPORT = re.compile(r"^battery (low|critical|emergency)$")


class Recorder:
    """Collects the episode. Call `subscribe(bus)` before entering the bus, `start`… as it runs."""

    def __init__(
        self,
        scenario: Scenario,
        topics: Topics,
        clock: EpisodeClock,
        *,
        listeners: Iterable[EventListener] = (),
    ) -> None:
        self.scenario = scenario
        self.topics = topics
        self.clock = clock
        self.geo = GeoOrigin(scenario.origin.lat_deg, scenario.origin.lon_deg, scenario.origin.alt_m)
        self.tasks: dict[str, TaskRecord] = {t.id: TaskRecord(t) for t in scenario.tasks}
        self.vehicles: dict[str, VehicleRecord] = {
            v.id: VehicleRecord(v.id, v.state_of_health) for v in scenario.fleet.vehicles
        }
        self.events: list[DemoEvent] = []
        self.listeners = list(listeners)
        self.decisions = 0
        self.charges = 0
        self.bad_messages = 0
        self.finished = False

    # ---- events ---------------------------------------------------------------------------------

    def emit(self, event: DemoEvent) -> None:
        if self.finished:
            return  # what comes in while everything shuts down is not part of the episode
        self.events.append(event)
        for listener in self.listeners:
            try:
                listener(event)
            except Exception:  # a broken view must not stop the recording
                log.exception("demo event listener %r failed", listener)

    def finish(self, t: float, finished_by: str) -> None:
        """The last event: nothing is recorded after it."""
        self.emit(DemoEvent(t, "demo_finished", details={"finished_by": finished_by}))
        self.finished = True

    def write_events(self, path: Path) -> None:
        """One JSON object per line, in mission-time order. Events arrive a little out of order:
        MQTT payloads carry the daemon's time of the change, the others are stamped on arrival."""
        with path.open("w", encoding="utf-8") as f:
            for event in sorted(self.events, key=lambda e: e.t):
                f.write(json.dumps(event.as_json(), ensure_ascii=False, allow_nan=False) + "\n")

    # ---- MQTT -------------------------------------------------------------------------------------

    def subscribe(self, bus: MqttBus) -> None:
        bus.subscribe(self.topics.status_filter, self._on_status)
        bus.subscribe(self.topics.events, self._on_decision)
        bus.subscribe(self.topics.vehicle_state_filter, self._on_vehicle_state)

    async def _on_status(self, topic: str, payload: bytes) -> None:
        if self.finished:
            return
        try:
            msg = TaskStatusMsg.model_validate_json(payload)
        except ValidationError:
            self.bad_messages += 1
            log.warning("ignoring an invalid task status on %s", topic)
            return
        record = self.tasks.get(msg.id)
        if record is None:
            return  # not one of ours
        if record.state == msg.state and record.vehicle == msg.vehicle:
            return  # a repeat (answer to a resubmit)
        if record.terminal:
            return
        t = self.clock.of_mission(msg.mission_s)
        record.state, record.vehicle, record.reason, record.since_t = msg.state, msg.vehicle, msg.reason, t
        if msg.state == "completed":
            record.completed_t = t
        details: dict[str, Any] = {"state": msg.state}
        if msg.reason:
            details["reason"] = msg.reason
        self.emit(DemoEvent(t, "task_status", msg.vehicle, msg.id, None, details))

    async def _on_decision(self, topic: str, payload: bytes) -> None:
        if self.finished:
            return
        try:
            msg = DecisionMsg.model_validate_json(payload)
        except ValidationError:
            self.bad_messages += 1
            log.warning("ignoring an invalid decision on %s", topic)
            return
        self.decisions += 1
        vehicle = self.vehicles.get(msg.vehicle)
        if vehicle is not None:
            vehicle.last_decision = msg
        details: dict[str, Any] = {"action": msg.action}
        if msg.reason:
            details["reason"] = msg.reason
        t = self.clock.of_mission(msg.mission_s)
        self.emit(DemoEvent(t, "decision", msg.vehicle, msg.task, msg.station, details))

    async def _on_vehicle_state(self, topic: str, payload: bytes) -> None:
        if self.finished:
            return
        try:
            msg = VehicleStateMsg.model_validate_json(payload)
        except ValidationError:
            self.bad_messages += 1
            log.warning("ignoring an invalid vehicle state on %s", topic)
            return
        vehicle = self.vehicles.get(msg.id)
        if vehicle is None or (vehicle.in_service == msg.in_service and vehicle.service_reason == msg.reason):
            return
        vehicle.in_service, vehicle.service_reason = msg.in_service, msg.reason
        details: dict[str, Any] = {"in_service": msg.in_service}
        if msg.reason:
            details["reason"] = msg.reason
        self.emit(DemoEvent(self.clock.now(), "vehicle_service", msg.id, msg.task, None, details))

    # ---- the feeder -------------------------------------------------------------------------------

    def on_submitted(self, task_id: str) -> None:
        if self.finished:
            return
        record = self.tasks.get(task_id)
        if record is None or record.state != PENDING:
            return
        t = self.clock.now()
        record.state, record.since_t = SUBMITTED, t
        task = record.task
        details = {"deadline_s": task.deadline_s, "service_s": task.service_s, "priority": task.priority}
        self.emit(DemoEvent(t, "task_submitted", None, task_id, None, details))

    # ---- the vehicles' own reports ----------------------------------------------------------------

    def on_report(self, name: str, text: str) -> None:
        if self.finished:
            return
        vehicle = self.vehicles.get(name)
        if vehicle is None:
            return
        t = self.clock.now()
        station_match = _STATION_REPORT.match(text)
        battery_match = _BATTERY_REPORT.match(text)
        if station_match is not None:
            what, station = station_match.groups()
            vehicle.station = station
            if what == "at station":
                self.emit(DemoEvent(t, "at_station", name, None, station, {"soc_pct": vehicle.soc_pct}))
            elif what == "charging on":
                vehicle.charging = True
                self.charges += 1
                self.emit(DemoEvent(t, "charging_started", name, None, station, {"soc_pct": vehicle.soc_pct}))
            else:
                self._charging_over(vehicle, t, "charged")
        elif text == "armed":
            self._charging_over(vehicle, t, "left the pad")
            vehicle.station = None
        elif battery_match is not None:
            self.emit(DemoEvent(t, "battery_warning", name, None, None, {"level": battery_match.group(1)}))
        elif text.startswith("crashed"):
            vehicle.crashed = True
            self._charging_over(vehicle, t, "crashed")
            self.emit(DemoEvent(t, "vehicle_crashed", name, None, None, {"why": text.partition(": ")[2]}))
        elif not text.startswith("mode "):  # modes come from telemetry, as the daemon sees them
            self.emit(DemoEvent(t, "vehicle_report", name, None, None, {"text": text}))
        self._update_phase(vehicle, t)

    def _charging_over(self, vehicle: VehicleRecord, t: float, why: str) -> None:
        if not vehicle.charging:
            return
        vehicle.charging = False
        details = {"soc_pct": vehicle.soc_pct, "why": why}
        self.emit(DemoEvent(t, "charging_finished", vehicle.id, None, vehicle.station, details))

    # ---- telemetry --------------------------------------------------------------------------------

    def sample(self, states: Mapping[str, VehicleState | None]) -> None:
        """Take in the daemon's newest telemetry of each vehicle (a new object on every update)."""
        if self.finished:
            return
        t = self.clock.now()
        for vid, state in states.items():
            vehicle = self.vehicles.get(vid)
            if vehicle is None or state is None or state is vehicle._last_state:
                continue
            vehicle._last_state = state
            vehicle.heard = True
            if not math.isnan(state.battery_remaining_pct):
                vehicle.soc_pct = state.battery_remaining_pct
            if state.mode != vehicle.mode:
                if self.clock.started:
                    self.emit(
                        DemoEvent(
                            t, "vehicle_mode", vid, None, None, {"mode": state.mode, "was": vehicle.mode}
                        )
                    )
                vehicle.mode = state.mode
            if state.in_air != vehicle.in_air:
                vehicle.in_air = state.in_air
                self.emit(DemoEvent(t, "took_off" if state.in_air else "landed", vid, None, None, {}))
            if state.link_up != vehicle.link_up:
                vehicle.link_up = state.link_up
                self.emit(
                    DemoEvent(t, "link_regained" if state.link_up else "link_lost", vid, None, None, {})
                )
            if not math.isnan(state.lat_deg):
                east, north, _ = self.geo.to_local(state.lat_deg, state.lon_deg)
                vehicle.east_m, vehicle.north_m = east, north
                alt = 0.0 if math.isnan(state.rel_alt_m) else state.rel_alt_m
                if self.clock.started:
                    vehicle.track.append(TrackPoint(t, east, north, alt))
            self._update_phase(vehicle, t)

    def _update_phase(self, vehicle: VehicleRecord, t: float) -> None:
        if not self.clock.started:
            return
        if vehicle.charging and not vehicle.in_air:
            phase = Phase.CHARGING
        elif vehicle.in_air:
            phase = Phase.SERVING if self.serving(vehicle.id) is not None else Phase.FLYING
        else:
            phase = Phase.WAITING
        if vehicle.phase is not phase:
            vehicle.phases.append((t, phase))

    def refresh_phases(self) -> None:
        """Re-derive every vehicle's phase (task states change between telemetry samples)."""
        t = self.clock.now()
        for vehicle in self.vehicles.values():
            self._update_phase(vehicle, t)

    # ---- queries ----------------------------------------------------------------------------------

    def current_task(self, vehicle_id: str) -> TaskRecord | None:
        """The task the vehicle holds (assigned or in progress), if any."""
        for record in self.tasks.values():
            if record.vehicle == vehicle_id and record.state in ("assigned", "in_progress"):
                return record
        return None

    def serving(self, vehicle_id: str) -> TaskRecord | None:
        record = self.current_task(vehicle_id)
        return record if record is not None and record.state == "in_progress" else None

    def counts(self) -> dict[str, int]:
        """Tasks per state, in lifecycle order (every state listed, zeros included)."""
        out = dict.fromkeys(STATE_ORDER, 0)
        for record in self.tasks.values():
            out[record.state] = out.get(record.state, 0) + 1
        return out

    def all_terminal(self) -> bool:
        return all(r.terminal for r in self.tasks.values())

    def recent_tasks(self, k: int) -> list[TaskRecord]:
        """The `k` tasks that changed last, newest first (pending ones left out)."""
        moved = [r for r in self.tasks.values() if r.state != PENDING]
        return sorted(moved, key=lambda r: r.since_t, reverse=True)[:k]
