"""Episode jobs: one episode of one policy on one (scenario, N, seed), the unit of a sweep.

A job's result is a record of the sweep's episode cache (`experiments.episode_cache`, the
file `OUT/episodes.jsonl.gz`), found by the job's `key` and `identity`."""

from __future__ import annotations

import shlex
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from experiments.episode_cache import resolve_policy
from experiments.slugs import slug

EPISODES = "episodes"


@dataclass(frozen=True, order=True)
class Job:
    """One episode: `policy` (a `policies.load` spec) on `scenario` at fleet size `n`, `seed`
    for both the scenario generator and the simulator."""

    policy: str
    scenario: str
    n: int
    seed: int
    # Files the result under this name instead of the spec (a checkpoint path a sweep
    # trained, say, so the episodes of `trained-h-smdp-s1` do not carry the folder's path).
    label: str = ""

    @property
    def key(self) -> str:
        return f"{slug(self.label or self.policy)}/{self.scenario}-n{self.n}-s{self.seed}"

    @property
    def command(self) -> str:
        """The command that plays this job alone and prints the same metrics."""
        return shlex.join(
            [
                "uavsched",
                "simulate",
                "--policy",
                self.policy,
                "--scenario",
                self.scenario,
                "--n",
                str(self.n),
                "--seed",
                str(self.seed),
                "--json",
            ]
        )

    def identity(self) -> dict[str, Any]:
        """What the episode plays (its cache key hashes this; the label is only its name)."""
        return {
            "engine": "event",
            "policy": resolve_policy(self.policy),
            "scenario": self.scenario,
            "n": self.n,
            "seed": self.seed,
        }


def grid(policies: Iterable[str], settings: Iterable[tuple[str, int]], seeds: Iterable[int]) -> list[Job]:
    """Every policy × (scenario, N) × seed."""
    seed_list = list(seeds)
    setting_list = list(settings)
    return [Job(p, s, n, seed) for p in policies for s, n in setting_list for seed in seed_list]
