"""What PX4's battery failsafe changes in the simulator: each episode played without it and with it.

    .venv/bin/python experiments/failsafe_effect.py \
        [--policies distilled:micro=pretrained greedy ortools] \
        [--scenarios multi_constraint temporal baseline] [--n 5 10] [--seeds 1000-1019] \
        [--workers 1] [--out reports/failsafe/results.json] [--table reports/failsafe/table.md]

Every (policy, scenario, N, seed) is played twice in the event engine, with the same
seed: `failsafe=None` (the simulator before PX4's failsafe, no arming floor, no
stranding) and the default (`BatteryFailsafe.px4_default()`). The table gives, per
policy, scenario and N: the episodes whose metrics changed (timings aside), the returns
home and the landings in place the failsafe started, the vehicles stranded and crashed,
the invalid actions (a take-off refused below the arming floor counts), and the mean
completion rate and energy without and with it. A second table lists the episodes that
changed and, for each action of the failsafe, where the vehicle was: the step it was
flying (a charge flight's final descent, a task leg, …), its altitude, its distance to the
nearest station and to home. `--out` keeps every episode's metrics.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import statistics
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from mock_vehicle.physics.failsafe import BatteryFailsafe, FailsafeResponse
from mock_vehicle.scenarios import generate
from mock_vehicle.scenarios.model import Scenario
from policies.interface import Policy
from policies.registry import DEFAULT_POLICY, load
from policies.sim.event_sim import EventSimulator
from policies.sim.metrics import TIMING_FIELDS
from policies.sim.world import PX4_FAILSAFE, StepKind, VehicleRT


@dataclass(frozen=True)
class Job:
    policy: str
    scenario: str
    n: int
    seed: int


class _Recording(EventSimulator):
    """The event engine, noting where each vehicle was when the failsafe acted."""

    def __init__(
        self, scenario: Scenario, policy: Policy, seed: int, failsafe: BatteryFailsafe | None
    ) -> None:
        super().__init__(scenario, policy, seed, failsafe=failsafe)
        self.actions: list[dict[str, Any]] = []

    def battery_failsafe(self, v: VehicleRT, t: float, response: FailsafeResponse) -> None:
        step = v.step
        if step is not None and step.kind is StepKind.VERTICAL and step.vertical_speed_m_s < 0:
            on = "charge landing" if any(s.kind is StepKind.CHARGE for s in v.plan) else "landing"
        elif step is not None and step.kind is StepKind.CRUISE:
            charging = any(s.kind is StepKind.CHARGE for s in v.plan)
            on = "task leg" if v.task >= 0 else "charge leg" if charging else "leg"
        else:
            on = step.kind.name.lower() if step is not None else "none"
        if v.failsafe is not None:
            on = f"{on} ({v.failsafe.value})"
        self.actions.append(
            {
                "t_s": round(t, 1),
                "vehicle": v.id,
                "response": response.value,
                "on": on,
                "alt_m": round(v.alt, 1),
                "station_m": round(
                    min(math.hypot(s.spec.east_m - v.east, s.spec.north_m - v.north) for s in self.stations)
                ),
                "home_m": round(math.hypot(v.home_east - v.east, v.home_north - v.north)),
            }
        )
        super().battery_failsafe(v, t, response)


def play(job: Job, failsafe: bool) -> dict[str, Any]:
    """One episode; its metrics (timings dropped) and what the failsafe did."""
    scenario = generate(job.scenario, job.n, job.seed)
    sim = _Recording(scenario, load(job.policy), job.seed, PX4_FAILSAFE if failsafe else None)
    metrics = {k: v for k, v in sim.run().as_dict().items() if k not in TIMING_FIELDS}
    return {
        "metrics": {k: float(v) for k, v in metrics.items()},
        "failsafe_returns": sim.failsafe_returns,
        "failsafe_landings": sim.failsafe_landings,
        "failsafe_actions": sim.actions,
    }


def play_pair(job: Job) -> dict[str, Any]:
    return {
        "policy": job.policy,
        "scenario": job.scenario,
        "n": job.n,
        "seed": job.seed,
        "without": play(job, failsafe=False),
        "with": play(job, failsafe=True),
    }


def play_all(jobs: Sequence[Job], workers: int) -> list[dict[str, Any]]:
    if workers <= 1:
        return [play_pair(job) for job in jobs]
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
        return list(pool.map(play_pair, jobs, chunksize=4))


def _mean(rows: Sequence[dict[str, Any]], side: str, key: str) -> float:
    return statistics.fmean(float(r[side]["metrics"][key]) for r in rows)


def _sum(rows: Sequence[dict[str, Any]], side: str, key: str) -> int:
    return sum(int(r[side]["metrics"][key]) for r in rows)


def table(rows: Sequence[dict[str, Any]]) -> str:
    """One line per (policy, scenario, N), then one per policy over everything."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["policy"], r["scenario"], str(r["n"])), []).append(r)
    for r in rows:
        groups.setdefault((r["policy"], "all", "all"), []).append(r)
    lines = [
        "| policy | scenario | N | episodes | changed | returns | landings | stranded | crashed "
        "| invalid without → with | completion without → with (Δ pp) | energy Wh without → with (Δ %) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (policy, scenario, n), g in groups.items():
        changed = sum(1 for r in g if r["without"]["metrics"] != r["with"]["metrics"])
        stranded = _sum(g, "with", "vehicles_stranded")
        crashed = _sum(g, "with", "vehicles_lost") - stranded
        c0, c1 = _mean(g, "without", "completion_rate"), _mean(g, "with", "completion_rate")
        e0, e1 = _mean(g, "without", "energy_wh"), _mean(g, "with", "energy_wh")
        lines.append(
            f"| {policy} | {scenario} | {n} | {len(g)} | {changed} "
            f"| {sum(r['with']['failsafe_returns'] for r in g)} "
            f"| {sum(r['with']['failsafe_landings'] for r in g)} | {stranded} | {crashed} "
            f"| {_sum(g, 'without', 'invalid_actions')} → {_sum(g, 'with', 'invalid_actions')} "
            f"| {c0:.4f} → {c1:.4f} ({100.0 * (c1 - c0):+.2f}) "
            f"| {e0:.1f} → {e1:.1f} ({100.0 * (e1 - e0) / e0 if e0 else 0.0:+.2f}) |"
        )
    return "\n".join(lines) + "\n"


def changed_table(rows: Sequence[dict[str, Any]]) -> str:
    """The episodes the failsafe changed, one line per failsafe action."""
    lines = [
        "| policy | scenario | N | seed | completed without → with | stranded "
        "| t s | vehicle | action | flying | alt m | to nearest station m | to home m |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        a, b = r["without"]["metrics"], r["with"]["metrics"]
        if a == b:
            continue
        head = (
            f"| {r['policy']} | {r['scenario']} | {r['n']} | {r['seed']} "
            f"| {a['tasks_completed']:.0f} → {b['tasks_completed']:.0f} | {b['vehicles_stranded']:.0f} "
        )
        for x in r["with"]["failsafe_actions"] or [{}]:
            cells = [
                x.get(k, "") for k in ("t_s", "vehicle", "response", "on", "alt_m", "station_m", "home_m")
            ]
            lines.append(head + "".join(f"| {c} " for c in cells) + "|")
            head = "| | | | | | "
    return "\n".join(lines) + "\n"


def _seeds(text: str) -> list[int]:
    first, _, last = text.partition("-")
    return list(range(int(first), int(last or first) + 1))


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policies", nargs="+", default=[DEFAULT_POLICY, "greedy", "ortools"])
    ap.add_argument("--scenarios", nargs="+", default=["multi_constraint", "temporal", "baseline"])
    ap.add_argument("--n", nargs="+", type=int, default=[5, 10])
    ap.add_argument("--seeds", default="1000-1019", help="a range FIRST-LAST (validation: 1000-1019)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--table", type=Path)
    args = ap.parse_args(argv)
    jobs = [
        Job(p, s, n, seed)
        for p in args.policies
        for s in args.scenarios
        for n in args.n
        for seed in _seeds(args.seeds)
    ]
    rows = play_all(jobs, args.workers)
    command = shlex.join([".venv/bin/python", "experiments/failsafe_effect.py", *sys.argv[1:]])
    text = table(rows) + "\n" + changed_table(rows)
    sys.stdout.write(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"command": command, "episodes": rows}, indent=1) + "\n")
    if args.table is not None:
        args.table.parent.mkdir(parents=True, exist_ok=True)
        args.table.write_text(f"`{command}`\n\n{text}")


if __name__ == "__main__":
    main()
