"""The daemon-in-the-loop parity table: the daemon flying mock PX4 vehicles against the event engine.

    uavsched experiments --profile daemon --out reports/daemon --jobs 1        # the whole grid
    uavsched experiments --profile daemon-smoke --out /tmp/daemon-smoke        # one pair
    python -m experiments.daemon_parity_cli --seeds 1000-1004 --settings temporal:5 --out /tmp/d

For each (scenario, N, seed) one episode of the same policy by each engine: the event engine
(`experiments.jobs.Job`, in the sweep's episode cache as every profile's) and the daemon engine
(`DaemonJob`, `scheduler.daemon_engine`: broker, daemon, mock fleet, MQTT feeder), same
seed for the scenario and the gusts. The report pairs them per setting
(`policies.sim.paired.PairedComparison`, daemon − event, 95 % Student-t interval), with the
mean and largest per-episode |Δ completion|, energy both ways, vehicles stranded and lost,
then every episode, then the targets of the daemon-parity issue with a verdict each. Nothing
is tuned to them; the table says what the code does.

The grid of `--profile daemon`: the shipped default policy (`policies.registry.DEFAULT_POLICY`)
on the validation seeds 1000–1019 × {multi_constraint, temporal, baseline} × N ∈ {5, 10} at
100×. `experiments.daemon_parity_cli` makes a smaller or another grid (the report's header then
carries that command).
"""

from __future__ import annotations

import math
import platform
import shlex
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, cast

from experiments.episode_cache import EpisodeCache, metrics_of, resolve_policy
from experiments.jobs import EPISODES, Job
from experiments.slugs import slug
from experiments.sweep import AnyJob
from policies.sim.metrics import EpisodeMetrics
from policies.sim.paired import Interval, PairedComparison

DEFAULT_SPEEDUP: Final = 100.0
VALIDATION_SEEDS: Final = tuple(range(1000, 1020))
SETTINGS: Final = tuple((s, n) for s in ("multi_constraint", "temporal", "baseline") for n in (5, 10))


@dataclass(frozen=True)
class Targets:
    """What the daemon-parity issue asks of the daemon engine against the event engine."""

    stranded: int = 0
    mean_abs_completion: float = 0.03
    episode_abs_completion: float = 0.10
    energy_rel: float = 0.10


TARGETS: Final = Targets()


@dataclass(frozen=True, order=True)
class DaemonJob:
    """One daemon-in-the-loop episode of `policy` on (`scenario`, `n`, `seed`) at `speedup`."""

    policy: str
    scenario: str
    n: int
    seed: int
    speedup: float = DEFAULT_SPEEDUP

    @property
    def _folder(self) -> str:
        return f"daemon-{self.speedup:g}x"

    @property
    def key(self) -> str:
        return f"{self._folder}/{slug(self.policy)}/{self.scenario}-n{self.n}-s{self.seed}"

    def identity(self) -> dict[str, Any]:
        """What the episode flies (its cache key hashes this)."""
        return {
            "engine": "daemon",
            "speedup": self.speedup,
            "policy": resolve_policy(self.policy),
            "scenario": self.scenario,
            "n": self.n,
            "seed": self.seed,
        }

    @property
    def command(self) -> str:
        """The command that flies this episode alone and prints its metrics."""
        return shlex.join(
            [
                "uavsched", "evaluate", "--engine", "daemon", "--policy", self.policy,
                "--scenario", self.scenario, "--n", str(self.n), "--seeds", str(self.seed),
                "--speedup", f"{self.speedup:g}", "--json",
            ]
        )  # fmt: skip

    def run(self, out: Path, version: str) -> dict[str, Any]:
        """Fly the episode; the result payload (`out` is unused: episodes write nothing)."""
        import asyncio

        from mock_vehicle.scenarios import generate
        from scheduler.daemon_engine import daemon_episode

        started = time.perf_counter()
        scenario = generate(self.scenario, self.n, self.seed)
        episode = asyncio.run(daemon_episode(scenario, self.policy, self.seed, speedup=self.speedup))
        return {
            "policy": self.policy,
            "scenario": self.scenario,
            "n": self.n,
            "seed": self.seed,
            "engine": "daemon",
            "commit": version,
            "metrics": episode.metrics.as_dict(),
            "daemon": episode.extras(),
            "job": self.key,
            "command": self.command,
            "host": platform.node(),
            "wall_s": time.perf_counter() - started,
        }


@dataclass(frozen=True)
class DaemonParityTable:
    """`policy` by both engines on `settings` × `seeds`, the daemon's at `speedup`."""

    name: str
    title: str
    policy: str
    settings: tuple[tuple[str, int], ...]
    seeds: tuple[int, ...]
    speedup: float = DEFAULT_SPEEDUP
    targets: Targets = TARGETS
    note: str = ""

    def event_job(self, scenario: str, n: int, seed: int) -> Job:
        return Job(self.policy, scenario, n, seed)

    def daemon_job(self, scenario: str, n: int, seed: int) -> DaemonJob:
        return DaemonJob(self.policy, scenario, n, seed, self.speedup)

    def jobs(self, out: Path, train: bool = True) -> list[AnyJob]:
        jobs: list[AnyJob] = []
        for scenario, n in self.settings:
            for seed in self.seeds:
                # A sweep runs any job with key, identity, command and run() (as its E-VRPTW
                # and training jobs); its AnyJob union does not name this one.
                jobs += [self.event_job(scenario, n, seed), cast(AnyJob, self.daemon_job(scenario, n, seed))]
        return jobs


# ---- reading the results ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Pair:
    """One (scenario, N, seed) by both engines."""

    scenario: str
    n: int
    seed: int
    daemon: EpisodeMetrics
    event: EpisodeMetrics
    extras: dict[str, Any]

    @property
    def completion_diff(self) -> float:
        return self.daemon.completion_rate - self.event.completion_rate

    @property
    def energy_rel(self) -> float:
        return self.daemon.energy_wh / self.event.energy_wh - 1.0 if self.event.energy_wh > 0 else math.nan


def _read_payload(cache: EpisodeCache, job: Job | DaemonJob) -> tuple[EpisodeMetrics, dict[str, Any]] | None:
    """The metrics of a job's cached record (fields this code does not know are dropped) and the rest."""
    record = cache.find(job)
    metrics = None if record is None else metrics_of(record)
    if record is None or metrics is None:
        return None
    extras = record.get("daemon", {})
    return metrics, extras if isinstance(extras, dict) else {}


def read_pairs(table: DaemonParityTable, out: Path) -> dict[tuple[str, int], list[Pair]]:
    """The pairs played, per setting, in seed order (a seed with either episode missing is left out)."""
    cache = EpisodeCache(out / EPISODES)
    pairs: dict[tuple[str, int], list[Pair]] = {}
    for scenario, n in table.settings:
        got = pairs.setdefault((scenario, n), [])
        for seed in table.seeds:
            daemon = _read_payload(cache, table.daemon_job(scenario, n, seed))
            event = _read_payload(cache, table.event_job(scenario, n, seed))
            if daemon is not None and event is not None:
                got.append(Pair(scenario, n, seed, daemon[0], event[0], daemon[1]))
    return pairs


def comparison(pairs: Sequence[Pair], speedup: float) -> PairedComparison:
    first = pairs[0]
    return PairedComparison(
        f"daemon {speedup:g}×", "event", first.scenario, first.n, tuple(p.seed for p in pairs),
        tuple(p.daemon for p in pairs), tuple(p.event for p in pairs),
    )  # fmt: skip


# ---- the report ---------------------------------------------------------------------------------------


def _ci(d: Interval, fmt: str) -> str:
    if d.n < 2:
        return f"{d.mean:{fmt}} (one seed)"
    return f"{d.mean:{fmt}} [{d.low:{fmt}}, {d.high:{fmt}}]"


def _summary_row(table: DaemonParityTable, setting: tuple[str, int], pairs: list[Pair]) -> str:
    scenario, n = setting
    head = f"| {scenario} N={n} | {len(pairs)} of {len(table.seeds)} "
    if not pairs:
        return head + "|||||||||"
    c = comparison(pairs, table.speedup)
    abs_diffs = [abs(p.completion_diff) for p in pairs]
    d_energy, e_energy = _mean_energies(pairs)
    walls = [p.daemon.wall_s for p in pairs]
    return (
        head + f"| {statistics.fmean(p.daemon.completion_rate for p in pairs):.3f} / "
        f"{statistics.fmean(p.event.completion_rate for p in pairs):.3f} "
        f"| {_ci(c.completion_diff, '+.3f')} | {statistics.fmean(abs_diffs):.3f} | {max(abs_diffs):.3f} "
        f"| {d_energy:.0f} / {e_energy:.0f} | {_ci(c.energy_diff_wh, '+.0f')} "
        f"| {100 * (d_energy / e_energy - 1) if e_energy else math.nan:+.1f} % "
        f"| {_total(pairs, 'vehicles_stranded')} | {_total(pairs, 'vehicles_lost')} "
        f"| {statistics.median(walls):.0f} |"
    )


def _total(pairs: Sequence[Pair], field: str) -> str:
    """`daemon / event` sums of an integer metric over the pairs."""
    daemon = sum(int(getattr(p.daemon, field)) for p in pairs)
    return f"{daemon} / {sum(int(getattr(p.event, field)) for p in pairs)}"


def _mean_energies(pairs: Sequence[Pair]) -> tuple[float, float]:
    """Mean energy (Wh) of the daemon's episodes and of the event engine's."""
    return statistics.fmean(p.daemon.energy_wh for p in pairs), statistics.fmean(
        p.event.energy_wh for p in pairs
    )


def _episode_row(p: Pair) -> str:
    lag = p.extras.get("loop_lag_s", {}).get("p99", math.nan)
    return (
        f"| {p.scenario} N={p.n} | {p.seed} | {p.daemon.completion_rate:.3f} / {p.event.completion_rate:.3f} "
        f"| {p.completion_diff:+.3f} | {p.daemon.energy_wh:.0f} / {p.event.energy_wh:.0f} "
        f"| {100 * p.energy_rel:+.1f} % | {p.daemon.vehicles_stranded} / {p.event.vehicles_stranded} "
        f"| {p.daemon.vehicles_lost} / {p.event.vehicles_lost} | {p.extras.get('tasks_open', '—')} "
        f"| {p.extras.get('finished_by', '—')} | {lag:.3f} | {p.daemon.wall_s:.0f} |"
    )


def _verdicts(table: DaemonParityTable, pairs: list[Pair]) -> list[str]:
    t = table.targets
    expected = len(table.settings) * len(table.seeds)
    if not pairs:
        return [f"- No pair played yet (0 of {expected})."]
    partial = "" if len(pairs) == expected else f" (on {len(pairs)} of {expected} pairs: not final)"

    def verdict(ok: bool) -> str:
        return ("**met**" if ok else "**not met**") + partial

    n_stranded = sum(p.daemon.vehicles_stranded for p in pairs)
    mean_abs = statistics.fmean(abs(p.completion_diff) for p in pairs)
    worst = max(pairs, key=lambda p: abs(p.completion_diff))
    per_setting = {(p.scenario, p.n) for p in pairs}
    energy = []
    for scenario, n in sorted(per_setting):
        got = [p for p in pairs if (p.scenario, p.n) == (scenario, n)]
        d, e = _mean_energies(got)
        energy.append((f"{scenario} N={n}", d / e - 1.0 if e else math.nan))
    worst_energy = max(energy, key=lambda x: abs(x[1]))
    return [
        f"- Vehicles stranded by the daemon: {n_stranded} (target {t.stranded}): "
        f"{verdict(n_stranded <= t.stranded)}.",
        f"- Mean |Δ completion| over every pair: {mean_abs:.3f} (target ≤ {t.mean_abs_completion:g}): "
        f"{verdict(mean_abs <= t.mean_abs_completion)}. It bounds |mean Δ| from above.",
        f"- Largest per-episode |Δ completion|: {abs(worst.completion_diff):.3f} "
        f"({worst.scenario} N={worst.n} seed {worst.seed}; target ≤ {t.episode_abs_completion:g}): "
        f"{verdict(abs(worst.completion_diff) <= t.episode_abs_completion)}.",
        f"- Energy, mean of the daemon's over the event engine's per setting: the farthest "
        f"{100 * worst_energy[1]:+.1f} % ({worst_energy[0]}; target within ±{100 * t.energy_rel:g} %): "
        f"{verdict(abs(worst_energy[1]) <= t.energy_rel)}.",
    ]


def daemon_parity_section(table: DaemonParityTable, out: Path) -> str:
    """The report's section for `table`, from the result files in `out`."""
    by_setting = read_pairs(table, out)
    pairs = [p for got in by_setting.values() for p in got]
    parts = [
        f"## {table.title}",
        "",
        f"`{table.policy}` by both engines on seeds {seed_text(table.seeds)}: the daemon engine "
        f"(`uavsched evaluate --engine daemon`, at {table.speedup:g}×: the daemon flying mock PX4 "
        "vehicles over MAVLink, tasks submitted over MQTT at their release) against the event engine, "
        "the same seed for the scenario and the gusts. Δ = daemon − event, paired per seed, with a "
        "two-sided 95 % Student-t interval. Energy is what the batteries gave (the mock's ground truth "
        "against the simulator's). One daemon run of a seed is one draw: it varies from run to run "
        "(docs/experiments.md, 'Daemon in the loop').",
        "",
        "| setting | pairs | completion daemon / event | Δ completion (95 % CI) | mean \\|Δ\\| | max \\|Δ\\| "
        "| energy Wh daemon / event | Δ energy Wh (95 % CI) | energy Δ | stranded daemon / event "
        "| lost daemon / event | wall s per daemon episode |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
        *(_summary_row(table, s, by_setting[s]) for s in table.settings),
        "",
        "Against the targets:",
        "",
        *_verdicts(table, pairs),
        "",
        "<details><summary>Every episode</summary>",
        "",
        "| setting | seed | completion daemon / event | Δ | energy Wh daemon / event | energy Δ "
        "| stranded | lost | open at the end | finished by | loop lag p99 s | wall s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
        *(_episode_row(p) for p in pairs),
        "",
        "</details>",
    ]
    if table.note:
        parts += ["", table.note]
    return "\n".join(parts)


def seed_text(seeds: Sequence[int]) -> str:
    """1000–1019 for a range, 1000, 1003 otherwise."""
    s = sorted(seeds)
    return f"{s[0]}–{s[-1]}" if s == list(range(s[0], s[-1] + 1)) and len(s) > 1 else ", ".join(map(str, s))
