"""The daemon-in-the-loop engine's wall time per episode beside the event engine's.

The same policy, scenario, fleet size and seeds by both engines, one episode at a time in this
process: the event engine (`policies.sim.EventSimulator`, closed-form steps) and the daemon
engine (`scheduler.daemon_engine`: an embedded MQTT broker, the daemon, the mock PX4 fleet on
MAVLink UDP in a thread, tasks fed over MQTT; mission time at `--speedup` × wall time).
Reported per engine: the median over seeds of the wall time per episode, end to end (the
daemon's set-up and shut-down included: broker, store, sockets, the vehicles attaching), and
for the daemon the episode alone (first task to the end, `EpisodeMetrics.wall_s`); the median
of the per-seed ratio daemon / event; and the mission time each episode covered. The policy is
loaded once before the first seed (imports), then afresh in every episode of both engines. The daemon's
episode is bounded below by its mission time over the speedup: that floor is printed too.

Run:  .venv/bin/python benchmarks/bench_daemon_engine.py [--scenario multi_constraint] [--n 5]
          [--seeds 1000-1002] [--policy distilled:micro=pretrained] [--speedup 100] [--json]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import time
from typing import Any

from mock_vehicle.scenarios import generate
from policies.registry import DEFAULT_POLICY, load
from policies.sim import EventSimulator
from policies.sim.evaluate import parse_seeds
from scheduler.daemon_engine import daemon_episode


def _event(scenario_name: str, n: int, seed: int, policy: str) -> tuple[float, float]:
    """(wall s end to end, mission s) of one event-engine episode; the policy loaded as the
    daemon engine loads it, inside the timing."""
    started = time.perf_counter()
    metrics = EventSimulator(generate(scenario_name, n, seed), load(policy), seed).run()
    return time.perf_counter() - started, metrics.end_time_s


def _daemon(scenario_name: str, n: int, seed: int, policy: str, speedup: float) -> tuple[float, float, float]:
    """(wall s end to end, wall s of the episode alone, mission s) of one daemon-engine episode."""
    started = time.perf_counter()
    episode = asyncio.run(daemon_episode(generate(scenario_name, n, seed), policy, seed, speedup=speedup))
    return time.perf_counter() - started, episode.metrics.wall_s, episode.metrics.end_time_s


def run(args: argparse.Namespace) -> dict[str, Any]:
    seeds = parse_seeds(args.seeds)
    load(args.policy)  # imports and first load (torch, a checkpoint) out of the first seed's timing
    rows = []
    for seed in seeds:
        event_s, event_mission_s = _event(args.scenario, args.n, seed, args.policy)
        daemon_s, episode_s, mission_s = _daemon(args.scenario, args.n, seed, args.policy, args.speedup)
        rows.append(
            {
                "seed": seed,
                "event_wall_s": event_s,
                "daemon_wall_s": daemon_s,
                "daemon_episode_wall_s": episode_s,
                "event_mission_s": event_mission_s,
                "daemon_mission_s": mission_s,
                "ratio": daemon_s / event_s,
            }
        )
        print(
            f"seed {seed}: event {event_s:.2f} s ({event_mission_s:.0f} mission s), daemon {daemon_s:.1f} s "
            f"end to end, {episode_s:.1f} s of episode ({mission_s:.0f} mission s); "
            f"ratio {daemon_s / event_s:.0f}×"
        )

    def median(key: str) -> float:
        return statistics.median(float(r[key]) for r in rows)

    out: dict[str, Any] = {
        "scenario": args.scenario,
        "n": args.n,
        "seeds": seeds,
        "policy": args.policy,
        "speedup": args.speedup,
        "event_wall_s_median": median("event_wall_s"),
        "daemon_wall_s_median": median("daemon_wall_s"),
        "daemon_episode_wall_s_median": median("daemon_episode_wall_s"),
        "daemon_floor_s_median": median("daemon_mission_s") / args.speedup,
        "ratio_median": median("ratio"),
        "per_seed": rows,
    }
    print(
        f"{args.scenario} N={args.n}, {args.policy}, seeds {args.seeds}, daemon at {args.speedup:g}×\n"
        f"  wall per episode (median): event {out['event_wall_s_median']:.2f} s, daemon "
        f"{out['daemon_wall_s_median']:.1f} s end to end ({out['daemon_episode_wall_s_median']:.1f} s of "
        f"episode; mission time / speedup {out['daemon_floor_s_median']:.1f} s)\n"
        f"  daemon / event (median of the per-seed ratios): {out['ratio_median']:.0f}×"
    )
    if args.json:
        print(json.dumps(out))
    return out


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="multi_constraint")
    p.add_argument("--n", type=int, default=5)
    p.add_argument("--seeds", default="1000-1002", help="1000-1002, or 1000,1005")
    p.add_argument("--policy", default=DEFAULT_POLICY)
    p.add_argument("--speedup", type=float, default=100.0)
    p.add_argument("--json", action="store_true")
    return p.parse_args(argv)


if __name__ == "__main__":
    run(parse_args())
