"""`uavsched train` and `uavsched evaluate`: the researcher's commands.

Registered on the main typer app by `scheduler.cli`; torch is imported only
when one of them runs, so the daemon's commands start fast.
"""

from __future__ import annotations

import json
import shlex
import sys
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from mock_vehicle.scenarios import (
    MAX_FLEET_SIZE,
    MIN_FLEET_SIZE,
    UnknownScenarioError,
    scenario_names,
)
from policies.envs.smdp import Alignment
from policies.errors import PolicyLoadError
from policies.registry import POLICY_HELP, UnknownPolicyError, load
from policies.sim.evaluate import parse_seeds
from policies.sim.metrics import EpisodeMetrics, aggregate
from policies.sim.paired import PairedComparison, compare, evaluate_spec

out = Console(soft_wrap=True)
err = Console(stderr=True, soft_wrap=True)

Fail = Callable[[str], typer.Exit]


def _check_scenario(name: str, n: int, fail: Fail) -> None:
    if name not in scenario_names():
        raise fail(str(UnknownScenarioError(name)))
    if not MIN_FLEET_SIZE <= n <= MAX_FLEET_SIZE:
        raise fail(f"fleet size must be in [{MIN_FLEET_SIZE}, {MAX_FLEET_SIZE}], got {n}")


TRAIN_ALGOS = ("ahsmdp", "mappo", "ippo", "smdp")


class EvalEngine(StrEnum):
    """What plays the episodes of `uavsched evaluate`."""

    event = "event"
    daemon = "daemon"


@dataclass(frozen=True)
class _EngineRun:
    """`evaluate`'s episodes by one engine, serially, on a process pool or on Ray."""

    engine: EvalEngine
    speedup: float
    jobs: int
    ray_address: str | None

    @property
    def label(self) -> dict[str, Any]:
        """The engine as the output names it."""
        if self.engine is EvalEngine.event:
            return {"engine": "event"}
        return {"engine": "daemon", "speedup": self.speedup}

    @property
    def _plain(self) -> bool:
        # The event engine without Ray: the simulator's own pool (policies.sim.paired).
        return self.engine is EvalEngine.event and self.ray_address is None

    def evaluate(self, spec: str, scenario: str, n: int, seeds: list[int]) -> list[EpisodeMetrics]:
        if self._plain:
            return evaluate_spec(spec, scenario, n, seeds, self.jobs)
        from scheduler.daemon_engine import evaluate_engine

        return evaluate_engine(
            self.engine.value, spec, scenario, n, seeds, speedup=self.speedup, workers=self.jobs,
            ray_address=self.ray_address,
        )  # fmt: skip

    def compare(self, a: str, b: str, scenario: str, n: int, seeds: list[int]) -> PairedComparison:
        if self._plain:
            return compare(a, b, scenario, n, seeds, self.jobs)
        from scheduler.daemon_engine import compare_engine

        return compare_engine(
            self.engine.value, a, b, scenario, n, seeds, speedup=self.speedup, workers=self.jobs,
            ray_address=self.ray_address,
        )  # fmt: skip


def _engine_runner(
    engine: EvalEngine, speedup: float | None, jobs: int, ray_address: str | None, fail: Fail
) -> _EngineRun:
    from scheduler.demo.options import DEFAULT_SPEEDUP, MAX_SPEEDUP, MIN_SPEEDUP

    if speedup is not None and engine is not EvalEngine.daemon:
        raise fail("--speedup applies to --engine daemon only")
    chosen = DEFAULT_SPEEDUP if speedup is None else speedup
    if not MIN_SPEEDUP <= chosen <= MAX_SPEEDUP:
        raise fail(f"--speedup must be in [{MIN_SPEEDUP:g}, {MAX_SPEEDUP:g}], got {chosen:g}")
    return _EngineRun(engine, chosen, jobs, ray_address)


def _inapplicable_options(
    algo: str, *, no_hierarchy: bool, no_micro: bool, demo_episodes: int, updates_per_episode: int | None
) -> str | None:
    """The first option given that the algorithm has no use for (None: all apply)."""
    if algo == "ahsmdp":
        return None
    if no_hierarchy:
        return "--no-hierarchy"
    if no_micro:
        return f"--no-micro ({algo} has no micro level)"
    if demo_episodes:
        return "--demo-episodes"
    if updates_per_episode is not None and algo in ("mappo", "ippo"):
        return "--updates-per-episode (PPO updates every rollout)"
    return None


def _train_config(
    algo: str,
    scenario: str,
    n: int,
    seed: int,
    alignment: Alignment | None,
    episodes: int,
    *,
    adaptive: bool,
    hierarchy: bool,
    masking: bool,
    micro: bool,
    demo_episodes: int,
    updates_per_episode: int | None,
    threads: int,
) -> Any:
    """The typed configuration of `algo` (pydantic validates every field here, before training)."""
    from policies.ahsmdp.config import TrainConfig
    from policies.envs.smdp import EnvConfig
    from policies.masking import MaskingConfig
    from policies.observation import FeatureConfig
    from policies.ppo.config import PpoConfig
    from policies.reward import RewardConfig
    from policies.smdp_flat.config import FlatSmdpConfig

    ppo = algo in ("mappo", "ippo")
    default_alignment = Alignment.FIXED if ppo else Alignment.ASYNC
    env = EnvConfig(
        scenario=scenario,
        n=n,
        alignment=alignment or default_alignment,
        micro=micro and algo == "ahsmdp",
        features=FeatureConfig(masking=masking),
        reward=RewardConfig(adaptive=adaptive),
        masking=MaskingConfig(enabled=masking),
    )
    common: dict[str, Any] = {"env": env, "seed": seed, "episodes": episodes, "torch_threads": threads}
    updates = 2 if updates_per_episode is None else updates_per_episode
    if ppo:
        return PpoConfig(algo=algo, **common)
    if algo == "smdp":
        return FlatSmdpConfig(updates_per_episode=updates, **common)
    return TrainConfig(
        hierarchy=hierarchy, demo_episodes=demo_episodes, updates_per_episode=updates, **common
    )


def _trainer(config: Any, out_dir: Path, command: str) -> Any:
    from policies.ahsmdp.train import Trainer
    from policies.ppo.config import PpoConfig
    from policies.ppo.train import PpoTrainer
    from policies.smdp_flat.config import FlatSmdpConfig
    from policies.smdp_flat.train import FlatSmdpTrainer

    if isinstance(config, PpoConfig):
        return PpoTrainer(config, out_dir, command=command)
    if isinstance(config, FlatSmdpConfig):
        return FlatSmdpTrainer(config, out_dir, command=command)
    return Trainer(config, out_dir, command=command)


def register(app: typer.Typer, fail: Fail) -> None:
    """Add `train` and `evaluate` to the main app."""
    _register_train(app, fail)
    _register_evaluate(app, fail)


def _register_train(app: typer.Typer, fail: Fail) -> None:
    @app.command()
    def train(
        out_dir: Annotated[
            Path, typer.Option("--out", help="Checkpoint directory (resumed if it holds one).")
        ],
        algo: Annotated[
            str, typer.Option("--algo", help="Learning algorithm: ahsmdp, mappo, ippo or smdp.")
        ] = "ahsmdp",
        scenario: Annotated[
            str, typer.Option("--scenario", help="Built-in training scenario.")
        ] = "multi_constraint",
        n: Annotated[int, typer.Option("--n", help="Fleet size in training.")] = 10,
        seed: Annotated[int, typer.Option("--seed", help="Seed of the networks and of exploration.")] = 0,
        alignment: Annotated[
            Alignment | None,
            typer.Option(
                "--alignment",
                help="Decision epochs: async, barrier (the paper) or fixed. "
                "Default: fixed for mappo/ippo, async otherwise.",
            ),
        ] = None,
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
            bool, typer.Option("--no-micro", help="Fly legs at cruise, no micro level (ahsmdp).")
        ] = False,
        demo_episodes: Annotated[
            int,
            typer.Option("--demo-episodes", help="Warm start: first episodes behave as the greedy policy."),
        ] = 0,
        updates_per_episode: Annotated[
            int | None,
            typer.Option(
                "--updates-per-episode", help="Macro gradient steps after each episode (ahsmdp, smdp; 2)."
            ),
        ] = None,
        threads: Annotated[int, typer.Option("--threads", help="Torch CPU threads.")] = 1,
    ) -> None:
        """Train a policy (AH-SMDP or a learned baseline) in the fast simulator; writes checkpoints
        and metrics.csv into --out."""
        if algo not in TRAIN_ALGOS:
            raise fail(f"unknown algorithm {algo!r}; available: {', '.join(TRAIN_ALGOS)}")
        _check_scenario(scenario, n, fail)
        if episodes < 1:
            raise fail("--episodes must be at least 1")
        inapplicable = _inapplicable_options(
            algo, no_hierarchy=no_hierarchy, no_micro=no_micro, demo_episodes=demo_episodes,
            updates_per_episode=updates_per_episode,
        )  # fmt: skip
        if inapplicable:
            raise fail(f"{inapplicable} does not apply to --algo {algo}")
        from pydantic import ValidationError

        try:
            config = _train_config(
                algo, scenario, n, seed, alignment, episodes,
                adaptive=not no_adaptive_reward, hierarchy=not no_hierarchy, masking=not no_masking,
                micro=not no_micro, demo_episodes=demo_episodes, updates_per_episode=updates_per_episode,
                threads=threads,
            )  # fmt: skip
        except ValidationError as e:
            raise fail(str(e)) from e
        _run_training(config, out_dir, episodes, fail)


def _run_training(config: Any, out_dir: Path, episodes: int, fail: Fail) -> None:
    """Resume or start the trainer of `config` in `out_dir` and train it to `episodes`, with a
    progress bar; Ctrl-C saves a checkpoint and exits 130."""
    from policies.ahsmdp.train import TrainingError

    command = "uavsched " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    trainer = _trainer(config, out_dir, command)
    try:
        resumed = trainer.resume_if_possible()
    except (TrainingError, PolicyLoadError) as e:
        raise fail(str(e)) from e
    start = trainer.episode
    if resumed:
        out.print(f"resuming {out_dir} at episode {start}")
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
        task = progress.add_task("train", total=episodes, completed=start, ret="-", completion="-", lost="-")
        try:
            trainer.train(_progress_updater(progress, task))
        except KeyboardInterrupt:
            progress.stop()
            trainer.save({})
            err.print(f"interrupted at episode {trainer.episode}; checkpoint saved in {out_dir}")
            raise typer.Exit(code=130) from None
    done = trainer.episode - start
    if done == 0:
        out.print(f"trained no episodes: the checkpoint in {out_dir} holds {trainer.episode} already")
    elif resumed:
        out.print(
            f"trained {done} episodes, {start + 1}-{trainer.episode}, {trainer.wall_s:.0f} s of training "
            f"in all; checkpoint: {out_dir}"
        )
    else:
        out.print(f"trained {done} episodes in {trainer.wall_s:.0f} s; checkpoint: {out_dir}")


def _progress_updater(progress: Progress, task: TaskID) -> Callable[[object], None]:
    """The trainer's per-episode callback: the bar advances and shows the last 20 episodes'
    mean return, completion and losses."""
    window: list[tuple[float, float, int]] = []

    def on_episode(e: object) -> None:
        from policies.train_loop import EpisodeLog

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

    return on_episode


def _register_evaluate(app: typer.Typer, fail: Fail) -> None:
    @app.command("evaluate")
    def evaluate_cmd(
        policy: Annotated[str, typer.Option("--policy", help=POLICY_HELP)],
        scenario: Annotated[str, typer.Option("--scenario", help="Built-in scenario.")] = "multi_constraint",
        n: Annotated[int, typer.Option("--n", help="Fleet size.")] = 10,
        seeds: Annotated[str, typer.Option("--seeds", help="Held-out seeds: 100-104, or 1,2,3.")] = "100-104",
        against: Annotated[
            str | None,
            typer.Option("--against", help="Paired: a second policy on the same seeds (A − B reported)."),
        ] = None,
        jobs: Annotated[
            int, typer.Option("--jobs", help="Episodes in parallel (worker processes); 1 = serial.")
        ] = 1,
        engine: Annotated[
            EvalEngine,
            typer.Option(
                "--engine",
                help="event (the fast simulator) or daemon (the daemon flying mock PX4 vehicles over "
                "MAVLink, tasks over MQTT: docs/experiments.md, 'Daemon in the loop').",
            ),
        ] = EvalEngine.event,
        speedup: Annotated[
            float | None,
            typer.Option("--speedup", help="--engine daemon: mission seconds per wall second (100)."),
        ] = None,
        ray_address: Annotated[
            str | None,
            typer.Option(
                "--ray-address",
                help="Run the episodes on Ray: 'local' (a local instance, --jobs CPUs), 'auto' or "
                "HOST:PORT (needs the uavsched[ray] extra).",
            ),
        ] = None,
        as_json: Annotated[
            bool, typer.Option("--json", help="End with one JSON object of the metrics.")
        ] = False,
    ) -> None:
        """Greedy decoding on held-out seeds: mean ± std, or with --against the paired difference
        (mean, 95 % Student-t interval, wins/ties/losses). Both policies by the same --engine."""
        _check_scenario(scenario, n, fail)
        if jobs < 1:
            raise fail("--jobs must be at least 1")
        try:
            seed_list = parse_seeds(seeds)
        except ValueError as e:
            raise fail(str(e)) from e
        run = _engine_runner(engine, speedup, jobs, ray_address, fail)
        specs = [policy] if against is None else [policy, against]
        try:
            names = [load(spec).name for spec in specs]
        except (UnknownPolicyError, PolicyLoadError) as e:
            raise fail(str(e)) from e
        try:
            if against is not None:
                comparison = run.compare(policy, against, scenario, n, seed_list)
                _print_paired(comparison, names, seeds, as_json, run.label)
                return
            runs = run.evaluate(policy, scenario, n, seed_list)
        except RuntimeError as e:  # the daemon engine's failures, Ray missing
            raise fail(str(e)) from e
        _print_single(runs, names[0], policy, scenario, n, seed_list, seeds, as_json, run.label)


_SINGLE_KEYS = (
    "completion_rate",
    "failure_rate",
    "energy_wh",
    "makespan_s",
    "vehicles_lost",
    "tasks_expired",
)


def _print_single(
    runs: list[EpisodeMetrics],
    name: str,
    policy: str,
    scenario: str,
    n: int,
    seed_list: list[int],
    seeds: str,
    as_json: bool,
    engine: dict[str, Any],
) -> None:
    stats = aggregate(runs)
    if as_json:
        payload = {
            "policy": name,
            "policy_arg": policy,
            "scenario": scenario,
            "n": n,
            "seeds": seed_list,
            **engine,
            **{k: {"mean": stats[k].mean, "std": stats[k].std} for k in stats},
            "per_seed": [r.as_dict() for r in runs],
        }
        typer.echo(json.dumps(payload))
        return
    table = Table(title=f"{name} on {scenario}, N={n}, seeds {seeds}{_engine_title(engine)}")
    table.add_column("metric")
    table.add_column("mean ± std", justify="right")
    for k in _SINGLE_KEYS:
        table.add_row(k, f"{stats[k].mean:.3f} ± {stats[k].std:.3f}")
    out.print(table)


def _engine_title(engine: dict[str, Any]) -> str:
    return f", daemon in the loop at {engine['speedup']:g}×" if engine["engine"] == "daemon" else ""


def _print_paired(
    c: PairedComparison, names: list[str], seeds: str, as_json: bool, engine: dict[str, Any]
) -> None:
    if as_json:
        typer.echo(json.dumps({"names": names, **engine, **c.as_dict()}))
        return
    d = c.as_dict()
    table = Table(
        title=f"{c.policy_a} − {c.policy_b} on {c.scenario}, N={c.n}, seeds {seeds} (paired)"
        + _engine_title(engine)
    )
    for col in ("metric", "A", "B", "A − B", "95 % CI (Student t)"):
        table.add_column(col, justify="left" if col == "metric" else "right")
    for key, label, fmt in (
        ("completion_rate", "completion", "{:.3f}"),
        ("energy_wh", "energy Wh", "{:.0f}"),
    ):
        diff = c.completion_diff if key == "completion_rate" else c.energy_diff_wh
        table.add_row(
            label,
            fmt.format(d["a"][key]),
            fmt.format(d["b"][key]),
            ("{:+" + fmt[2:]).format(diff.mean),
            f"[{fmt.format(diff.low)}, {fmt.format(diff.high)}]",
        )
    for key, label in (("vehicles_lost", "vehicles lost"), ("invalid_actions", "invalid actions")):
        table.add_row(label, f"{d['a'][key]:.2f}", f"{d['b'][key]:.2f}", "", "")
    out.print(table)
    out.print(f"wins / ties / losses of A on completed tasks: {d['wins']} / {d['ties']} / {d['losses']}")
