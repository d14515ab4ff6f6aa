"""Paired evaluation: two policies on the same seeds, the per-seed difference and its interval.

Each seed fixes the scenario instance and the simulator's randomness, so policy A
and policy B meet exactly the same tasks, wind and gusts; the per-seed
differences (A − B) of completion rate and energy remove the between-instance
variance that makes two unpaired means hard to compare. Reported: the mean
difference with a two-sided 95 % Student-t interval (mean ± t(0.975, n − 1) ·
s / √n over the n seeds), and wins / ties / losses of A on completed tasks.

Policies are named by registry spec (`policies.registry`), so episodes can run
in a process pool: each episode loads its policy fresh, as the serial path does,
and results come back in seed order, identical to a serial run (wall time aside).
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from typing import Any

import numpy as np

from mock_vehicle.scenarios import generate
from policies.registry import load
from policies.sim.event_sim import EventSimulator
from policies.sim.metrics import EpisodeMetrics
from policies.threads import limit_blas_threads

CONFIDENCE = 0.95


def play(spec: str, scenario: str, n: int, seed: int) -> EpisodeMetrics:
    """One episode of `spec` on `scenario` at fleet size `n`; the scenario and simulator share `seed`."""
    return EventSimulator(generate(scenario, n, seed), load(spec), seed).run()


def _play_job(job: tuple[str, str, int, int]) -> EpisodeMetrics:
    return play(*job)


def play_many(
    jobs: Sequence[tuple[str, str, int, int]],
    workers: int | None = None,
    on_done: Callable[[int, EpisodeMetrics], None] | None = None,
) -> list[EpisodeMetrics]:
    """Episodes (spec, scenario, n, seed), in order; in `workers` processes when > 1.

    Workers are spawned (fresh interpreters: no state inherited from the caller, so a
    result cannot depend on what the parent had loaded). `on_done(index, metrics)` is
    called as each episode finishes, in completion order."""
    results: dict[int, EpisodeMetrics] = {}

    def done(i: int, metrics: EpisodeMetrics) -> None:
        results[i] = metrics
        if on_done is not None:
            on_done(i, metrics)

    if workers is None or workers <= 1 or len(jobs) <= 1:
        for i, job in enumerate(jobs):
            done(i, _play_job(job))
    else:
        with ProcessPoolExecutor(
            max_workers=workers, mp_context=get_context("spawn"), initializer=limit_blas_threads
        ) as pool:
            futures = {pool.submit(_play_job, job): i for i, job in enumerate(jobs)}
            for future in as_completed(futures):
                done(futures[future], future.result())
    return [results[i] for i in range(len(jobs))]


def evaluate_spec(
    spec: str, scenario: str, n: int, seeds: Sequence[int], workers: int | None = None
) -> list[EpisodeMetrics]:
    """`spec` on every seed, in seed order (a process pool when `workers` > 1)."""
    return play_many([(spec, scenario, n, s) for s in seeds], workers)


# ---- the interval ----


def _t_pdf(x: np.ndarray[Any, Any], df: float) -> np.ndarray[Any, Any]:
    log_c = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)
    out: np.ndarray[Any, Any] = np.exp(log_c - (df + 1) / 2 * np.log1p(x * x / df))
    return out


def _t_cdf_above_half(x: float, df: float) -> float:
    """P(T ≤ x) − 1/2 for x ≥ 0, by Simpson's rule on the density (smooth: 2000 panels suffice)."""
    if x <= 0.0:
        return 0.0
    k = 2000
    grid = np.linspace(0.0, x, k + 1)
    w = np.ones(k + 1)
    w[1:-1:2], w[2:-1:2] = 4.0, 2.0
    return float((w * _t_pdf(grid, df)).sum() * x / (3 * k))


def t_quantile(p: float, df: int) -> float:
    """The p-quantile (p in (0.5, 1)) of Student's t with `df` degrees of freedom, to ~1e-9."""
    if not 0.5 < p < 1.0:
        raise ValueError(f"p must be in (0.5, 1), got {p}")
    if df < 1:
        raise ValueError(f"degrees of freedom must be at least 1, got {df}")
    target = p - 0.5
    lo, hi = 0.0, 1.0
    while _t_cdf_above_half(hi, df) < target:
        hi *= 2.0
    for _ in range(60):
        mid = (lo + hi) / 2
        if _t_cdf_above_half(mid, df) < target:
            lo = mid
        else:
            hi = mid
    return (lo + hi) / 2


@dataclass(frozen=True)
class Interval:
    """The mean of paired differences and its two-sided Student-t confidence interval."""

    mean: float
    low: float
    high: float
    std: float
    n: int
    confidence: float = CONFIDENCE

    def as_dict(self) -> dict[str, Any]:
        return {
            "mean": self.mean,
            "ci": [self.low, self.high],
            "std": self.std,
            "n": self.n,
            "confidence": self.confidence,
            "interval": f"Student t, df = {self.n - 1}" if self.n > 1 else "none (one seed)",
        }


def mean_interval(values: Sequence[float], confidence: float = CONFIDENCE) -> Interval:
    """mean ± t((1 + confidence)/2, n − 1) · s/√n; one value gives an interval of nan."""
    if not values:
        raise ValueError("no values")
    n = len(values)
    mean = statistics.fmean(values)
    if n == 1:
        return Interval(mean, math.nan, math.nan, math.nan, 1, confidence)
    std = statistics.stdev(values)
    half = t_quantile((1 + confidence) / 2, n - 1) * std / math.sqrt(n)
    return Interval(mean, mean - half, mean + half, std, n, confidence)


# ---- the comparison ----


@dataclass(frozen=True)
class PairedComparison:
    policy_a: str
    policy_b: str
    scenario: str
    n: int
    seeds: tuple[int, ...]
    a: tuple[EpisodeMetrics, ...]
    b: tuple[EpisodeMetrics, ...]

    @property
    def completion_diff(self) -> Interval:
        return mean_interval(
            [x.completion_rate - y.completion_rate for x, y in zip(self.a, self.b, strict=True)]
        )

    @property
    def energy_diff_wh(self) -> Interval:
        return mean_interval([x.energy_wh - y.energy_wh for x, y in zip(self.a, self.b, strict=True)])

    @property
    def wins_ties_losses(self) -> tuple[int, int, int]:
        """Seeds where A completed more / as many / fewer tasks than B."""
        wins = sum(x.tasks_completed > y.tasks_completed for x, y in zip(self.a, self.b, strict=True))
        ties = sum(x.tasks_completed == y.tasks_completed for x, y in zip(self.a, self.b, strict=True))
        return wins, ties, len(self.seeds) - wins - ties

    def as_dict(self) -> dict[str, Any]:
        wins, ties, losses = self.wins_ties_losses

        def means(runs: Sequence[EpisodeMetrics]) -> dict[str, float]:
            keys = ("completion_rate", "energy_wh", "vehicles_lost", "invalid_actions")
            return {k: statistics.fmean(float(getattr(r, k)) for r in runs) for k in keys}

        return {
            "policy_a": self.policy_a,
            "policy_b": self.policy_b,
            "scenario": self.scenario,
            "n": self.n,
            "seeds": list(self.seeds),
            "a": means(self.a),
            "b": means(self.b),
            "completion_diff": self.completion_diff.as_dict(),
            "energy_diff_wh": self.energy_diff_wh.as_dict(),
            "wins": wins,
            "ties": ties,
            "losses": losses,
            "per_seed": [
                {
                    "seed": s,
                    "a": x.as_dict(),
                    "b": y.as_dict(),
                    "completion_diff": x.completion_rate - y.completion_rate,
                    "energy_diff_wh": x.energy_wh - y.energy_wh,
                }
                for s, x, y in zip(self.seeds, self.a, self.b, strict=True)
            ],
        }


def compare(
    policy_a: str,
    policy_b: str,
    scenario: str,
    n: int,
    seeds: Sequence[int],
    workers: int | None = None,
    on_done: Callable[[int, EpisodeMetrics], None] | None = None,
) -> PairedComparison:
    """Both policies on every seed (one pool for all 2·len(seeds) episodes when `workers` > 1)."""
    jobs = [(spec, scenario, n, s) for spec in (policy_a, policy_b) for s in seeds]
    runs = play_many(jobs, workers, on_done)
    k = len(seeds)
    return PairedComparison(policy_a, policy_b, scenario, n, tuple(seeds), tuple(runs[:k]), tuple(runs[k:]))
