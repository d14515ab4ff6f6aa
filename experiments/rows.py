"""The rows of a profile's tables: each policy (or trained variant) on each setting, read from
the sweep's episode cache (`experiments.episode_cache`; nothing is recomputed).

A row holds the episodes played so far and how many the profile plays, so a table of a sweep
not finished says what is missing. `experiments.report` writes the tables from these rows and
`experiments.paper_claims` judges the paper's claims on them.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from experiments.daemon_parity import DaemonParityTable
from experiments.episode_cache import EpisodeCache
from experiments.evrptw_bench import EvrptwTable
from experiments.jobs import EPISODES, Job
from experiments.profiles import AnyTable, Table, TrainedTable
from policies.sim.metrics import EpisodeMetrics


@dataclass(frozen=True)
class Row:
    """One policy (or trained variant) on one setting, aggregated over its episodes."""

    table: str
    policy: str
    scenario: str
    n: int
    episodes: tuple[EpisodeMetrics, ...]
    seeds: tuple[int, ...]
    expected: int  # episodes the profile plays for this row
    # per training seed, the mean completion and energy (trained variants only)
    per_train_seed: tuple[tuple[float, float, float], ...] = ()
    train_seeds_played: tuple[int, ...] = ()  # the training seeds in per_train_seed, in order

    @property
    def complete(self) -> bool:
        return len(self.episodes) == self.expected and self.expected > 0

    def mean(self, field: str) -> float:
        return statistics.fmean(float(getattr(m, field)) for m in self.episodes)

    def std(self, field: str) -> float:
        values = [float(getattr(m, field)) for m in self.episodes]
        return statistics.stdev(values) if len(values) > 1 else 0.0

    @property
    def decision_ms(self) -> float | None:
        """Median over the episodes of the policy's CPU time per decision epoch (`decide_cpu_s`);
        None when an episode predates that measurement (copied in from an older cache)."""
        if not self.episodes or any(m.decide_cpu_s <= 0.0 for m in self.episodes):
            return None
        return 1000 * statistics.median(m.decide_cpu_s / max(1, m.decision_epochs) for m in self.episodes)


def _read(
    cache: EpisodeCache, jobs: Sequence[tuple[int, Job]]
) -> tuple[tuple[EpisodeMetrics, ...], tuple[int, ...]]:
    got = [(seed, cache.metrics(job)) for seed, job in jobs]
    return tuple(m for _, m in got if m is not None), tuple(s for s, m in got if m is not None)


def table_rows(table: AnyTable, out: Path, cache: EpisodeCache | None = None) -> list[Row]:
    """The rows of `table` from the episodes `out`'s cache holds (`cache`: that cache, opened)."""
    if isinstance(table, EvrptwTable | DaemonParityTable):
        return []  # per instance or per pair: `experiments.evrptw_report`, `.daemon_parity` read them
    cache = cache if cache is not None else EpisodeCache(out / EPISODES)
    if isinstance(table, Table):
        return _policy_rows(table, cache)
    return _trained_rows(table, out, cache)


def _policy_rows(table: Table, cache: EpisodeCache) -> list[Row]:
    rows: list[Row] = []
    for scenario, n in table.settings:
        for policy in table.policies:
            jobs = [(s, Job(policy, scenario, n, s)) for s in table.seeds]
            played, played_seeds = _read(cache, jobs)
            rows.append(Row(table.name, policy, scenario, n, played, played_seeds, len(jobs)))
    return rows


def _trained_rows(table: TrainedTable, out: Path, cache: EpisodeCache) -> list[Row]:
    rows: list[Row] = []
    for scenario, n in table.settings:
        for variant in table.variants:
            eps: list[EpisodeMetrics] = []
            seeds: list[int] = []
            per_seed: list[tuple[float, float, float]] = []
            played_train: list[int] = []
            for train_seed in table.train_seeds:
                jobs = [
                    (1000 * train_seed + s, table.episode(out, variant, train_seed, scenario, n, s))
                    for s in table.seeds
                ]
                got, got_seeds = _read(cache, jobs)
                eps += got
                seeds += got_seeds
                if len(got) == len(table.seeds):
                    played_train.append(train_seed)
                    per_seed.append(
                        (
                            statistics.fmean(m.completion_rate for m in got),
                            statistics.fmean(m.energy_wh for m in got),
                            statistics.fmean(m.makespan_s for m in got),
                        )
                    )
            expected = len(table.seeds) * len(table.train_seeds)
            row = Row(table.name, variant, scenario, n, tuple(eps), tuple(seeds), expected, tuple(per_seed))
            rows.append(replace(row, train_seeds_played=tuple(played_train)))
    return rows
