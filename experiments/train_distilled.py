"""Train the distilled allocator with DAgger (policies/distill/dagger.py) for one or more
training seeds; each seed's checkpoint goes to OUT/seed-S/.

    python -m experiments.train_distilled --seeds 0 1 2 --out experiments/results/distilled

`--quick` is the smoke configuration the test suite runs (seconds, not minutes).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import replace
from pathlib import Path

from policies.distill.dagger import DaggerConfig, train


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--iterations", type=int, default=DaggerConfig.iterations)
    ap.add_argument("--episodes", type=int, default=DaggerConfig.episodes_per_iteration)
    ap.add_argument("--sizes", type=int, nargs="+", default=list(DaggerConfig.sizes))
    ap.add_argument(
        "--scenarios",
        nargs="+",
        default=list(DaggerConfig.scenarios),
        help="training scenarios, drawn uniformly per episode (a name twice: twice as often); "
        "built-in names or evrptw_like (random E-VRPTW-like instances at their own fleet)",
    )
    ap.add_argument(
        "--val-scenarios",
        nargs="+",
        default=list(DaggerConfig.val_scenarios),
        help="scenarios the stop margin and the kept iteration are chosen on (validation seeds)",
    )
    ap.add_argument("--hidden", type=int, default=DaggerConfig.hidden, help="the scorer's hidden width")
    ap.add_argument("--jobs", type=int, default=DaggerConfig.jobs)
    ap.add_argument("--teacher", default=DaggerConfig.teacher)
    ap.add_argument(
        "--beta-decay",
        type=float,
        default=DaggerConfig.beta_decay,
        help="β per iteration (the chance the teacher flies an epoch) = decay^i; 1: behaviour cloning",
    )
    ap.add_argument(
        "--mask-features",
        nargs="+",
        default=[],
        metavar="NAME",
        help="features the network may not read (an ablation; names as in the manifest)",
    )
    ap.add_argument("--quick", action="store_true", help="a smoke run: 1 iteration, 2 small episodes")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    for seed in args.seeds:
        try:
            config = DaggerConfig(
                seed=seed,
                teacher=args.teacher,
                iterations=args.iterations,
                episodes_per_iteration=args.episodes,
                sizes=tuple(args.sizes),
                scenarios=tuple(args.scenarios),
                val_scenarios=tuple(args.val_scenarios),
                hidden=args.hidden,
                jobs=args.jobs,
                beta_decay=args.beta_decay,
                masked_features=tuple(args.mask_features),
            )
        except ValueError as err:
            ap.error(str(err))
        if args.quick:
            config = replace(
                config, iterations=1, episodes_per_iteration=2, sizes=(3,), fit_epochs=2, val_seeds=(1000,)
            )
        started = time.monotonic()

        def progress(what: str, done: int, total: int, seed: int = seed, started: float = started) -> None:
            if done % 10 == 0 or done == total:
                elapsed = time.monotonic() - started
                logging.info("seed %d: %s %d/%d (%.0f s)", seed, what, done, total, elapsed)

        _, history = train(config, args.out / f"seed-{seed}", on_progress=progress)
        logging.info("seed %d done in %.0f s: %s", seed, time.monotonic() - started, json.dumps(history[-1]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
