"""Named sweeps: the tables a profile fills, each a set of jobs (what `experiments.runner`
runs and `experiments.report` writes up).

A profile is a list of tables. A `Table` plays policies × settings × seeds (episode
jobs) and pairs every policy with a reference on the same seeds; a `TrainedTable`
first trains AH-SMDP variants (`experiments.train_jobs`, one job per variant and
training seed), then plays each checkpoint on its settings and seeds. Every job is
independent and skipped when its result is in OUT (its episode cache, or a training's
job.json), so a profile interrupted (or run in parts) is finished by running the same
command again.

- `quick` is the whole pipeline on a tiny budget (a few short episodes on validation
  seeds, two 3-episode trainings): it exists so that jobs, workers, result files and
  the report can be run end to end in a test and in a minute by hand.
- `paper` is the paper's §4 side by side (`reports/README.md`, docs/experiments.md):
  its Fig. 6/7 (every scenario × every algorithm), Fig. 8 (fleet size), Table 2
  (ablations, three training seeds), Fig. 10 (κ_e and ρ_threshold) and Fig. 11/12
  (training curves), all on the test seeds 2000–2004 that nothing was tuned on.
- `evrptw` holds the schedulers against Schneider, Stenger & Goeke's (2014) E-VRPTW
  instances (`experiments.evrptw_bench`): all 36 small ones and a set of the 100-customer
  ones, static and dynamic, with the best-known solution's fleet; tasks served and the
  distance flown against the best-known distance.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from experiments.daemon_parity import SETTINGS as DAEMON_SETTINGS
from experiments.daemon_parity import VALIDATION_SEEDS, DaemonParityTable, seed_text
from experiments.evrptw_bench import EvrptwTable, small_instances
from experiments.jobs import Job, grid
from experiments.sweep import AnyJob, is_done
from experiments.train_jobs import TrainJob

Figure = Literal["none", "bars", "scale"]


@dataclass(frozen=True)
class Table:
    """policies × (scenario, N) × seeds, each paired with `reference` on the same seeds."""

    name: str
    title: str
    policies: tuple[str, ...]
    settings: tuple[tuple[str, int], ...]
    seeds: tuple[int, ...]
    reference: str
    figure: Figure = "none"
    note: str = ""

    def jobs(self, out: Path, train: bool = True) -> list[AnyJob]:
        return list(grid(self.policies, self.settings, self.seeds))


@dataclass(frozen=True)
class TrainedTable:
    """AH-SMDP variants trained on `train` (scenario, N) with each training seed for
    `episodes` episodes, the final checkpoints played on `settings` × `seeds`.

    `kind` says how the report reads it: "ablation" (Table 2: one row per variant,
    degradation against `reference`) or "sensitivity" (Fig. 10: the variants are
    values of one parameter, `reference` is the default value's variant)."""

    name: str
    title: str
    variants: tuple[str, ...]
    reference: str
    train: tuple[str, int]
    train_seeds: tuple[int, ...]
    episodes: int
    settings: tuple[tuple[str, int], ...]
    seeds: tuple[int, ...]
    kind: Literal["ablation", "sensitivity"] = "ablation"
    note: str = ""

    def train_job(self, variant: str, train_seed: int) -> TrainJob:
        scenario, n = self.train
        return TrainJob(variant, scenario, n, train_seed, self.episodes)

    def train_jobs(self) -> list[TrainJob]:
        return [self.train_job(v, s) for v in self.variants for s in self.train_seeds]

    def episode(self, out: Path, variant: str, train_seed: int, scenario: str, n: int, seed: int) -> Job:
        return self.train_job(variant, train_seed).policy_job(out, scenario, n, seed)

    def jobs(self, out: Path, train: bool = True) -> list[AnyJob]:
        """The training jobs and their checkpoints' episodes; with `train` False, only the
        episodes of the checkpoints already trained (their training jobs count as done)."""
        trains = [t for t in self.train_jobs() if train or is_done(t, out)]
        jobs: list[AnyJob] = list(trains)
        for t in trains:
            jobs += [t.policy_job(out, s, n, seed) for s, n in self.settings for seed in self.seeds]
        return jobs


AnyTable = Table | TrainedTable | EvrptwTable | DaemonParityTable


@dataclass(frozen=True)
class Profile:
    name: str
    description: str
    tables: tuple[AnyTable, ...]
    cli: tuple[str, ...] = ()
    """The command that makes it, up to its --out, when not `uavsched experiments --profile NAME`."""

    def jobs(self, out: Path, only: Sequence[str] | None = None, train: bool = True) -> list[AnyJob]:
        """Every job of the profile (of the tables named in `only`, when given; without the
        trainings not yet done and their episodes when `train` is False)."""
        unknown = sorted(set(only or ()) - {t.name for t in self.tables})
        if unknown:
            raise ValueError(
                f"profile {self.name!r} has no table {', '.join(unknown)} "
                f"(tables: {', '.join(t.name for t in self.tables)})"
            )
        seen: dict[str, AnyJob] = {}
        for table in self.tables:
            if only and table.name not in only:
                continue
            for job in table.jobs(out, train):
                seen.setdefault(job.key, job)
        return list(seen.values())


TEST_SEEDS = tuple(range(2000, 2005))
TRAIN_SEEDS = (0, 1, 2)
SCENARIOS = ("baseline", "temporal", "multi_constraint")
_RULES = "defer=600,defer_task=30,last_call=30"
# The distilled allocator trained three ways, each with three training seeds (docs/distilled.md):
# DAgger on the paper's scenarios (each with its re-tuned stop margin and the shipped rules),
# those fine-tuned by the SMDP objective (issue #25; their manifests carry margin and rules),
# and DAgger with the E-VRPTW-like family added (experiments/results/distilled-family).
DAGGER_TRAINED = tuple(
    f"distilled:checkpoint=experiments/results/distilled/checkpoints/seed-{seed},micro=pretrained,"
    f"stop_margin={margin},{_RULES}"
    for seed, margin in ((0, -3), (1, -3), (2, -2))
)
FINETUNED = tuple(
    f"distilled:checkpoint=experiments/results/finetune/seed-{seed},micro=pretrained" for seed in TRAIN_SEEDS
)
FAMILY_TRAINED = tuple(
    f"distilled:checkpoint=experiments/results/distilled-family/checkpoints/seed-{seed},micro=pretrained,"
    f"stop_margin={margin},{_RULES}"
    for seed, margin in ((0, -5), (1, -2), (2, -5))
)
ALGORITHMS = (
    "pretrained",  # AH-SMDP, the paper's method as trained here
    "distilled:micro=pretrained",  # the shipped default (docs/distilled.md)
    FINETUNED[2],  # the shipped checkpoint's start, fine-tuned by the SMDP objective
    "mappo",
    "ippo",
    "smdp",
    "ga",
    "ga-replan",
    "ortools",
    "pyvrp",
    "oracle",
    "greedy",
    "greedy+micro:pretrained",
)
# Fig. 8: the oracle's one long plan and PyVRP are left out above N = 10 (minutes per
# episode at N = 50); the rolling-horizon solver stays in as the bar.
SCALE_ALGORITHMS = tuple(p for p in ALGORITHMS if p not in ("oracle", "pyvrp"))
ABLATIONS = ("ahsmdp", "barrier", "h-smdp", "a-smdp", "ah-mdp", "no-masking")
KAPPA_E = (2.0, 5.0, 8.0, 11.0)  # Table A1's default 5.0; the paper discusses κ_e = 8
RHO_THRESHOLD = (0.4, 0.6, 0.8)  # Table A1's default 0.6


def _sensitivity_variants(parameter: str, values: tuple[float, ...], default: float) -> tuple[str, ...]:
    return tuple("ahsmdp" if v == default else f"{parameter}={v:g}" for v in values)


PAPER_TRAIN = ("multi_constraint", 10)
PAPER_EPISODES = 1000  # the ablation budget of docs/experiments.md


def _trained(
    name: str,
    title: str,
    variants: tuple[str, ...],
    settings: tuple[tuple[str, int], ...],
    kind: Literal["ablation", "sensitivity"],
) -> TrainedTable:
    return TrainedTable(
        name, title, variants, "ahsmdp", PAPER_TRAIN, TRAIN_SEEDS, PAPER_EPISODES, settings, TEST_SEEDS, kind
    )


def _paper() -> Profile:
    train = PAPER_TRAIN
    return Profile(
        "paper",
        "the paper's §4 on this simulator: test seeds 2000-2004, AH-SMDP variants trained with seeds 0-2",
        (
            Table(
                "scenarios",
                "Fig. 6/7: every algorithm on the three scenarios, N = 10",
                ALGORITHMS,
                tuple((s, 10) for s in SCENARIOS),
                TEST_SEEDS,
                "pretrained",
                figure="bars",
            ),
            Table(
                "scale",
                "Fig. 8: fleet size on multi_constraint, N = 10, 20, 30, 50",
                SCALE_ALGORITHMS,
                tuple(("multi_constraint", n) for n in (10, 20, 30, 50)),
                TEST_SEEDS,
                "pretrained",
                figure="scale",
            ),
            _trained(
                "ablations",
                "Table 2: AH-SMDP and its ablations on multi_constraint, N = 10",
                ABLATIONS,
                (train,),
                "ablation",
            ),
            Table(
                "allocator",
                "Table 2, the allocator's side: AH-SMDP from scratch (QMIX), the distilled allocator "
                "by DAgger, fine-tuned by the SMDP objective, and trained with the E-VRPTW-like family "
                "(three training seeds each), N = 10",
                ("pretrained", *DAGGER_TRAINED, *FINETUNED, *FAMILY_TRAINED, "ortools"),
                (("multi_constraint", 10), ("temporal", 10)),
                TEST_SEEDS,
                "pretrained",
            ),
            _trained(
                "kappa_e",
                "Fig. 10a: sensitivity to κ_e (energy penalty decay), N = 10 and 50",
                _sensitivity_variants("kappa_e", KAPPA_E, 5.0),
                (train, ("multi_constraint", 50)),
                "sensitivity",
            ),
            _trained(
                "rho_threshold",
                "Fig. 10b: sensitivity to ρ_threshold (deadline urgency inflection), N = 10 and 50",
                _sensitivity_variants("rho_threshold", RHO_THRESHOLD, 0.6),
                (train, ("multi_constraint", 50)),
                "sensitivity",
            ),
        ),
    )


def _quick() -> Profile:
    validation = (100, 101)
    return Profile(
        "quick",
        "the pipeline on a tiny budget: two policies and two 3-episode trainings at N = 3, "
        "validation seeds 100-101",
        (
            Table(
                "scenarios",
                "greedy and a small re-planning GA on two scenarios, N = 3",
                ("greedy", "ga-replan:population=8,generations=4,replan_generations=2"),
                (("multi_constraint", 3), ("temporal", 3)),
                validation,
                "greedy",
                figure="bars",
            ),
            TrainedTable(
                "ablations",
                "AH-SMDP and static reward weights, 3 training episodes each",
                ("ahsmdp", "h-smdp"),
                "ahsmdp",
                train=("multi_constraint", 3),
                train_seeds=(0,),
                episodes=3,
                settings=(("multi_constraint", 3),),
                seeds=validation,
            ),
        ),
    )


# The 100-customer instances played: one of each class (c1, c2, r1, r2, rc1, rc2) and the
# three the import's issue measured (c103_21, c204_21, r102_21; rc101_21 is rc1's).
EVRPTW_LARGE = (
    "c101_21",
    "c103_21",
    "c201_21",
    "c204_21",
    "r101_21",
    "r102_21",
    "r201_21",
    "rc101_21",
    "rc201_21",
)
# The clairvoyant runs as the rolling horizon shown every task to come (`method=rolling`),
# not its default trip-by-trip plan: on these instances the trips (at most 900 s each) serve
# less (rc108C15 dynamic 9 of 15 against 15, c101_21 static 92 of 100 against 100); a 20 s
# first plan, as the small instances need no more and the 100-customer ones fit the budget.
EVRPTW_POLICIES = (
    "greedy",
    "ortools",
    "oracle:method=rolling,limit=20",
    "pretrained",
    "distilled:micro=pretrained",
    *FAMILY_TRAINED,
)


def _evrptw() -> Profile:
    return Profile(
        "evrptw",
        "Schneider, Stenger & Goeke's (2014) E-VRPTW instances, landed service, the best-known "
        "solution's fleet; static (all tasks known at t = 0) and dynamic (released at ReadyTime)",
        (
            EvrptwTable(
                "evrptw-small",
                "E-VRPTW small instances (5, 10, 15 customers)",
                EVRPTW_POLICIES,
                small_instances(),
            ),
            EvrptwTable(
                "evrptw-large",
                "E-VRPTW 100-customer instances",
                EVRPTW_POLICIES,
                EVRPTW_LARGE,
            ),
        ),
    )


def daemon_profile(
    policy: str,
    settings: tuple[tuple[str, int], ...],
    seeds: tuple[int, ...],
    speedup: float,
    *,
    name: str = "daemon",
    cli: tuple[str, ...] = (),
) -> Profile:
    """The daemon-in-the-loop parity table (`experiments.daemon_parity`) on this grid."""
    grid = ", ".join(f"{s} N = {n}" for s, n in settings)
    table = DaemonParityTable(
        "daemon",
        f"The daemon in the loop against the event engine: {grid}, at {speedup:g}×",
        policy,
        settings,
        seeds,
        speedup,
    )
    description = (
        f"the daemon-in-the-loop engine (the daemon flying mock PX4 vehicles over MAVLink, tasks over "
        f"MQTT) against the event engine: {policy}, seeds {seed_text(seeds)}, {grid}, at {speedup:g}×"
    )
    return Profile(name, description, (table,), cli)


def _daemon() -> Profile:
    from policies.registry import DEFAULT_POLICY

    return daemon_profile(DEFAULT_POLICY, DAEMON_SETTINGS, VALIDATION_SEEDS, 100.0)


def _daemon_smoke() -> Profile:
    from policies.registry import DEFAULT_POLICY

    # One pair, a small fleet: the whole path in about 15 s (most of it loading the policy).
    return daemon_profile(DEFAULT_POLICY, (("temporal", 3),), (1000,), 100.0, name="daemon-smoke")


PROFILES: dict[str, Profile] = {
    p.name: p for p in (_quick(), _paper(), _evrptw(), _daemon(), _daemon_smoke())
}
