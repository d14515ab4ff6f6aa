"""E-VRPTW instances imported with a hovering and with a landed service, played by greedy.

    .venv/bin/python experiments/evrptw_import.py INSTANCE.txt [INSTANCE.txt ...] \
        [--policy greedy] [--seed 0] [--out results.json]

For each instance and each of `--service hover` (the model before landed
service existed) and `--service landed`, with `--release ready` and `zero`,
it plays one episode (calm wind, so the seed only matters for a stochastic
policy) and prints a Markdown table of tasks served, vehicles lost and the
scenario's battery; `--out` writes the rows and the command as JSON.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path
from typing import Any

from mock_vehicle.scenarios import evrptw_scaling, import_evrptw, read_evrptw
from mock_vehicle.scenarios.model import VehicleSpec
from policies.registry import load
from policies.sim.event_sim import EventSimulator


def rows_for(path: Path, policy: str, seed: int) -> list[dict[str, Any]]:
    instance = read_evrptw(path)
    rows: list[dict[str, Any]] = []
    for service in ("hover", "landed"):
        scale = evrptw_scaling(instance, VehicleSpec(), service=service)
        for release in ("ready", "zero"):
            scenario = import_evrptw(instance, service=service, release=release)
            metrics = EventSimulator(scenario, load(policy), seed).run()
            rows.append(
                {
                    "instance": path.stem,
                    "service": service,
                    "release": release,
                    "vehicles": scenario.n_vehicles,
                    "tasks_completed": metrics.tasks_completed,
                    "tasks_total": metrics.tasks_total,
                    "vehicles_lost": metrics.vehicles_lost,
                    "energy_wh": metrics.energy_wh,
                    "battery_wh": scale.battery_capacity_wh,
                    "metres_per_unit": scale.metres_per_unit,
                }
            )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("instances", type=Path, nargs="+")
    ap.add_argument("--policy", default="greedy")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    rows = [row for path in a.instances for row in rows_for(path, a.policy, a.seed)]
    print("| instance | service | release | N | served | lost | battery Wh | m/unit |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['instance']} | {r['service']} | {r['release']} | {r['vehicles']} | "
            f"{r['tasks_completed']} / {r['tasks_total']} | {r['vehicles_lost']} | "
            f"{r['battery_wh']:.1f} | {r['metres_per_unit']:.0f} |"
        )
    if a.out is not None:
        payload = {"command": shlex.join([sys.executable, *sys.argv]), "policy": a.policy, "rows": rows}
        a.out.write_text(json.dumps(payload, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
