"""What the demo shows while it runs: a rich live view on a terminal, log lines otherwise.

`LiveView` is a rich renderable built afresh from the `Recorder` at every refresh: the header
(scenario, mission clock against the horizon), one row per vehicle (mode, battery, state of
health, task, what it is doing), the tasks by state with the latest changes, and the totals.
The runner refreshes it from its own loop (no rich refresh thread reading the recorder while
the loop writes it).

`PlainLog` is the same story for a pipe or a file: one line per notable event (task state
changes, vehicle mode changes, charging, warnings), written to a rich `Console`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import PurePath
from typing import Final

from rich.console import Console, Group, RenderableType
from rich.markup import escape
from rich.panel import Panel
from rich.progress_bar import ProgressBar
from rich.table import Table
from rich.text import Text

from scheduler.demo.recorder import PENDING, STATE_ORDER, DemoEvent, Recorder, TaskRecord, VehicleRecord

RECENT_TASKS: Final = 6
STATE_STYLE: Final = {
    PENDING: "dim",
    "submitted": "dim",
    "accepted": "cyan",
    "assigned": "blue",
    "in_progress": "bold blue",
    "completed": "green",
    "failed": "red",
    "expired": "yellow",
    "cancelled": "magenta",
    "rejected": "magenta",
}


@dataclass(frozen=True)
class DemoInfo:
    """The run's identity, for headers and titles."""

    scenario: str
    n: int
    seed: int
    policy: str
    speedup: float
    broker: str
    horizon_s: float

    @property
    def policy_label(self) -> str:
        """The policy as titles show it: a checkpoint by its directory's name, not its whole path."""
        return PurePath(self.policy).name if ("/" in self.policy or "\\" in self.policy) else self.policy

    @property
    def title(self) -> str:
        return f"{self.scenario} · N={self.n} · seed {self.seed} · {self.policy_label}"


def clock_text(seconds: float) -> str:
    """Mission time as m:ss or h:mm:ss."""
    seconds = max(0.0, seconds)
    h, rest = divmod(int(seconds), 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


def _distance_km(vehicle: VehicleRecord, east_m: float, north_m: float) -> str:
    if math.isnan(vehicle.east_m):
        return "?"
    return f"{math.hypot(east_m - vehicle.east_m, north_m - vehicle.north_m) / 1000.0:.1f} km"


def doing(recorder: Recorder, vehicle: VehicleRecord, now: float) -> str:
    """One phrase: what the vehicle is doing and what comes next."""
    if vehicle.crashed:
        return "crashed"
    if not vehicle.link_up:
        return "link lost"
    if not vehicle.heard:
        return "not heard yet"
    if not vehicle.in_service:
        return f"out of service ({vehicle.service_reason or '?'})"
    if vehicle.charging:
        return f"charging on {vehicle.station or '?'}"
    held = recorder.current_task(vehicle.id)
    if held is not None:
        task = held.task
        if held.state == "in_progress":
            left = task.service_s - (now - held.since_t)
            return f"serving {task.id}, {max(0.0, left):.0f} s left"
        due = task.deadline_s - now
        return f"→ {task.id}, {_distance_km(vehicle, task.east_m, task.north_m)}, due in {due:.0f} s"
    decision = vehicle.last_decision
    if decision is not None and decision.action == "charge" and decision.station is not None:
        station = next((s for s in recorder.scenario.stations if s.id == decision.station), None)
        if station is not None:
            if vehicle.in_air:
                return f"→ {station.id} to charge, {_distance_km(vehicle, station.east_m, station.north_m)}"
            if vehicle.station == station.id:
                return f"waiting for a pad on {station.id}"
    if vehicle.in_air:
        return "holding"
    return f"landed on {vehicle.station}" if vehicle.station else "landed"


def _battery(vehicle: VehicleRecord) -> Text:
    pct = vehicle.soc_pct
    if math.isnan(pct):
        return Text("–", style="dim")
    style = "green" if pct > 50 else "yellow" if pct > 25 else "bold red"
    filled = round(max(0.0, min(100.0, pct)) / 20.0)
    return Text.assemble(("█" * filled, style), ("░" * (5 - filled), "dim"), f" {pct:3.0f} %")


class LiveView:
    """The rich renderable of the running demo."""

    def __init__(
        self, recorder: Recorder, info: DemoInfo, energy_wh: Callable[[], float], started_wall_s: float
    ) -> None:
        self.recorder = recorder
        self.info = info
        self.energy_wh = energy_wh
        self.started_wall_s = started_wall_s

    def __rich__(self) -> RenderableType:
        now = self.recorder.clock.now()
        return Group(self._header(now), self._vehicles(now), self._tasks(), self._totals())

    def _header(self, now: float) -> RenderableType:
        info = self.info
        grid = Table.grid(padding=(0, 2), expand=True)
        grid.add_column(no_wrap=True)
        grid.add_column(ratio=1)
        grid.add_column(no_wrap=True, justify="right")
        grid.add_row(
            Text.assemble(("uavsched demo  ", "bold"), info.title),
            Text(""),
            Text(f"{info.speedup:g}× real time · broker {info.broker}", style="dim"),
        )
        grid.add_row(
            Text.assemble(("mission clock ", "bold"), (clock_text(now), "bold cyan")),
            ProgressBar(total=info.horizon_s, completed=min(now, info.horizon_s)),
            Text(
                f"horizon {clock_text(info.horizon_s)} · wall {time.monotonic() - self.started_wall_s:.1f} s",
                style="dim",
            ),
        )
        return grid

    def _vehicles(self, now: float) -> RenderableType:
        table = Table(title="vehicles", title_justify="left", expand=True, pad_edge=False)
        table.add_column("id", no_wrap=True)
        table.add_column("mode", no_wrap=True)
        table.add_column("battery", no_wrap=True)
        table.add_column("SoH", justify="right", no_wrap=True)
        table.add_column("task", no_wrap=True)
        table.add_column("doing", ratio=1)
        for vehicle in self.recorder.vehicles.values():
            held = self.recorder.current_task(vehicle.id)
            table.add_row(
                escape(vehicle.id),
                escape(vehicle.mode),
                _battery(vehicle),
                f"{vehicle.state_of_health:.2f}",
                escape(held.id) if held is not None else "",
                escape(doing(self.recorder, vehicle, now)),
            )
        return table

    def _tasks(self) -> RenderableType:
        counts = Table(title="tasks by state", title_justify="left", show_header=False, pad_edge=False)
        counts.add_column("state")
        counts.add_column("n", justify="right")
        for state, n in self.recorder.counts().items():
            if n or state in STATE_ORDER[:8]:
                counts.add_row(Text(state, style=STATE_STYLE.get(state, "")), str(n))
        recent = Table(title="latest changes", title_justify="left", expand=True, pad_edge=False)
        recent.add_column("at", no_wrap=True)
        recent.add_column("task", no_wrap=True)
        recent.add_column("state", no_wrap=True)
        recent.add_column("vehicle", no_wrap=True)
        recent.add_column("reason", ratio=1)
        for record in self.recorder.recent_tasks(RECENT_TASKS):
            recent.add_row(*_recent_row(record))
        grid = Table.grid(padding=(0, 2), expand=True)
        grid.add_column()
        grid.add_column(ratio=1)
        grid.add_row(counts, recent)
        return grid

    def _totals(self) -> RenderableType:
        counts = self.recorder.counts()
        total = len(self.recorder.tasks)
        done = counts["completed"]
        text = (f"completed {done}/{total} ({done / total:.0%})" if total else "no tasks") + (
            f" · failed {counts['failed']} · expired {counts['expired']}"
            f" · energy {self.energy_wh():.0f} Wh · {self.recorder.decisions} decisions"
            f" · {self.recorder.charges} charges"
        )
        return Panel(Text(text), title="totals", title_align="left", expand=True)


def _recent_row(record: TaskRecord) -> tuple[str, Text, Text, str, str]:
    return (
        clock_text(record.since_t),
        Text(record.id),
        Text(record.state, style=STATE_STYLE.get(record.state, "")),
        escape(record.vehicle or ""),
        escape(record.reason or ""),
    )


# ---- plain lines -------------------------------------------------------------------------------


def event_line(event: DemoEvent) -> str | None:
    """The log line of a notable event, or None for the others (they are in events.jsonl)."""
    d = event.details
    who = event.vehicle or ""
    match event.kind:
        case "task_status":
            line = f"task {event.task} {d.get('state')}"
            if event.vehicle:
                line += f" ({event.vehicle})"
            if d.get("reason"):
                line += f": {d['reason']}"
        case "vehicle_mode":
            line = f"{who} mode {d.get('mode')}"
        case "took_off" | "landed":
            line = f"{who} {event.kind.replace('_', ' ')}"
        case "charging_started":
            line = f"{who} charging on {event.station}{_pct(' from ', d.get('soc_pct'))}"
        case "charging_finished":
            line = f"{who} done charging on {event.station}{_pct(' at ', d.get('soc_pct'))} ({d.get('why')})"
        case "decision" if d.get("action") == "charge":
            line = f"{who} sent to charge on {event.station} ({d.get('reason')})"
        case "battery_warning":
            line = f"{who} battery {d.get('level')}"
        case "vehicle_crashed":
            line = f"{who} CRASHED: {d.get('why')}"
        case "link_lost" | "link_regained":
            line = f"{who} {event.kind.replace('_', ' ')}"
        case "vehicle_service":
            line = f"{who} {'back in service' if d.get('in_service') else 'out of service'}"
            if d.get("reason"):
                line += f": {d['reason']}"
        case _:
            return None
    return f"[{clock_text(event.t)}] {line}"


def _pct(prefix: str, value: object) -> str:
    """`prefix` and the percentage, or nothing while the battery has not been reported yet."""
    return f"{prefix}{value:.0f} %" if isinstance(value, float) and not math.isnan(value) else ""


class PlainLog:
    """Writes `event_line` of each notable event to `console` (no markup, no highlighting)."""

    def __init__(self, console: Console) -> None:
        self.console = console

    def __call__(self, event: DemoEvent) -> None:
        line = event_line(event)
        if line is not None:
            self.console.print(line, markup=False, highlight=False, soft_wrap=True)
