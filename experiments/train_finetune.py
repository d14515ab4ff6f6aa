"""Fine-tune a distilled allocator by the SMDP objective (policies/distill/finetune.py),
one training seed per run; the best-validating iteration's checkpoint goes to OUT.

    python -m experiments.train_finetune --seed 2 --start policies/pretrained/distilled \
        --minutes 40 --out experiments/results/finetune/seed-2

The start's stop margin is its manifest's unless `--stop-margin` gives one (the DAgger
checkpoints of seeds 0 and 1 fly −3 with the rules on: docs/distilled.md). `--quick` is the
smoke configuration the test suite runs (seconds).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from policies.distill.finetune import ESTIMATORS, FinetuneConfig, train


def _parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--start", default=FinetuneConfig.start, help="a distilled-allocator checkpoint directory"
    )
    ap.add_argument(
        "--stop-margin", type=float, default=None, help="the start's margin (default: its manifest's)"
    )
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--iterations", type=int, default=FinetuneConfig.iterations)
    ap.add_argument("--minutes", type=float, default=FinetuneConfig.wall_limit_s / 60.0,
                    help="stop after this much wall time and keep the best validated iteration")  # fmt: skip
    ap.add_argument("--scenarios-per-iteration", type=int, default=FinetuneConfig.scenarios_per_iteration)
    ap.add_argument("--estimator", choices=ESTIMATORS, default=FinetuneConfig.estimator,
                    help="rollout: policy improvement by rollouts; branch, paired: PPO")  # fmt: skip
    ap.add_argument("--rollouts", type=int, default=FinetuneConfig.rollouts)
    ap.add_argument("--improve-by", type=float, default=FinetuneConfig.improve_by)
    ap.add_argument("--lr", type=float, default=FinetuneConfig.lr)
    ap.add_argument("--kl-coef", type=float, default=FinetuneConfig.kl_coef)
    ap.add_argument("--validate-every", type=int, default=FinetuneConfig.validate_every)
    ap.add_argument("--jobs", type=int, default=1, help="worker processes for the episodes")
    ap.add_argument("--quick", action="store_true", help="a smoke run: 2 iterations of small episodes")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = _parse(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        config = FinetuneConfig(
            seed=args.seed,
            start=args.start,
            stop_margin=args.stop_margin,
            iterations=args.iterations,
            scenarios_per_iteration=args.scenarios_per_iteration,
            rollouts=args.rollouts,
            estimator=args.estimator,
            improve_by=args.improve_by,
            lr=args.lr,
            kl_coef=args.kl_coef,
            validate_every=args.validate_every,
            wall_limit_s=args.minutes * 60.0,
        )
        if args.quick:
            config = replace(
                config, iterations=2, scenarios_per_iteration=1, rollouts=2, sizes=(3,), validate_every=1,
                states=2, deviations=2,
                val_settings=(("multi_constraint", 3),), val_seeds=(1000,),
            )  # fmt: skip
    except ValueError as err:
        print(f"train_finetune: {err}", file=sys.stderr)
        return 2
    if not (Path(config.start) / "manifest.json").is_file():
        print(f"train_finetune: --start {config.start}: no manifest.json there", file=sys.stderr)
        return 2

    def progress(it: int, total: int, row: dict[str, Any]) -> None:
        val = f" val score {row['score']:.4f}" if "score" in row else ""
        print(
            f"[seed {config.seed}] iteration {it}/{total} {row['wall_s']:.0f} s: train completion "
            f"{row['train_completion']:.3f}, {row['train_energy_wh']:.0f} Wh, return/task "
            f"{row['train_return_per_task']:.4f}, margin {row['stop_margin']:.2f}, "
            f"kl {row['kl_start']:.4f}{val}",
            flush=True,
        )

    summary = train(config, args.out, jobs=args.jobs, on_progress=progress)
    print(json.dumps({k: v for k, v in summary.items() if k != "start_validation"}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
