"""Episode metrics (paper §4.1.2) and their aggregation over seeds."""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields

from policies.interface import VehicleStatus
from policies.sim.records import TaskRT, TaskState, VehicleRT


@dataclass(frozen=True)
class EpisodeMetrics:
    """What one episode achieved.

    - `makespan_s`: the latest time at which any vehicle finished its last
      completed task (paper: M = max_i t_i^end); 0 when nothing was completed.
    - `completion_rate`: tasks whose service ended by their deadline / all tasks.
    - `energy_wh`: chemical energy drawn from all batteries in flight (losses included).
    - `distance_m`: the ground track all vehicles flew (horizontal legs; what a routing
      benchmark's distance counts). Results written before it existed read it as 0.0.
    - `failure_rate`: tasks aborted by a constraint violation (battery
      depletion, a deadline breached while assigned) / all tasks.
    - `vehicles_lost`: vehicles lost to the fleet, crashed or stranded: those whose battery
      emptied in the air plus `vehicles_stranded`.
    - `vehicles_stranded`: vehicles down away from every station (PX4's battery failsafe
      landed them in the field, or a landed service left them there) with a charge below
      the arming floor (BAT_LOW_THR): they can neither charge nor take off again. Counted
      in `vehicles_lost` too. Results written before it existed read it as 0.
    - `tasks_expired`: tasks nobody took before their deadline passed.
    - `wall_s`: the episode's wall time; `decide_cpu_s`: CPU time of the simulating thread
      inside the policy's `decide()` over the episode (`time.thread_time`, so another
      process's load barely moves it; a clairvoyant plan made before the episode is not in
      it). Both are timings: they differ between two runs of the same episode
      (`TIMING_FIELDS`). Results written before `decide_cpu_s` existed read it as 0.0.
    """

    makespan_s: float
    completion_rate: float
    energy_wh: float
    failure_rate: float
    vehicles_lost: int
    tasks_total: int
    tasks_completed: int
    tasks_failed: int
    tasks_expired: int
    decisions: int
    decision_epochs: int
    invalid_actions: int
    charges: int
    end_time_s: float
    wall_s: float
    decide_cpu_s: float = 0.0
    distance_m: float = 0.0
    vehicles_stranded: int = 0

    def as_dict(self) -> dict[str, float | int]:
        return asdict(self)


# The fields that measure the machine, not the episode.
TIMING_FIELDS = ("wall_s", "decide_cpu_s")


@dataclass(frozen=True)
class MeanStd:
    mean: float
    std: float


def aggregate(runs: Sequence[EpisodeMetrics]) -> dict[str, MeanStd]:
    """Mean and sample standard deviation of every metric over several episodes."""
    if not runs:
        raise ValueError("no episodes to aggregate")
    out: dict[str, MeanStd] = {}
    for f in fields(EpisodeMetrics):
        values = [float(getattr(r, f.name)) for r in runs]
        std = statistics.stdev(values) if len(values) > 1 else 0.0
        out[f.name] = MeanStd(statistics.fmean(values), 0.0 if math.isnan(std) else std)
    return out


def episode_metrics(
    tasks: Sequence[TaskRT],
    vehicles: Sequence[VehicleRT],
    decisions: int,
    decision_epochs: int,
    invalid_actions: int,
    decide_cpu_s: float,
    end_time_s: float,
    wall_s: float,
) -> EpisodeMetrics:
    """An episode's metrics from the world's tasks and vehicles at its end, and its counters."""
    n = len(tasks)
    completed = sum(1 for t in tasks if t.state is TaskState.COMPLETED)
    failed = sum(1 for t in tasks if t.state is TaskState.FAILED)
    expired = sum(1 for t in tasks if t.state is TaskState.EXPIRED)
    return EpisodeMetrics(
        makespan_s=max((v.last_done_s for v in vehicles), default=0.0),
        completion_rate=completed / n if n else 1.0,
        energy_wh=sum(v.energy_wh for v in vehicles),
        distance_m=sum(v.distance_m for v in vehicles),
        failure_rate=failed / n if n else 0.0,
        vehicles_lost=sum(1 for v in vehicles if v.status is VehicleStatus.LOST),
        vehicles_stranded=sum(1 for v in vehicles if v.stranded),
        tasks_total=n,
        tasks_completed=completed,
        tasks_failed=failed,
        tasks_expired=expired,
        decisions=decisions,
        decision_epochs=decision_epochs,
        invalid_actions=invalid_actions,
        charges=sum(v.charge_count for v in vehicles),
        end_time_s=end_time_s,
        wall_s=wall_s,
        decide_cpu_s=decide_cpu_s,
    )
