"""The E-VRPTW benchmark of Schneider, Stenger & Goeke (2014) as sweep jobs.

The instances ship in `experiments/data/evrptw/` (where they come from: SOURCE.md there),
with the best-known solution of each (`bks.csv`: vehicles, distance, the paper it is
attributed to and the file it was read from). An `EvrptwJob` imports one instance with
the landed service (`mock_vehicle.scenarios.evrptw`: the instance's own feasible routes
stay feasible when flown), tasks released at their ReadyTime ("ready", dynamic) or all
known at t = 0 ("zero", static), and the fleet of the best-known solution (its vehicle
count: enough vehicles to serve every customer, as that solution shows), then plays one
episode of one policy. The wind is calm, so the seed matters only to a stochastic policy.

Its result (a record of the sweep's episode cache) holds the episode's metrics like any
episode job's, and what the benchmark compares: the distance in the instance's units (the
simulator's ground track `distance_m`, plus each vehicle's straight way home to the depot
from where the episode left it, as a best-known route ends there; over the import's metres
per unit), the vehicles that flew at all, and the best-known figures.
"""

from __future__ import annotations

import csv
import functools
import math
import platform
import shlex
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from experiments.episode_cache import file_sha256, resolve_policy
from experiments.slugs import slug
from mock_vehicle.scenarios import evrptw_scaling, import_evrptw, read_evrptw
from mock_vehicle.scenarios.evrptw import EvrptwInstance
from mock_vehicle.scenarios.model import VehicleSpec
from policies.planning.margins import ARM_FLOOR_SOC
from policies.registry import load
from policies.sim.event_sim import EventSimulator
from policies.sim.metrics import EpisodeMetrics

DATA_DIR = Path(__file__).resolve().parent / "data" / "evrptw"
BKS_FILE = DATA_DIR / "bks.csv"
Release = Literal["zero", "ready"]
RELEASES: tuple[Release, ...] = ("zero", "ready")


@dataclass(frozen=True)
class BestKnown:
    """An instance's best-known solution as the literature reports it (instance units)."""

    instance: str
    vehicles: int
    distance: float
    reference: str
    read_from: str


@functools.cache
def best_known() -> dict[str, BestKnown]:
    """Every shipped instance's best-known solution, by instance name."""
    with BKS_FILE.open(encoding="utf-8", newline="") as f:
        rows = list(csv.DictReader(f))
    return {
        r["instance"]: BestKnown(
            r["instance"], int(r["vehicles"]), float(r["distance"]), r["reference"], r["read_from"]
        )
        for r in rows
    }


def instance_path(name: str) -> Path:
    path = DATA_DIR / f"{name}.txt"
    if not path.is_file() or name not in best_known():
        raise ValueError(
            f"no shipped E-VRPTW instance {name!r} (instances: {', '.join(sorted(best_known()))})"
        )
    return path


def size_class(name: str) -> str:
    """ "5", "10", "15" (the small instances) or "100" (the `_21` ones)."""
    return "100" if name.endswith("_21") else name.rsplit("C", 1)[1]


def small_instances() -> tuple[str, ...]:
    """All 36 small instances (5, 10 and 15 customers), by size, then name."""
    names = [n for n in best_known() if size_class(n) != "100"]
    return tuple(sorted(names, key=lambda n: (int(size_class(n)), n)))


@dataclass(frozen=True)
class PlayedInstance:
    metrics: EpisodeMetrics
    distance_units: float  # flown, plus the way home of every vehicle that flew
    home_units: float  # that way home alone
    vehicles_used: int


def play_instance(
    instance: EvrptwInstance, policy: str, release: Release, n: int, seed: int
) -> PlayedInstance:
    """One episode of `policy` on `instance` imported with the landed service, `release` and
    `n` vehicles; distances in the instance's units."""
    scenario = import_evrptw(instance, n_vehicles=n, release=release)
    metres_per_unit = evrptw_scaling(instance, VehicleSpec(), service="landed").metres_per_unit
    sim = EventSimulator(scenario, load(policy), seed)
    metrics = sim.run()
    flew = [v for v in sim.vehicles if v.distance_m > 0.0]
    # A best-known route ends at the depot; an episode ends where the last service did.
    depot = scenario.stations[0]
    home_m = sum(math.hypot(v.east - depot.east_m, v.north - depot.north_m) for v in flew)
    return PlayedInstance(
        metrics, (metrics.distance_m + home_m) / metres_per_unit, home_m / metres_per_unit, len(flew)
    )


@dataclass(frozen=True, order=True)
class EvrptwJob:
    """One episode of `policy` on the shipped instance `instance` with `release`."""

    policy: str
    instance: str
    release: Release
    seed: int = 0

    def __post_init__(self) -> None:
        instance_path(self.instance)  # an unknown instance fails when the profile is built
        if self.release not in RELEASES:
            raise ValueError(f"release must be one of {RELEASES}, got {self.release!r}")

    @property
    def n(self) -> int:
        """The fleet: the best-known solution's vehicle count."""
        return best_known()[self.instance].vehicles

    @property
    def key(self) -> str:
        return f"{slug(self.policy)}/{self._stem}"

    @property
    def _stem(self) -> str:
        return f"evrptw-{self.instance}-{self.release}-s{self.seed}"

    def identity(self) -> dict[str, Any]:
        """What the episode plays: the policy resolved, the instance file's contents, release, fleet, seed."""
        return {
            "engine": "event-evrptw-landed",
            "policy": resolve_policy(self.policy),
            "instance": self.instance,
            "instance_sha256": file_sha256(instance_path(self.instance)),
            "release": self.release,
            "n": self.n,
            "seed": self.seed,
            # The planners keep PX4's arming floor at a landed service (margins.ARM_FLOOR_SOC,
            # 2026-12-25): that changed every landed episode and no hovering one, so it is
            # part of these episodes' identity instead of a RESULTS_VERSION that would stale
            # every cache.
            "arm_floor_soc": ARM_FLOOR_SOC,
        }

    @property
    def command(self) -> str:
        """Two commands that import the instance as this job does and play it alone."""
        scenario = f"/tmp/{self._stem}.yaml"
        path = str(instance_path(self.instance).relative_to(DATA_DIR.parents[1]))
        imported = ["uavsched", "scenario", "import-evrptw", path, "--out", scenario]
        imported += ["--n", str(self.n), "--release", self.release, "--service", "landed"]
        played = ["uavsched", "simulate", "--scenario-file", scenario, "--policy", self.policy]
        played += ["--seed", str(self.seed), "--json"]
        return f"{shlex.join(imported)} && {shlex.join(played)}"

    def run(self, out: Path, version: str) -> dict[str, Any]:
        """Play the episode; the result payload (`out` is unused: episodes write nothing)."""
        started = time.perf_counter()
        played = play_instance(
            read_evrptw(instance_path(self.instance)), self.policy, self.release, self.n, self.seed
        )
        bks = best_known()[self.instance]
        return {
            "policy": self.policy,
            "instance": self.instance,
            "release": self.release,
            "n": self.n,
            "seed": self.seed,
            "commit": version,
            "metrics": played.metrics.as_dict(),
            "distance_units": played.distance_units,
            "home_units": played.home_units,
            "vehicles_used": played.vehicles_used,
            "bks": {"vehicles": bks.vehicles, "distance": bks.distance, "reference": bks.reference},
            "job": self.key,
            "command": self.command,
            "host": platform.node(),
            "wall_s": time.perf_counter() - started,
        }


@dataclass(frozen=True)
class EvrptwTable:
    """policies × instances × releases, one episode each (seed 0)."""

    name: str
    title: str
    policies: tuple[str, ...]
    instances: tuple[str, ...]
    releases: tuple[Release, ...] = RELEASES
    note: str = ""

    def jobs(self, out: Path, train: bool = True) -> list[EvrptwJob]:
        return [EvrptwJob(p, i, r) for p in self.policies for i in self.instances for r in self.releases]
