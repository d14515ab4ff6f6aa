"""E-VRPTW instances imported with a hovering and with a landed service, played by greedy.

    .venv/bin/python experiments/evrptw_import.py INSTANCE.txt [INSTANCE.txt ...] \
        [--policy greedy [ga ...]] [--service hover landed] [--release ready zero] \
        [--seed 0] [--out results.json]

For each instance, policy, service (`hover`: the model before landed service
existed; `landed`) and release mode it plays one episode (calm wind, so the
seed only matters for a stochastic policy) and prints a Markdown table of tasks
served, vehicles lost, energy and the scenario's battery; `--out` writes the
rows and the command as JSON.
"""

from __future__ import annotations

import argparse
import itertools
import json
import shlex
import sys
from pathlib import Path
from typing import Any

from mock_vehicle.scenarios import evrptw_scaling, import_evrptw, read_evrptw
from mock_vehicle.scenarios.evrptw import ReleaseMode
from mock_vehicle.scenarios.model import ServiceMode, VehicleSpec
from policies.registry import load
from policies.sim.event_sim import EventSimulator


def rows_for(
    path: Path, policies: list[str], services: list[ServiceMode], releases: list[ReleaseMode], seed: int
) -> list[dict[str, Any]]:
    instance = read_evrptw(path)
    rows: list[dict[str, Any]] = []
    for service, release, policy in itertools.product(services, releases, policies):
        scale = evrptw_scaling(instance, VehicleSpec(), service=service)
        # The fleet the table in docs/scenarios.md was made with: ceil(demand / C), not the best-known one.
        scenario = import_evrptw(instance, service=service, release=release, fleet="demand")
        metrics = EventSimulator(scenario, load(policy), seed).run()
        rows.append(
            {
                "instance": path.stem,
                "policy": policy,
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
    ap.add_argument("--policy", nargs="+", default=["greedy"])
    ap.add_argument("--service", nargs="+", choices=["hover", "landed"], default=["hover", "landed"])
    ap.add_argument("--release", nargs="+", choices=["ready", "zero"], default=["ready", "zero"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    rows = [row for path in a.instances for row in rows_for(path, a.policy, a.service, a.release, a.seed)]
    print("| instance | policy | service | release | N | served | lost | energy Wh | battery Wh | m/unit |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['instance']} | {r['policy']} | {r['service']} | {r['release']} | {r['vehicles']} | "
            f"{r['tasks_completed']} / {r['tasks_total']} | {r['vehicles_lost']} | {r['energy_wh']:.0f} | "
            f"{r['battery_wh']:.1f} | {r['metres_per_unit']:.0f} |"
        )
    if a.out is not None:
        payload = {"command": shlex.join([sys.executable, *sys.argv]), "rows": rows}
        a.out.write_text(json.dumps(payload, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
