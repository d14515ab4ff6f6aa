"""How far an E-VRPTW instance's decisions lie outside what the distilled allocator saw.

    .venv/bin/python -m experiments.distilled_shift rc108C15 [--release zero] \
        [--epochs 3] [--reference-seeds 1000 1001]

Plays the shipped default (`distilled:micro=pretrained`) on the built-in scenarios at
N = 10 (validation seeds: the distribution it was trained on) and on the instance, keeps
the features of every offered (vehicle, task) candidate of the first `--epochs` epochs on
the instance (all epochs of the references, up to 50), and prints, per feature, the 1st–
99th percentile range of the references beside the instance's range, flagging features
outside it. A candidate scored on features the network never saw is a guess; this says
which ones.
"""

from __future__ import annotations

import argparse

import numpy as np
from numpy.typing import NDArray

from experiments.evrptw_bench import best_known, instance_path
from mock_vehicle.scenarios import generate, import_evrptw
from mock_vehicle.scenarios.model import Scenario
from policies.distill.candidates import CONTEXT_FEATURES, TASK_FEATURES, Candidates
from policies.distill.policy import DistilledPolicy
from policies.interface import FleetSnapshot, MacroAction
from policies.registry import DEFAULT_POLICY, load
from policies.sim.event_sim import EventSimulator

NAMES = ("no_task", *TASK_FEATURES, *CONTEXT_FEATURES)


def candidate_features(scenario: Scenario, epochs: int, seed: int = 0) -> NDArray[np.float64]:
    """The offered task candidates' features over the first `epochs` epochs with candidates."""
    policy = load(DEFAULT_POLICY)
    if not isinstance(policy, DistilledPolicy):
        raise TypeError(f"the default policy is {policy.name}, not the distilled allocator")
    rows: list[NDArray[np.float64]] = []
    act = policy.act

    def recording(snapshot: FleetSnapshot, epoch: object, cands: Candidates) -> dict[str, MacroAction]:
        offered = cands.features[cands.mask]
        offered = offered[offered[:, 0] == 0.0]  # pairs, not the "no task" entries
        if len(rows) < epochs and len(offered):
            rows.append(offered)
        return act(snapshot, epoch, cands)  # type: ignore[arg-type]

    policy.act = recording  # type: ignore[method-assign]
    EventSimulator(scenario, policy, seed).run()
    return np.concatenate(rows) if rows else np.zeros((0, len(NAMES)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("instance", help="a shipped instance (experiments/data/evrptw), e.g. rc108C15")
    ap.add_argument("--release", choices=("zero", "ready"), default="zero")
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--reference-seeds", type=int, nargs="+", default=[1000, 1001])
    args = ap.parse_args()
    reference = np.concatenate(
        [
            candidate_features(generate(s, 10, seed), 50, seed)
            for s in ("baseline", "temporal", "multi_constraint")
            for seed in args.reference_seeds
        ]
    )
    scenario = import_evrptw(
        instance_path(args.instance), n_vehicles=best_known()[args.instance].vehicles, release=args.release
    )
    seen = candidate_features(scenario, args.epochs)
    if not len(seen):
        raise SystemExit(f"{args.instance}: no candidate was offered in {args.epochs} epochs")
    print(f"| feature | references, 1st–99th percentile | {args.instance} {args.release} | outside |")
    print("|---|---|---|---|")
    for j, name in enumerate(NAMES[1:], start=1):
        lo, hi = np.percentile(reference[:, j], [1, 99])
        got = seen[:, j]
        outside = "yes" if got.min() < lo - 1e-6 or got.max() > hi + 1e-6 else ""
        print(f"| {name} | {lo:.2f} … {hi:.2f} | {got.min():.2f} … {got.max():.2f} | {outside} |")


if __name__ == "__main__":
    main()
