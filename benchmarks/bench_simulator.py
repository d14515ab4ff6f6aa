"""Event-driven simulator vs the fixed-tick (1 s) reference, side by side in one process.

For each fleet size, the same scenarios and seeds are played by both engines
with the same greedy policy. Reported per N:

- speed: the median over seeds of the per-episode wall-time ratio tick/event,
  end to end and for the engine alone (the time spent inside the policy is
  measured in both and taken out: both engines pay it at the same epochs);
- agreement: the difference of the seed-averaged metrics (relative for energy
  and makespan, in percentage points for completion and failure rates).

Run:  .venv/bin/python benchmarks/bench_simulator.py [--n 10 50] [--seeds 5] [--tick-s 1.0 0.1]
          [--scenario multi_constraint]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable, Mapping

from mock_vehicle.scenarios import Scenario, generate
from policies.greedy import GreedyPolicy
from policies.interface import FleetSnapshot, MacroAction
from policies.sim import EpisodeMetrics, EventSimulator, FleetWorld, TickSimulator


class TimedPolicy:
    """Greedy, with the time spent deciding added up."""

    name = "greedy"

    def __init__(self) -> None:
        self.inner = GreedyPolicy()
        self.decide_s = 0.0

    def reset(self, seed: int) -> None:
        self.inner.reset(seed)

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        started = time.perf_counter()
        try:
            return self.inner.decide(snapshot)
        finally:
            self.decide_s += time.perf_counter() - started


def play(
    make: Callable[[Scenario, TimedPolicy, int], FleetWorld], scenario_name: str, n: int, seed: int
) -> tuple[EpisodeMetrics, float, float]:
    scenario = generate(scenario_name, n, seed)
    policy = TimedPolicy()
    started = time.perf_counter()
    metrics = make(scenario, policy, seed).run()
    wall = time.perf_counter() - started
    return metrics, wall, wall - policy.decide_s


def rel_diff(a: float, b: float) -> float:
    scale = max(abs(a), abs(b))
    return 0.0 if scale == 0.0 else abs(a - b) / scale


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--n", type=int, nargs="+", default=[10, 50])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--scenario", default="multi_constraint")
    parser.add_argument("--tick-s", type=float, nargs="+", default=[1.0], help="tick(s) of the reference")
    args = parser.parse_args()

    print(f"scenario={args.scenario} seeds=0..{args.seeds - 1} policy=greedy")
    for n in args.n:
        for tick_s in args.tick_s:
            compare(args.scenario, n, args.seeds, tick_s)


def compare(scenario: str, n: int, seeds: int, tick_s: float) -> None:
    def tick_engine(sc: Scenario, policy: TimedPolicy, seed: int) -> FleetWorld:
        return TickSimulator(sc, policy, seed, tick_s=tick_s)

    ev_runs: list[EpisodeMetrics] = []
    tk_runs: list[EpisodeMetrics] = []
    ratio_total: list[float] = []
    ratio_engine: list[float] = []
    ev_walls: list[float] = []
    tk_walls: list[float] = []
    for seed in range(seeds):
        ev, ev_wall, ev_engine = play(EventSimulator, scenario, n, seed)
        tk, tk_wall, tk_engine = play(tick_engine, scenario, n, seed)
        ev_runs.append(ev)
        tk_runs.append(tk)
        ev_walls.append(ev_wall)
        tk_walls.append(tk_wall)
        ratio_total.append(tk_wall / ev_wall)
        ratio_engine.append(tk_engine / ev_engine)
    print(f"\nN={n}, reference tick {tick_s:g} s")
    print(
        f"  wall per episode (median): event {statistics.median(ev_walls) * 1e3:.1f} ms, "
        f"tick {statistics.median(tk_walls) * 1e3:.1f} ms"
    )
    print(f"  speed ratio tick/event, end to end (median): {statistics.median(ratio_total):.1f}x")
    print(f"  speed ratio tick/event, engine only (median): {statistics.median(ratio_engine):.1f}x")
    print("  metric              event      tick   difference")
    for name in ("completion_rate", "failure_rate", "energy_wh", "makespan_s", "vehicles_lost"):
        a = statistics.fmean(float(getattr(r, name)) for r in ev_runs)
        b = statistics.fmean(float(getattr(r, name)) for r in tk_runs)
        # Rates near zero make relative differences meaningless: give percentage points.
        diff = f"{abs(a - b) * 100:.2f} pp" if name.endswith("_rate") else f"{rel_diff(a, b):.2%}"
        print(f"  {name:<16} {a:>9.3f} {b:>9.3f}   {diff:>9}")


if __name__ == "__main__":
    main()
