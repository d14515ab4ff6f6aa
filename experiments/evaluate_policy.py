"""A policy beside a baseline (greedy by default; any registry spec) on held-out seeds, at several N.

    .venv/bin/python experiments/evaluate_policy.py --policy policies/pretrained/ahsmdp-multi_constraint \
        --scenario multi_constraint --n 10 20 50 --seeds 100-104 \
        --out policies/pretrained/ahsmdp-multi_constraint/evaluation.json

Writes a JSON file (per fleet size: mean ± std of every metric for both) and
prints a Markdown table; the command is recorded in the JSON.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

from policies.sim.evaluate import parse_seeds
from policies.sim.metrics import aggregate
from policies.sim.paired import evaluate_spec

KEYS = ("completion_rate", "failure_rate", "energy_wh", "makespan_s", "vehicles_lost", "tasks_expired")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", required=True)
    ap.add_argument("--scenario", default="multi_constraint")
    ap.add_argument("--n", type=int, nargs="+", default=[10, 20, 50])
    ap.add_argument("--seeds", default="100-104")
    ap.add_argument("--baseline", default="greedy", help="the policy beside it (a registry spec)")
    ap.add_argument("--jobs", type=int, default=1, help="episodes in parallel (worker processes)")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    seeds = parse_seeds(a.seeds)
    rows: list[dict[str, Any]] = []
    for n in a.n:
        for name, spec in (("policy", a.policy), (a.baseline, a.baseline)):
            started = time.perf_counter()
            stats = aggregate(evaluate_spec(spec, a.scenario, n, seeds, a.jobs))
            rows.append(
                {
                    "n": n,
                    "who": name,
                    "wall_s": time.perf_counter() - started,
                    **{k: {"mean": stats[k].mean, "std": stats[k].std} for k in KEYS},
                }
            )
    lines = [
        f"{a.scenario}, held-out seeds {a.seeds}, policy {a.policy}",
        "",
        "| N | policy | completion | failure | energy Wh | makespan s | lost | expired |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        cells = [f"{r[k]['mean']:.3f} ± {r[k]['std']:.3f}" for k in ("completion_rate", "failure_rate")]
        cells += [f"{r[k]['mean']:.0f} ± {r[k]['std']:.0f}" for k in ("energy_wh", "makespan_s")]
        cells += [f"{r[k]['mean']:.1f}" for k in ("vehicles_lost", "tasks_expired")]
        lines.append(f"| {r['n']} | {r['who']} | " + " | ".join(cells) + " |")
    print("\n".join(lines))
    if a.out is not None:
        command = "python " + " ".join(shlex.quote(x) for x in sys.argv)
        payload = {"command": command, "scenario": a.scenario, "seeds": seeds, "results": rows}
        a.out.write_text(json.dumps(payload, indent=2) + "\n")


if __name__ == "__main__":
    main()
