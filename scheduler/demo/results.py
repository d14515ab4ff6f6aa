"""The demo's result: its metrics (as the simulator's `EpisodeMetrics` where they apply), the fast
simulator's for the same scenario, seed and policy, `metrics.json` and the summary table."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from rich.markup import escape
from rich.table import Table

from mock_vehicle.scenarios.model import Scenario
from policies.micro import CountingMicro
from policies.registry import load as load_policy
from policies.sim import EpisodeMetrics, EventSimulator
from scheduler.demo.live_view import DemoInfo
from scheduler.demo.recorder import Recorder
from scheduler.micro_exec import MicroStats


@dataclass(frozen=True)
class DemoMetrics:
    """What the demo's episode achieved; the fields named as in `EpisodeMetrics` mean the same.

    - `makespan_s`: episode time of the last completion (0 when nothing was completed).
    - `completion_rate`, `failure_rate`: completed, failed (a deadline passed while a vehicle
      held the task) over all the scenario's tasks.
    - `energy_wh`: drawn from all batteries, losses included (the vehicles' own accounting).
    - `vehicles_lost`: vehicles lost to the fleet: crashed, or stranded (`vehicles_stranded`),
      as the simulator's `EpisodeMetrics.vehicles_lost` counts them.
    - `vehicles_stranded`: vehicles down (landed, disarmed) away from every station with a
      charge below their arming floor `BAT_LOW_THR` at the end: they can never leave by
      themselves (`mock_vehicle.px4.flight_record`, the vehicles' own record).
    - `tasks_open`: tasks not terminal when the demo ended (the horizon passed, or Ctrl-C).
    - `end_time_s`: episode time at the end; `wall_s`: wall seconds of the episode.
    - `micro_decisions`: the micro level's choices at leg checkpoints, by action (eco, cruise,
      fast, hover, divert; all 0 for a policy without one, greedy); `speed_commands`: the
      DO_CHANGE_SPEED commands they sent, by level; `micro_pauses`, `micro_diverts`: hovers
      flown (mission paused and continued) and diverts to charge.
    """

    makespan_s: float
    completion_rate: float
    energy_wh: float
    failure_rate: float
    vehicles_lost: int
    vehicles_stranded: int
    tasks_total: int
    tasks_completed: int
    tasks_failed: int
    tasks_expired: int
    tasks_rejected: int
    tasks_cancelled: int
    tasks_open: int
    decisions: int
    charges: int
    end_time_s: float
    wall_s: float
    micro_decisions: dict[str, int] = field(default_factory=lambda: MicroStats().decisions)
    speed_commands: dict[str, int] = field(default_factory=lambda: MicroStats().speed_commands)
    micro_pauses: int = 0
    micro_diverts: int = 0

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def demo_metrics(
    recorder: Recorder,
    *,
    energy_wh: float,
    vehicles_crashed: int,
    vehicles_stranded: int,
    end_time_s: float,
    wall_s: float,
    micro: MicroStats | None = None,
) -> DemoMetrics:
    """The demo's metrics; `micro`: the daemon's micro level figures (None: it had none).
    `vehicles_crashed` and `vehicles_stranded` are the vehicles' ground truth at the end."""
    micro = micro if micro is not None else MicroStats()
    counts = recorder.counts()
    total = len(recorder.tasks)
    completions = [r.completed_t for r in recorder.tasks.values() if r.completed_t is not None]
    return DemoMetrics(
        makespan_s=max(completions, default=0.0),
        completion_rate=counts["completed"] / total if total else 0.0,
        energy_wh=energy_wh,
        failure_rate=counts["failed"] / total if total else 0.0,
        vehicles_lost=vehicles_crashed + vehicles_stranded,
        vehicles_stranded=vehicles_stranded,
        tasks_total=total,
        tasks_completed=counts["completed"],
        tasks_failed=counts["failed"],
        tasks_expired=counts["expired"],
        tasks_rejected=counts["rejected"],
        tasks_cancelled=counts["cancelled"],
        tasks_open=sum(1 for r in recorder.tasks.values() if not r.terminal),
        decisions=recorder.decisions,
        charges=recorder.charges,
        end_time_s=end_time_s,
        wall_s=wall_s,
        micro_decisions=dict(micro.decisions),
        speed_commands=dict(micro.speed_commands),
        micro_pauses=micro.pauses,
        micro_diverts=micro.diverts,
    )


@dataclass(frozen=True)
class SimRun:
    """The fast simulator's episode, and its micro level's choices at checkpoints by action."""

    metrics: EpisodeMetrics
    micro_decisions: dict[str, int]


def fast_simulator(scenario: Scenario, policy: str, seed: int) -> SimRun:
    """The event-driven simulator's episode for the same scenario, policy and seed."""
    sim = EventSimulator(scenario, load_policy(policy), seed)
    counting = CountingMicro(sim.micro) if sim.micro is not None else None
    sim.micro = counting  # the world's checkpoints only, not the policy's own leg-start choice
    metrics = sim.run()
    return SimRun(metrics, dict(counting.counts) if counting is not None else MicroStats().decisions)


def _plain(value: Any) -> Any:
    """numpy scalars (the simulator returns some) as plain JSON numbers."""
    return value.item() if hasattr(value, "item") else value


def metrics_document(
    info: DemoInfo,
    metrics: DemoMetrics,
    sim: EpisodeMetrics,
    *,
    interrupted: bool,
    finished_by: str,
    loop_lag_s: Mapping[str, float] | None = None,
    sim_micro_decisions: Mapping[str, int] | None = None,
) -> dict[str, Any]:
    """The content of metrics.json. `loop_lag_s`: how late the demo's event loop woke (p50,
    p99, max wall seconds), the first thing to look at when the demo and the simulator differ."""
    return {
        "scenario": info.scenario,
        "n": info.n,
        "seed": info.seed,
        "speedup": info.speedup,
        "policy": info.policy,
        "broker": info.broker,
        "interrupted": interrupted,
        "finished_by": finished_by,
        **metrics.as_dict(),
        "loop_lag_s": dict(loop_lag_s or {}),
        "fast_sim_completion_rate": _plain(sim.completion_rate),
        "fast_simulator": {k: _plain(v) for k, v in sim.as_dict().items()},
        "fast_simulator_micro_decisions": dict(sim_micro_decisions or MicroStats().decisions),
    }


def write_metrics(path: Path, document: dict[str, Any]) -> None:
    path.write_text(json.dumps(document, indent=2, allow_nan=False) + "\n", encoding="utf-8")


def _kinds(counts: Mapping[str, int]) -> str:
    """`12 (eco 3, cruise 9)`: the total and the kinds that occurred."""
    parts = ", ".join(f"{k} {n}" for k, n in counts.items() if n)
    return f"{sum(counts.values())} ({parts})" if parts else "0"


def summary_table(
    info: DemoInfo,
    metrics: DemoMetrics,
    sim: EpisodeMetrics,
    sim_micro_decisions: Mapping[str, int] | None = None,
) -> Table:
    table = Table(title=f"uavsched demo · {escape(info.title)}", title_justify="left")
    table.add_column("metric")
    table.add_column("demo (MAVLink + MQTT)", justify="right")
    table.add_column("fast simulator", justify="right")
    rows = [
        ("completion rate", f"{metrics.completion_rate:.1%}", f"{sim.completion_rate:.1%}"),
        ("failure rate", f"{metrics.failure_rate:.1%}", f"{sim.failure_rate:.1%}"),
        ("tasks completed / total", f"{metrics.tasks_completed} / {metrics.tasks_total}",
         f"{sim.tasks_completed} / {sim.tasks_total}"),
        ("tasks failed / expired", f"{metrics.tasks_failed} / {metrics.tasks_expired}",
         f"{sim.tasks_failed} / {sim.tasks_expired}"),
        ("energy", f"{metrics.energy_wh:.0f} Wh", f"{sim.energy_wh:.0f} Wh"),
        ("makespan", f"{metrics.makespan_s / 60.0:.1f} min", f"{sim.makespan_s / 60.0:.1f} min"),
        ("vehicles lost", str(metrics.vehicles_lost), str(sim.vehicles_lost)),
        ("of them stranded", str(metrics.vehicles_stranded), str(sim.vehicles_stranded)),
        ("charges", str(metrics.charges), str(sim.charges)),
        ("decisions", str(metrics.decisions), str(sim.decisions)),
        ("micro decisions", _kinds(metrics.micro_decisions), _kinds(sim_micro_decisions or {})),
        ("speed commands", _kinds(metrics.speed_commands), "-"),
        ("mission time", f"{metrics.end_time_s / 60.0:.1f} min", f"{sim.end_time_s / 60.0:.1f} min"),
        ("wall time", f"{metrics.wall_s:.1f} s", f"{sim.wall_s * 1000.0:.0f} ms"),
    ]  # fmt: skip
    if metrics.tasks_open:
        rows.insert(4, ("tasks still open", str(metrics.tasks_open), "0"))
    for row in rows:
        table.add_row(*row)
    return table
