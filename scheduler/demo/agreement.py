"""The demo against the fast simulator over several seeds: completion and energy side by side.

    python -m scheduler.demo.agreement --n 10 --seeds 0 1 2 [--policy pretrained] [--speedup 100]

For each seed: one `uavsched demo` (MAVLink mock vehicles, MQTT, the daemon) and the
fast simulator's episode for the same scenario, seed and policy (the demo computes it).
Printed: a row per seed and the mean over the seeds — completion rates and their
difference in points, energy and its relative difference, the micro level's checkpoint
decisions in each — and whether the mean differences are within `--completion-points`
(5) and `--energy-rel` (0.10). Each run's outputs go to `--out`/seed-S/; the table to
`--out`/agreement.json. Exit status 0 within the tolerances, 1 outside.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import statistics
import sys
from pathlib import Path
from typing import Any

from rich.console import Console

from policies import registry
from scheduler.demo.options import DemoOptions
from scheduler.demo.runner import run_demo


def one_seed(args: argparse.Namespace, seed: int) -> dict[str, Any]:
    out = Path(args.out) / f"seed-{seed}"
    options = DemoOptions(
        scenario=args.scenario,
        n=args.n,
        seed=seed,
        speedup=args.speedup,
        policy=args.policy,
        out_dir=out,
        live=False,
    )
    printed = io.StringIO()
    result = asyncio.run(run_demo(options, console=Console(file=printed, width=120)))
    doc = json.loads((out / "metrics.json").read_text())
    sim = doc["fast_simulator"]
    return {
        "seed": seed,
        "finished_by": result.finished_by,
        "completion": doc["completion_rate"],
        "sim_completion": sim["completion_rate"],
        "completion_points": 100.0 * (doc["completion_rate"] - sim["completion_rate"]),
        "energy_wh": doc["energy_wh"],
        "sim_energy_wh": sim["energy_wh"],
        "energy_rel": doc["energy_wh"] / sim["energy_wh"] - 1.0,
        "charges": doc["charges"],
        "sim_charges": sim["charges"],
        "micro_decisions": doc["micro_decisions"],
        "sim_micro_decisions": doc["fast_simulator_micro_decisions"],
        "speed_commands": doc["speed_commands"],
        "loop_lag_p99_s": doc["loop_lag_s"].get("p99"),
        "wall_s": doc["wall_s"],
    }


def _kinds(counts: dict[str, int]) -> str:
    return " ".join(f"{k[0]}{n}" for k, n in counts.items() if n) or "-"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="multi_constraint")
    p.add_argument("--n", type=int, default=10)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--speedup", type=float, default=100.0)
    p.add_argument("--policy", default=registry.DEFAULT_POLICY)
    p.add_argument("--out", default="demo-agreement")
    p.add_argument("--completion-points", type=float, default=5.0)
    p.add_argument("--energy-rel", type=float, default=0.10)
    args = p.parse_args(argv)
    say = Console(highlight=False).print
    rows = []
    for seed in args.seeds:
        row = one_seed(args, seed)
        rows.append(row)
        say(
            f"seed {seed}: completion {row['completion']:.3f} vs {row['sim_completion']:.3f}"
            f" ({row['completion_points']:+.1f} pts),"
            f" energy {row['energy_wh']:.0f} vs {row['sim_energy_wh']:.0f} Wh"
            f" ({row['energy_rel']:+.1%}), charges {row['charges']} vs {row['sim_charges']}, micro"
            f" {_kinds(row['micro_decisions'])} vs {_kinds(row['sim_micro_decisions'])},"
            f" loop p99 {row['loop_lag_p99_s']:.3f} s, {row['wall_s']:.0f} s wall",
        )
    mean_points = statistics.fmean(r["completion_points"] for r in rows)
    mean_energy = (
        statistics.fmean(r["energy_wh"] for r in rows) / statistics.fmean(r["sim_energy_wh"] for r in rows)
        - 1.0
    )
    ok = abs(mean_points) <= args.completion_points and abs(mean_energy) <= args.energy_rel
    say(
        f"mean over seeds {args.seeds}: completion {mean_points:+.1f} points, energy {mean_energy:+.1%}"
        f" — {'within' if ok else 'OUTSIDE'} ±{args.completion_points:g} points / ±{args.energy_rel:.0%}"
    )
    summary = {
        "args": vars(args),
        "rows": rows,
        "mean_completion_points": mean_points,
        "mean_energy_rel": mean_energy,
        "within": ok,
    }
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "agreement.json").write_text(json.dumps(summary, indent=2) + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
