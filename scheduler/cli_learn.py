"""`uavsched train` and `uavsched evaluate`: the researcher's commands.

Registered on the main typer app by `scheduler.cli`; torch is imported only
when one of them runs, so the daemon's commands start fast.
"""

from __future__ import annotations

import json
import shlex
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from mock_vehicle.scenarios import (
    MAX_FLEET_SIZE,
    MIN_FLEET_SIZE,
    UnknownScenarioError,
    builtin_scenario_names,
)
from policies.envs.smdp import Alignment
from policies.errors import PolicyLoadError
from policies.registry import UnknownPolicyError, load
from policies.sim.evaluate import evaluate, parse_seeds
from policies.sim.metrics import aggregate

out = Console(soft_wrap=True)
err = Console(stderr=True, soft_wrap=True)

Fail = Callable[[str], typer.Exit]


def _check_scenario(name: str, n: int, fail: Fail) -> None:
    if name not in builtin_scenario_names():
        raise fail(str(UnknownScenarioError(name)))
    if not MIN_FLEET_SIZE <= n <= MAX_FLEET_SIZE:
        raise fail(f"fleet size must be in [{MIN_FLEET_SIZE}, {MAX_FLEET_SIZE}], got {n}")


def register(app: typer.Typer, fail: Fail) -> None:
    @app.command()
    def train(
        out_dir: Annotated[
            Path, typer.Option("--out", help="Checkpoint directory (resumed if it holds one).")
        ],
        algo: Annotated[str, typer.Option("--algo", help="Learning algorithm (ahsmdp).")] = "ahsmdp",
        scenario: Annotated[
            str, typer.Option("--scenario", help="Built-in training scenario.")
        ] = "multi_constraint",
        n: Annotated[int, typer.Option("--n", help="Fleet size in training.")] = 10,
        seed: Annotated[int, typer.Option("--seed", help="Seed of the networks and of exploration.")] = 0,
        alignment: Annotated[
            Alignment,
            typer.Option("--alignment", help="Decision epochs: async, barrier (the paper) or fixed."),
        ] = Alignment.ASYNC,
        episodes: Annotated[int, typer.Option("--episodes", help="Training episodes.")] = 1500,
        no_adaptive_reward: Annotated[
            bool, typer.Option("--no-adaptive-reward", help="H-SMDP ablation: static reward weights.")
        ] = False,
        no_hierarchy: Annotated[
            bool,
            typer.Option("--no-hierarchy", help="A-SMDP ablation: independent SMDP Q-learning, no mixer."),
        ] = False,
        no_masking: Annotated[
            bool, typer.Option("--no-masking", help="Ablation: no safety/deadline masks.")
        ] = False,
        no_micro: Annotated[
            bool, typer.Option("--no-micro", help="Fly legs at cruise, no micro level.")
        ] = False,
        demo_episodes: Annotated[
            int,
            typer.Option("--demo-episodes", help="Warm start: first episodes behave as the greedy policy."),
        ] = 0,
        updates_per_episode: Annotated[
            int, typer.Option("--updates-per-episode", help="Macro gradient steps after each episode.")
        ] = 2,
        threads: Annotated[int, typer.Option("--threads", help="Torch CPU threads.")] = 1,
    ) -> None:
        """Train an AH-SMDP policy in the fast simulator; writes checkpoints and metrics.csv into --out."""
        if algo != "ahsmdp":
            raise fail(f"unknown algorithm {algo!r}; available: ahsmdp")
        _check_scenario(scenario, n, fail)
        if episodes < 1:
            raise fail("--episodes must be at least 1")
        from pydantic import ValidationError

        from policies.ahsmdp.config import TrainConfig
        from policies.ahsmdp.train import Trainer, TrainingError
        from policies.envs.smdp import EnvConfig
        from policies.features import FeatureConfig
        from policies.masking import MaskingConfig
        from policies.reward import RewardConfig

        try:
            config = TrainConfig(
                env=EnvConfig(
                    scenario=scenario,
                    n=n,
                    alignment=alignment,
                    micro=not no_micro,
                    features=FeatureConfig(masking=not no_masking),
                    reward=RewardConfig(adaptive=not no_adaptive_reward),
                    masking=MaskingConfig(enabled=not no_masking),
                ),
                hierarchy=not no_hierarchy,
                seed=seed,
                episodes=episodes,
                demo_episodes=demo_episodes,
                updates_per_episode=updates_per_episode,
                torch_threads=threads,
            )
        except ValidationError as e:
            raise fail(str(e)) from e
        command = "uavsched " + " ".join(shlex.quote(a) for a in sys.argv[1:])
        trainer = Trainer(config, out_dir, command=command)
        try:
            resumed = trainer.resume_if_possible()
        except (TrainingError, PolicyLoadError) as e:
            raise fail(str(e)) from e
        if resumed:
            out.print(f"resuming {out_dir} at episode {trainer.episode}")
        progress = Progress(
            TextColumn("[bold]train[/]"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("return {task.fields[ret]:>8}  completion {task.fields[completion]:>5}"),
            TextColumn("lost {task.fields[lost]}"),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            console=out,
        )
        with progress:
            task = progress.add_task(
                "train", total=episodes, completed=trainer.episode, ret="-", completion="-", lost="-"
            )
            window: list[tuple[float, float, int]] = []

            def on_episode(e: object) -> None:
                from policies.ahsmdp.train import EpisodeLog

                if not isinstance(e, EpisodeLog):
                    return
                window.append((e.ret, e.completion_rate, e.vehicles_lost))
                del window[:-20]
                k = len(window)
                progress.update(
                    task,
                    advance=1,
                    ret=f"{sum(w[0] for w in window) / k:.2f}",
                    completion=f"{sum(w[1] for w in window) / k:.2f}",
                    lost=f"{sum(w[2] for w in window) / k:.1f}",
                )

            try:
                trainer.train(on_episode)
            except KeyboardInterrupt:
                progress.stop()
                trainer.save({})
                err.print(f"interrupted at episode {trainer.episode}; checkpoint saved in {out_dir}")
                raise typer.Exit(code=130) from None
        out.print(f"trained {trainer.episode} episodes in {trainer.wall_s:.0f} s; checkpoint: {out_dir}")

    @app.command("evaluate")
    def evaluate_cmd(
        policy: Annotated[str, typer.Option("--policy", help="Policy name (greedy) or checkpoint path.")],
        scenario: Annotated[str, typer.Option("--scenario", help="Built-in scenario.")] = "multi_constraint",
        n: Annotated[int, typer.Option("--n", help="Fleet size.")] = 10,
        seeds: Annotated[str, typer.Option("--seeds", help="Held-out seeds: 100-104, or 1,2,3.")] = "100-104",
        as_json: Annotated[
            bool, typer.Option("--json", help="End with one JSON object of the metrics.")
        ] = False,
    ) -> None:
        """Greedy decoding on held-out seeds: the foundation's metrics, mean ± std."""
        _check_scenario(scenario, n, fail)
        try:
            seed_list = parse_seeds(seeds)
        except ValueError as e:
            raise fail(str(e)) from e
        try:
            first = load(policy)
        except (UnknownPolicyError, PolicyLoadError) as e:
            raise fail(str(e)) from e
        name = first.name
        runs = evaluate(lambda: load(policy), scenario, n, seed_list)
        stats = aggregate(runs)
        keys = (
            "completion_rate",
            "failure_rate",
            "energy_wh",
            "makespan_s",
            "vehicles_lost",
            "tasks_expired",
        )
        if as_json:
            payload = {
                "policy": name,
                "policy_arg": policy,
                "scenario": scenario,
                "n": n,
                "seeds": seed_list,
                **{k: {"mean": stats[k].mean, "std": stats[k].std} for k in stats},
                "per_seed": [r.as_dict() for r in runs],
            }
            typer.echo(json.dumps(payload))
            return
        table = Table(title=f"{name} on {scenario}, N={n}, seeds {seeds}")
        table.add_column("metric")
        table.add_column("mean ± std", justify="right")
        for k in keys:
            table.add_row(k, f"{stats[k].mean:.3f} ± {stats[k].std:.3f}")
        out.print(table)
