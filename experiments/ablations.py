"""Table 2 of the paper, on our simulator: AH-SMDP against its ablations and greedy.

Each variant is trained from scratch with the same seed and episode budget,
then evaluated with greedy decoding on held-out seeds; the greedy dispatcher
runs on the same seeds. Results go to a JSON file and a Markdown table.

    .venv/bin/python experiments/ablations.py --episodes 1000 --seed 0 --out experiments/results/ablations

Variants: ahsmdp (async, adaptive reward, masking, QMIX), barrier (the
paper's alignment), h-smdp (static reward weights), a-smdp (no mixer:
independent SMDP Q-learning), ah-mdp (fixed-step decisions), no-masking; and
for the paper's Fig. 10 sensitivity, the full model with one adaptive-reward
parameter changed: `kappa_e=X` (κ_e, default 5) or `rho_threshold=X` (ρ_threshold,
default 0.6), e.g. `--variants kappa_e=8 rho_threshold=0.4`.
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from policies.ahsmdp.config import TrainConfig
from policies.envs.smdp import Alignment, EnvConfig
from policies.masking import MaskingConfig
from policies.observation import FeatureConfig
from policies.reward import RewardConfig

VARIANTS: dict[str, dict[str, Any]] = {
    "ahsmdp": {},
    "barrier": {"alignment": Alignment.BARRIER},
    "h-smdp": {"adaptive": False},
    "a-smdp": {"hierarchy": False},
    "ah-mdp": {"alignment": Alignment.FIXED},
    "no-masking": {"masking": False},
}
# One reward parameter of the full model changed (the sensitivity analysis of Fig. 10).
SENSITIVITY_PARAMETERS = ("kappa_e", "rho_threshold")
_SENSITIVITY = re.compile(rf"^({'|'.join(SENSITIVITY_PARAMETERS)})=([0-9]*\.?[0-9]+)$")


def variant(name: str) -> dict[str, Any]:
    """The changes a variant makes to the full model; ValueError naming the valid forms."""
    if name in VARIANTS:
        return VARIANTS[name]
    match = _SENSITIVITY.match(name)
    if match is None:
        raise ValueError(
            f"unknown variant {name!r}: expected one of {', '.join(VARIANTS)} "
            f"or PARAM=VALUE with PARAM in {', '.join(SENSITIVITY_PARAMETERS)}"
        )
    return {"reward": {match.group(1): float(match.group(2))}}


def variant_config(name: str, scenario: str, n: int, seed: int, episodes: int) -> TrainConfig:
    v = variant(name)
    masking = v.get("masking", True)
    return TrainConfig(
        env=EnvConfig(
            scenario=scenario,
            n=n,
            alignment=v.get("alignment", Alignment.ASYNC),
            features=FeatureConfig(masking=masking),
            reward=RewardConfig(adaptive=v.get("adaptive", True), **v.get("reward", {})),
            masking=MaskingConfig(enabled=masking),
        ),
        hierarchy=v.get("hierarchy", True),
        seed=seed,
        episodes=episodes,
    )


def variant_dir(name: str) -> str:
    """The folder a variant trains into (a name like `kappa_e=8` made path-safe)."""
    return re.sub(r"[^A-Za-z0-9_.+-]", "_", name)


def train_variant(
    name: str, scenario: str, n: int, seed: int, episodes: int, out_dir: Path, command: str
) -> float:
    """Train (or resume) one variant into `out_dir`; the training wall time in seconds."""
    from policies.ahsmdp.train import Trainer

    trainer = Trainer(variant_config(name, scenario, n, seed, episodes), out_dir, command=command)
    trainer.resume_if_possible()
    trainer.train()
    return float(trainer.wall_s)


def variant_command(name: str, scenario: str, n: int, seed: int, episodes: int, out: Path | str) -> str:
    """The command that trains this variant alone into `out/<name>`."""
    return shlex.join(
        [
            "python",
            "experiments/ablations.py",
            "--variants",
            name,
            "--scenario",
            scenario,
            "--n",
            str(n),
            "--episodes",
            str(episodes),
            "--seed",
            str(seed),
            "--out",
            str(out),
        ]
    )


def run_variant(args: tuple[str, str, int, int, int, str, list[int]]) -> dict[str, Any]:
    name, scenario, n, seed, episodes, out, eval_seeds = args
    from policies.registry import load
    from policies.sim.evaluate import evaluate
    from policies.sim.metrics import aggregate

    out_dir = Path(out) / variant_dir(name)
    started = time.perf_counter()
    wall = train_variant(
        name, scenario, n, seed, episodes, out_dir, variant_command(name, scenario, n, seed, episodes, out)
    )
    stats = aggregate(evaluate(lambda: load(out_dir), scenario, n, eval_seeds))
    return {
        "variant": name,
        "train_wall_s": wall,
        "this_run_s": time.perf_counter() - started,
        **{k: {"mean": s.mean, "std": s.std} for k, s in stats.items()},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--variants", nargs="+", default=list(VARIANTS), help="names, or kappa_e=X / rho_threshold=X"
    )
    ap.add_argument("--scenario", default="multi_constraint")
    ap.add_argument("--n", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--eval-seeds", default="100-104")
    ap.add_argument("--jobs", type=int, default=1, help="variants trained in parallel (one core each)")
    ap.add_argument("--out", default="experiments/results/ablations")
    a = ap.parse_args()
    for name in a.variants:
        try:
            variant(name)
        except ValueError as err:
            ap.error(str(err))
    from policies.greedy import GreedyPolicy
    from policies.sim.evaluate import evaluate, parse_seeds
    from policies.sim.metrics import aggregate

    seeds = parse_seeds(a.eval_seeds)
    jobs = [(v, a.scenario, a.n, a.seed, a.episodes, a.out, seeds) for v in a.variants]
    with ProcessPoolExecutor(max_workers=a.jobs) as pool:
        results = list(pool.map(run_variant, jobs))
    greedy = aggregate(evaluate(GreedyPolicy, a.scenario, a.n, seeds))
    results.append(
        {
            "variant": "greedy",
            "train_wall_s": 0.0,
            **{k: {"mean": s.mean, "std": s.std} for k, s in greedy.items()},
        }
    )
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"scenario": a.scenario, "n": a.n, "seed": a.seed, "episodes": a.episodes, "eval_seeds": seeds}
    (out / "results.json").write_text(json.dumps({"meta": meta, "results": results}, indent=2) + "\n")
    lines = [
        f"{a.scenario}, N={a.n}, train seed {a.seed}, {a.episodes} episodes, eval seeds {a.eval_seeds}",
        "",
        "| variant | completion | failure | energy Wh | makespan s | lost | train wall s |",
        "|---|---|---|---|---|---|---|",
    ]

    def ms(r: dict[str, Any], k: str, fmt: str = ".3f") -> str:
        return f"{r[k]['mean']:{fmt}} ± {r[k]['std']:{fmt}}"

    for r in results:
        lines.append(
            f"| {r['variant']} | {ms(r, 'completion_rate')} | {ms(r, 'failure_rate')} "
            f"| {ms(r, 'energy_wh', '.0f')} | {ms(r, 'makespan_s', '.0f')} "
            f"| {ms(r, 'vehicles_lost', '.1f')} | {r['train_wall_s']:.0f} |"
        )
    (out / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
