"""Ablations of the learned configuration (the paper's Table 2, for the distilled allocator):
each variant changes exactly one thing against the shipped configuration (DAgger, the
re-tuned stop margin, the micro level, the deferrals and the last call: `VARIANTS[0]`, whose
training seed 2 is `distilled:micro=pretrained`, the daemon's default), and each is played
with three training seeds on the test seeds.

    python -m experiments.distilled_ablations --jobs 2 \
        --out experiments/results/distilled/ablations/table.md

`--family finetuned` is issue #25's comparison: the allocator fine-tuned by the SMDP
objective (experiments/train_finetune.py) against its start, and each rule turned off alone
on it; `--variants NAME …` plays only those variants (the base always comes first).

Episodes are cached with `experiments/baselines_table.py`'s cache (one compressed file,
`experiments.episode_cache`), so the base configuration's and the solver's episodes are shared with
the tables of docs/experiments.md and a rerun plays only what is missing. The variants'
checkpoints are trained by the commands in `VARIANTS` (docs/experiments.md has their wall
times). Nothing here is tuned: the test seeds only report.

Per setting and variant: completion and energy averaged over the test seeds for each
training seed, then mean ± std over the training seeds; Δ completion against the base
configuration paired per test seed (each side first averaged over its training seeds) with its
95 % Student-t interval over the test seeds; the energy ratio to the base configuration; and
the paper's degradation ratio (base − variant) / base of completion.
"""

from __future__ import annotations

import argparse
import json
import shlex
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from experiments.baselines_table import ROOT, cached_metrics, parse_settings, run_missing, versions_note
from experiments.episode_cache import EpisodeCache, StaleCacheError, require_fresh
from experiments.jobs import Job
from policies.sim.evaluate import parse_seeds
from policies.sim.paired import mean_interval

CHECKPOINTS = "experiments/results/distilled/checkpoints"
ABLATIONS = "experiments/results/distilled/ablations"
TRAIN = "python -m experiments.train_distilled --seeds 0 1 2 --iterations 5 --episodes 32"


@dataclass(frozen=True)
class Variant:
    name: str
    change: str  # the one thing it changes against the base configuration
    spec: str  # a policy spec with {seed} for the training seed
    trained_by: str  # the command that trains its checkpoints ("" when it reuses the shipped ones)


# The rules the shipped configuration adds to the network (docs/distilled.md): defer 600 s to
# busy vehicles, 30 s for one task per vehicle on a task, and a last call 30 s before a task
# nobody took is out of reach.
RULES = "defer=600,defer_task=30,last_call=30"
# The stop margin each training seed's checkpoint flies in the shipped configuration: its
# DAgger-chosen one re-tuned with the rules on, on the validation seeds
# (experiments/results/validation/last-call.md). Other training seeds fly their manifest's.
RETUNED_MARGINS = {0: -3.0, 1: -3.0, 2: -2.0}

VARIANTS = (
    Variant(
        "base",
        "DAgger (β = 0.5^i), all 25 features, the AH-SMDP micro level flying the legs, the stop "
        "margin re-tuned with the rules on (−3, −3, −2 for training seeds 0, 1, 2), defer 600 s, "
        "defer_task 30 s, last call 30 s: the shipped configuration (`distilled:micro=pretrained`, "
        "the daemon's default, is training seed 2)",
        f"distilled:checkpoint={CHECKPOINTS}/seed-{{seed}},micro=pretrained,{{margin}}{RULES}",
        f"{TRAIN} --out {CHECKPOINTS}",
    ),
    Variant(
        "behaviour cloning",
        "the teacher flies every epoch of every iteration (β = 1): the same data volume, no DAgger "
        "(its stop margin as its training chose it: not re-tuned)",
        f"distilled:checkpoint={ABLATIONS}/bc/seed-{{seed}},micro=pretrained,{RULES}",
        f"{TRAIN} --beta-decay 1 --out {ABLATIONS}/bc",
    ),
    Variant(
        "no busy-vehicle features",
        "the five features that compare with every vehicle, busy ones at their expected "
        "free time and place, masked (lead over others, shorter than others, earlier others, "
        "only me, best lead); the free-vehicle comparisons stay (its stop margin as its "
        "training chose it: not re-tuned)",
        f"distilled:checkpoint={ABLATIONS}/no-busy-features/seed-{{seed}},micro=pretrained,{RULES}",
        f"{TRAIN} --mask-features lead_over_others shorter_than_others earlier_others only_me "
        f"best_lead --out {ABLATIONS}/no-busy-features",
    ),
    Variant(
        "stop margin 0",
        "the shipped checkpoints flown with the untuned margin 0 (their DAgger rollouts "
        "used the tuned one: not retrained)",
        f"distilled:checkpoint={CHECKPOINTS}/seed-{{seed}},micro=pretrained,stop_margin=0,{RULES}",
        "",
    ),
    Variant(
        "DAgger's margin",
        "the stop margin DAgger chose (−5, −5, −3), not re-tuned with the rules on",
        f"distilled:checkpoint={CHECKPOINTS}/seed-{{seed}},micro=pretrained,{RULES}",
        "",
    ),
    Variant(
        "no micro level",
        "the allocator's own speed head picks each leg's speed; nothing adapts a leg in flight",
        f"distilled:checkpoint={CHECKPOINTS}/seed-{{seed}},{{margin}}{RULES}",
        "",
    ),
    Variant(
        "defer off",
        "no task is left to a busy vehicle, neither deferral (`defer=off`); the last call stays",
        f"distilled:checkpoint={CHECKPOINTS}/seed-{{seed}},micro=pretrained,{{margin}}defer=off,last_call=30",
        "",
    ),
    Variant(
        "defer_task off",
        "the tighter deferral for vehicles on a task off (`defer_task=off`); `defer` 600 s and the "
        "last call stay",
        f"distilled:checkpoint={CHECKPOINTS}/seed-{{seed}},micro=pretrained,{{margin}}defer=600,"
        "defer_task=off,last_call=30",
        "",
    ),
    Variant(
        "no last call",
        "no idle vehicle is sent at the last moment to a task nobody took (`last_call=off`)",
        f"distilled:checkpoint={CHECKPOINTS}/seed-{{seed}},micro=pretrained,{{margin}}defer=600,"
        "defer_task=30,last_call=off",
        "",
    ),
)
# The rule ablation after the fine-tuning by the SMDP objective (issue #25): the base is the
# fine-tuned checkpoints as their manifests give them (learned stop margin, the three rules);
# each variant turns one rule off alone, and "start" is what the fine-tuning started from.
FINETUNED = "experiments/results/finetune"
FINETUNE = "python -m experiments.train_finetune (docs/training.md, 'Fine-tuning the allocator')"
FINETUNED_VARIANTS = (
    Variant(
        "fine-tuned",
        "each training seed's DAgger checkpoint fine-tuned by the SMDP objective (policy improvement "
        "by rollouts, 40 min per seed), flown with its learned stop margin and the three rules",
        f"distilled:checkpoint={FINETUNED}/seed-{{seed}},micro=pretrained",
        FINETUNE,
    ),
    Variant(
        "start",
        "the DAgger checkpoint it started from, with its re-tuned margin and the rules (the shipped "
        "configuration's base)",
        f"distilled:checkpoint={CHECKPOINTS}/seed-{{seed}},micro=pretrained,{{margin}}{RULES}",
        "",
    ),
    Variant(
        "stop margin 0",
        "the fine-tuned checkpoints with the stop margin 0",
        f"distilled:checkpoint={FINETUNED}/seed-{{seed}},micro=pretrained,stop_margin=0",
        "",
    ),
    Variant(
        "defer off",
        "no deferral to busy vehicles (`defer=off`, which takes `defer_task` with it: it adds to " "`defer`)",
        f"distilled:checkpoint={FINETUNED}/seed-{{seed}},micro=pretrained,defer=off",
        "",
    ),
    Variant(
        "defer_task off",
        "the tighter deferral for vehicles on a task off (`defer_task=off`), `defer` 600 s stays",
        f"distilled:checkpoint={FINETUNED}/seed-{{seed}},micro=pretrained,defer_task=off",
        "",
    ),
    Variant(
        "no last call",
        "no idle vehicle sent at the last moment to a task nobody took (`last_call=off`)",
        f"distilled:checkpoint={FINETUNED}/seed-{{seed}},micro=pretrained,last_call=off",
        "",
    ),
)
FAMILIES = {"shipped": VARIANTS, "finetuned": FINETUNED_VARIANTS}
DEFAULT_SETTINGS = ("multi_constraint:10", "temporal:10", "baseline:10", "multi_constraint:20", "temporal:20")


def specs_of(variant: Variant, training_seeds: list[int]) -> list[str]:
    return [variant.spec.format(seed=s, margin=_margin_option(s)) for s in training_seeds]


def _margin_option(training_seed: int) -> str:
    margin = RETUNED_MARGINS.get(training_seed)
    return "" if margin is None else f"stop_margin={margin:g},"


def checkpoint_of(spec: str) -> Path:
    return ROOT / spec.split("checkpoint=", 1)[1].split(",", 1)[0]


def _over_training(runs: list[list[float]]) -> list[float]:
    """Per test seed, the mean over the training seeds."""
    return [statistics.fmean(col) for col in zip(*runs, strict=True)]


def setting_rows(
    scenario: str,
    n: int,
    seeds: list[int],
    training_seeds: list[int],
    cache: EpisodeCache,
    variants: tuple[Variant, ...] = VARIANTS,
) -> list[dict[str, Any]]:
    """One row per variant of one setting (None where episodes are missing); the first
    variant is the base the others are compared with."""

    def per_test_seed(v: Variant, key: str) -> list[list[float]] | None:
        out = []
        for spec in specs_of(v, training_seeds):
            ms = [cached_metrics(cache, spec, scenario, n, s) for s in seeds]
            if any(m is None for m in ms):
                return None
            out.append([float(getattr(m, key)) for m in ms if m is not None])
        return out

    full_c = per_test_seed(variants[0], "completion_rate")
    full_e = per_test_seed(variants[0], "energy_wh")
    rows: list[dict[str, Any]] = []
    for v in variants:
        comp, energy = per_test_seed(v, "completion_rate"), per_test_seed(v, "energy_wh")
        lost = per_test_seed(v, "vehicles_lost")
        if comp is None or energy is None or lost is None:
            rows.append({"scenario": scenario, "n": n, "variant": v.name, "missing": True})
            continue
        by_training = [statistics.fmean(c) for c in comp]
        energy_by_training = [statistics.fmean(e) for e in energy]
        row: dict[str, Any] = {
            "scenario": scenario,
            "n": n,
            "variant": v.name,
            "completion_mean": statistics.fmean(by_training),
            "completion_std": statistics.stdev(by_training) if len(by_training) > 1 else 0.0,
            "energy_wh": statistics.fmean(energy_by_training),
            "energy_std": statistics.stdev(energy_by_training) if len(energy_by_training) > 1 else 0.0,
            "vehicles_lost": int(sum(sum(x) for x in lost)),
        }
        if v is not variants[0] and full_c is not None and full_e is not None:
            diffs = [a - b for a, b in zip(_over_training(comp), _over_training(full_c), strict=True)]
            ci = mean_interval(diffs)
            full_mean = statistics.fmean(_over_training(full_c))
            full_energy = statistics.fmean(_over_training(full_e))
            row.update(
                delta=ci.mean,
                delta_low=ci.low,
                delta_high=ci.high,
                degradation=(full_mean - row["completion_mean"]) / full_mean if full_mean else 0.0,
                energy_ratio=row["energy_wh"] / full_energy if full_energy else 0.0,
            )
        rows.append(row)
    return rows


def markdown(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| setting | variant | completion (± std over training seeds) | energy Wh | lost "
        "| Δ completion vs base [95 % CI] | degradation | energy ratio |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        setting = f"{r['scenario']} N={r['n']}"
        if r.get("missing"):
            lines.append(f"| {setting} | {r['variant']} | (missing episodes) | | | | | |")
            continue
        delta = degradation = ratio = "—"
        if "delta" in r:
            delta = f"{r['delta']:+.3f} [{r['delta_low']:+.3f}, {r['delta_high']:+.3f}]"
            degradation = f"{r['degradation']:+.3f}"
            ratio = f"{r['energy_ratio']:.2f}×"
        lines.append(
            f"| {setting} | {r['variant']} | {r['completion_mean']:.3f} ± {r['completion_std']:.3f} "
            f"| {r['energy_wh']:.0f} ± {r['energy_std']:.0f} | {r['vehicles_lost']} | {delta} "
            f"| {degradation} | {ratio} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--settings", nargs="+", default=list(DEFAULT_SETTINGS), help="SCENARIO:N ...")
    ap.add_argument("--seeds", default="2000-2029", help="test seeds")
    ap.add_argument("--training-seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument(
        "--family",
        choices=sorted(FAMILIES),
        default="shipped",
        help="which variant set: the shipped configuration's (default) or the fine-tuned one's rule ablation",
    )
    ap.add_argument(
        "--variants",
        nargs="+",
        default=None,
        metavar="NAME",
        help="play and tabulate only these variants of the family (its base always comes first)",
    )
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--cache", type=Path, default=ROOT / "experiments" / "results" / "baselines" / "episodes")
    ap.add_argument("--allow-stale", action="store_true", help="use episodes of another code version")
    ap.add_argument("--out", type=Path, default=None, help="write the Markdown table (and a .json) here")
    ap.add_argument("--table-only", action="store_true", help="play nothing; tabulate what is cached")
    a = ap.parse_args(argv)
    seeds = parse_seeds(a.seeds)
    settings = parse_settings(a.settings)
    family = FAMILIES[a.family]
    if a.variants is not None:
        names = [v.name for v in family]
        unknown = sorted(set(a.variants) - set(names))
        if unknown:
            ap.error(f"--variants: unknown {unknown}; the {a.family} family has {names}")
        family = (family[0], *(v for v in family[1:] if v.name in a.variants))
    specs = [spec for v in family for spec in specs_of(v, a.training_seeds)]
    missing = sorted(
        {str(checkpoint_of(spec)) for spec in specs if not (checkpoint_of(spec) / "manifest.json").is_file()}
    )
    if missing:
        ap.error(
            "checkpoints not trained yet: " + ", ".join(missing) + " (VARIANTS gives each one's command)"
        )
    cache = EpisodeCache(a.cache)
    wanted = [Job(spec, scenario, n, s) for spec in specs for scenario, n in settings for s in seeds]
    try:
        require_fresh(cache, wanted, a.allow_stale)
    except StaleCacheError as err:
        ap.error(str(err))
    started = time.perf_counter()
    played, failed = (0, {}) if a.table_only else run_missing(specs, settings, seeds, cache, a.jobs)
    if failed:
        print("failed: " + "; ".join(f"{k}: {why}" for k, why in failed.items()), file=sys.stderr)
    rows = [
        r
        for scenario, n in settings
        for r in setting_rows(scenario, n, seeds, a.training_seeds, cache, family)
    ]
    command = "python -m experiments.distilled_ablations " + " ".join(
        shlex.quote(x) for x in (argv or sys.argv[1:])
    )
    variants = "\n".join(
        f"- **{v.name}**: {v.change}." + (f" Trained by `{v.trained_by}`." if v.trained_by else "")
        for v in family
    )
    footer = (
        f"\n\nTest seeds {a.seeds}, training seeds {a.training_seeds}; played {played} episodes in "
        f"{time.perf_counter() - started:.0f} s.\nCommand: `{command}`\n\nVariants:\n{variants}\n"
    )
    text = versions_note(cache.versions(wanted)) + markdown(rows) + footer
    print(text)
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(text)
        a.out.with_suffix(".json").write_text(json.dumps({"command": command, "rows": rows}, indent=2) + "\n")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
