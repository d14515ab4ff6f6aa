"""The demo's two pictures: `map.png` (where everything was) and `timeline.png` (who did what when).

matplotlib through its object API and the Agg canvas only: no pyplot, no global backend
switch, so drawing works without a display and does not change the backend of a program (or
a test session) that imports this module.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle

from mock_vehicle.scenarios.model import Scenario
from scheduler.demo.recorder import Phase, Recorder

DPI: Final = 120
OUTCOME_STYLE: Final = {
    # state: (label, marker, colour, size)
    "completed": ("completed", "o", "#2ca02c", 46),
    "failed": ("failed", "X", "#d62728", 70),
    "expired": ("expired", "v", "#ff9f1c", 56),
    "open": ("not finished", "o", "#b0b0b0", 30),
}
PHASE_COLOUR: Final = {
    Phase.FLYING: "#4c78a8",
    Phase.SERVING: "#2ca02c",
    Phase.CHARGING: "#ff9f1c",
    Phase.WAITING: "#d9d9d9",
}
PHASE_LABEL: Final = {
    Phase.FLYING: "flying",
    Phase.SERVING: "serving a task",
    Phase.CHARGING: "charging",
    Phase.WAITING: "waiting / landed",
}


@dataclass(frozen=True)
class PlotTitle:
    scenario: str
    n: int
    seed: int
    policy: str
    completion_rate: float
    completed: int
    total: int
    sim_completion_rate: float | None

    def text(self) -> str:
        head = f"{self.scenario} · N={self.n} · seed {self.seed} · {self.policy}"
        tail = f"completion {self.completion_rate:.0%} ({self.completed}/{self.total})"
        if self.sim_completion_rate is not None:
            tail += f" · fast simulator {self.sim_completion_rate:.0%}"
        return f"{head}\n{tail}"


def _outcome(state: str) -> str:
    return state if state in ("completed", "failed", "expired") else "open"


def _save(fig: Figure, path: Path) -> None:
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=DPI)


def draw_map(recorder: Recorder, title: PlotTitle, path: Path) -> None:
    """The area, the stations, the tasks by outcome, and each vehicle's flown track."""
    scenario = recorder.scenario
    width, height = scenario.area.width_m, scenario.area.height_m
    fig = Figure(figsize=(10.0, 8.0), layout="constrained")
    ax = fig.add_subplot()
    ax.add_patch(Rectangle((0.0, 0.0), width, height, fill=False, edgecolor="#888888", linewidth=1.0))
    ax.set_facecolor("#fbfbf8")

    vehicle_handles = _draw_tracks(ax, recorder)

    outcome_handles = []
    for outcome, (label, marker, colour, size) in OUTCOME_STYLE.items():
        tasks = [r.task for r in recorder.tasks.values() if _outcome(r.state) == outcome]
        handle = Line2D(
            [],
            [],
            linestyle="",
            marker=marker,
            color=colour,
            markersize=math.sqrt(size),
            markeredgecolor="black",
            markeredgewidth=0.5,
            label=f"task {label} ({len(tasks)})",
        )
        outcome_handles.append(handle)
        if tasks:
            ax.scatter(
                [t.east_m for t in tasks],
                [t.north_m for t in tasks],
                marker=marker,
                s=size,
                c=colour,
                edgecolors="black",
                linewidths=0.5,
                zorder=4,
            )

    for station in scenario.stations:
        ax.scatter([station.east_m], [station.north_m], marker="s", s=150, c="black", zorder=5)
        pads = f"{station.pads} pad{'s' if station.pads != 1 else ''}"
        ax.annotate(
            f"{station.id} ({pads})",
            (station.east_m, station.north_m),
            xytext=(8, 8),
            textcoords="offset points",
            fontsize=9,
            zorder=6,
            bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": "none", "alpha": 0.8},
        )
    station_handle = Line2D(
        [], [], linestyle="", marker="s", color="black", markersize=9, label="charging station"
    )

    _draw_wind(ax, scenario)

    margin = 0.03 * max(width, height)
    ax.set_xlim(-margin, width + margin)
    ax.set_ylim(-margin, height + margin)
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.grid(True, color="#e6e6e6", linewidth=0.6)
    ax.set_title(title.text(), fontsize=11)
    ax.legend(
        handles=[station_handle, *outcome_handles, *vehicle_handles],
        loc="upper left",
        bbox_to_anchor=(1.01, 1.0),
        fontsize=9,
        frameon=False,
        title="legend",
    )
    _save(fig, path)


def _vehicle_colours(n: int) -> list[tuple[float, float, float, float]]:
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


def _draw_tracks(ax: Axes, recorder: Recorder) -> list[Line2D]:
    handles = []
    vehicles = list(recorder.vehicles.values())
    for vehicle, colour in zip(vehicles, _vehicle_colours(len(vehicles)), strict=True):
        points = vehicle.track
        km = sum(
            math.hypot(b.east_m - a.east_m, b.north_m - a.north_m) for a, b in itertools.pairwise(points)
        )
        label = f"{vehicle.id} track ({km / 1000.0:.1f} km)"
        if points:
            ax.plot(
                [p.east_m for p in points],
                [p.north_m for p in points],
                color=colour,
                linewidth=1.3,
                alpha=0.8,
                zorder=3,
                solid_capstyle="round",
            )
        handles.append(Line2D([], [], color=colour, linewidth=2.0, label=label))
    return handles


def _draw_wind(ax: Axes, scenario: Scenario) -> None:
    wind = scenario.wind
    speed = math.hypot(wind.mean_east_m_s, wind.mean_north_m_s)
    if speed < 0.1:
        return
    width, height = scenario.area.width_m, scenario.area.height_m
    length = 0.08 * max(width, height)
    x0, y0 = 0.1 * width, 0.1 * height
    dx, dy = length * wind.mean_east_m_s / speed, length * wind.mean_north_m_s / speed
    ax.annotate(
        "",
        xy=(x0 + dx / 2, y0 + dy / 2),
        xytext=(x0 - dx / 2, y0 - dy / 2),
        arrowprops={"arrowstyle": "-|>", "color": "#555555", "lw": 1.8},
        zorder=6,
    )
    ax.annotate(
        f"wind {speed:.1f} m/s\ngusts σ {wind.gust_std_m_s:g} m/s",
        (x0, y0 - 0.07 * height),
        ha="center",
        va="top",
        fontsize=8,
        color="#555555",
        zorder=6,
    )


def phase_spans(phases: Sequence[tuple[float, Phase]], end_t: float) -> list[tuple[Phase, float, float]]:
    """(phase, start, duration) for each stretch of one phase, the last one ending at `end_t`."""
    spans = []
    for (t, phase), nxt in zip(phases, [*phases[1:], (end_t, None)], strict=True):
        stop = max(t, min(nxt[0], end_t))
        if stop > t:
            spans.append((phase, t, stop - t))
    return spans


def draw_timeline(recorder: Recorder, title: PlotTitle, end_t: float, path: Path) -> None:
    """One row per vehicle, coloured by phase; ticks where its tasks were completed or failed."""
    vehicles = list(recorder.vehicles.values())
    fig = Figure(figsize=(11.0, 1.6 + 0.55 * len(vehicles)), layout="constrained")
    ax = fig.add_subplot()
    minutes = 60.0
    for row, vehicle in enumerate(vehicles):
        spans = phase_spans(vehicle.phases, end_t)
        for phase in Phase:
            bars = [(start / minutes, length / minutes) for p, start, length in spans if p is phase]
            if bars:
                ax.broken_barh(bars, (row - 0.35, 0.7), facecolors=PHASE_COLOUR[phase], edgecolor="none")
        done = [r.completed_t for r in recorder.tasks.values() if r.vehicle == vehicle.id and r.completed_t]
        failed = [
            r.since_t for r in recorder.tasks.values() if r.vehicle == vehicle.id and r.state == "failed"
        ]
        if done:
            ax.scatter(
                [t / minutes for t in done], [row + 0.45] * len(done), marker="v", s=22, c="#1b5e20", zorder=4
            )
        if failed:
            ax.scatter(
                [t / minutes for t in failed],
                [row + 0.45] * len(failed),
                marker="x",
                s=26,
                c="#d62728",
                zorder=4,
            )
    ax.set_yticks(range(len(vehicles)), [v.id for v in vehicles])
    ax.set_ylim(len(vehicles) - 0.4, -0.6)
    ax.set_xlim(0.0, 1.01 * max(end_t, 1.0) / minutes)  # room for a marker at the very end
    ax.set_xlabel("mission time (min)")
    ax.set_ylabel("vehicle")
    ax.grid(True, axis="x", color="#e6e6e6", linewidth=0.6)
    ax.set_axisbelow(True)
    ax.set_title(title.text(), fontsize=11)
    handles: list[Patch | Line2D] = [Patch(facecolor=PHASE_COLOUR[p], label=PHASE_LABEL[p]) for p in Phase]
    handles.append(Line2D([], [], linestyle="", marker="v", color="#1b5e20", label="task completed"))
    handles.append(Line2D([], [], linestyle="", marker="x", color="#d62728", label="task failed"))
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=9, frameon=False)
    _save(fig, path)
