"""Sweeps: sets of independent episode jobs, run on a process pool or a Ray cluster.

A job is one episode: (policy spec, scenario, N, seed). `run_sweep` plays the jobs
not finished yet and writes each result where `experiments/baselines_table.py` keeps
its episodes (`OUT/episodes/<policy>/<scenario>-n<N>-s<seed>.json`, the same
payload: policy, scenario, n, seed, commit, metrics), adding the job's key, the
command that replays it alone, the code version (git SHA, with "-dirty" when the
tree had uncommitted changes), the worker's host and its wall time. A rerun skips
every job whose result file is there and reads. A job that raises is reported with
its traceback and the log it wrote (`OUT/failed/<key>.log`) and the sweep goes on;
it is retried on the next run.

Backends: a process pool over all cores by default (`workers`; spawned interpreters,
so no job inherits state from the parent), or Ray with `ray_address` ("local" starts
a local Ray instance with `workers` CPUs; "auto" or "HOST:PORT" joins a cluster; Ray
is the optional extra `uavsched[ray]`). Either way the results land in OUT on the
machine that runs the sweep. A live progress bar counts jobs with an ETA.
"""

from __future__ import annotations

import io
import json
import logging
import os
import platform
import shlex
import subprocess
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from experiments.baselines_table import cache_path, read_cached, slug
from policies.sim.paired import play

ROOT = Path(__file__).resolve().parents[1]
EPISODES = "episodes"
FAILED = "failed"

log = logging.getLogger(__name__)


@dataclass(frozen=True, order=True)
class Job:
    """One episode: `policy` (a `policies.load` spec) on `scenario` at fleet size `n`, `seed`
    for both the scenario generator and the simulator."""

    policy: str
    scenario: str
    n: int
    seed: int

    @property
    def key(self) -> str:
        return f"{slug(self.policy)}/{self.scenario}-n{self.n}-s{self.seed}"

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

    def result_path(self, out: Path) -> Path:
        return cache_path(out / EPISODES, self.policy, self.scenario, self.n, self.seed)


def grid(policies: Iterable[str], settings: Iterable[tuple[str, int]], seeds: Iterable[int]) -> list[Job]:
    """Every policy × (scenario, N) × seed."""
    seed_list = list(seeds)
    setting_list = list(settings)
    return [Job(p, s, n, seed) for p in policies for s, n in setting_list for seed in seed_list]


def code_version() -> str:
    """The git SHA of the tree the sweep runs from, "-dirty" when it has uncommitted changes."""
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"{sha}-dirty" if dirty else sha


@dataclass(frozen=True)
class Outcome:
    """What a worker hands back: the result payload, or the error and the job's log."""

    job: Job
    payload: dict[str, Any] | None
    error: str | None = None
    log_text: str = ""


def run_job(job: Job, version: str) -> Outcome:
    """Play one job in this process; never raises (a failure comes back as an Outcome)."""
    buffer = io.StringIO()
    handler = logging.StreamHandler(buffer)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    started = time.perf_counter()
    try:
        metrics = play(job.policy, job.scenario, job.n, job.seed)
    except Exception:  # a job's failure must not end the sweep
        return Outcome(job, None, traceback.format_exc(), buffer.getvalue())
    finally:
        root.removeHandler(handler)
    payload = {
        "policy": job.policy,
        "scenario": job.scenario,
        "n": job.n,
        "seed": job.seed,
        "commit": version,
        "metrics": metrics.as_dict(),
        "job": job.key,
        "command": job.command,
        "host": platform.node(),
        "wall_s": time.perf_counter() - started,
    }
    return Outcome(job, payload, None, buffer.getvalue())


def _write_json(path: Path, payload: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(payload, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, path)  # a result file is whole or absent, even if the sweep is killed


@dataclass
class SweepReport:
    total: int
    skipped: int = 0
    played: int = 0
    failed: list[str] = field(default_factory=list)
    wall_s: float = 0.0


def _pool(jobs: Sequence[Job], version: str, workers: int, on_done: Callable[[Outcome], None]) -> None:
    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            on_done(run_job(job, version))
        return
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(run_job, job, version) for job in jobs]
        for future in as_completed(futures):
            on_done(future.result())


def _ray(
    jobs: Sequence[Job], version: str, address: str, workers: int, on_done: Callable[[Outcome], None]
) -> None:
    try:
        import ray  # type: ignore[import-not-found, unused-ignore]
    except ImportError as err:
        raise RuntimeError("--ray-address needs Ray: pip install 'uavsched[ray]'") from err
    started_here = not ray.is_initialized()
    if started_here:
        if address == "local":
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    try:
        remote = ray.remote(run_job)
        pending = {remote.remote(job, version): job for job in jobs}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                pending.pop(ref)
                on_done(ray.get(ref))
    finally:
        if started_here:
            ray.shutdown()


def run_sweep(
    jobs: Sequence[Job],
    out: Path,
    workers: int | None = None,
    ray_address: str | None = None,
    console: Console | None = None,
) -> SweepReport:
    """Play the jobs without a result in `out`; see the module docstring."""
    console = console or Console(stderr=True)
    workers = workers or os.cpu_count() or 1
    todo = [j for j in sorted(set(jobs)) if read_cached(j.result_path(out)) is None]
    report = SweepReport(total=len(set(jobs)), skipped=len(set(jobs)) - len(todo))
    version = code_version()
    started = time.perf_counter()
    columns = (
        TextColumn("[bold]sweep"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
        TextColumn("{task.fields[last]}"),
    )
    with Progress(*columns, console=console, transient=False) as progress:
        bar = progress.add_task("jobs", total=len(todo), last="")

        def on_done(outcome: Outcome) -> None:
            job = outcome.job
            if outcome.payload is not None:
                _write_json(job.result_path(out), outcome.payload)
                report.played += 1
                m = outcome.payload["metrics"]
                last = f"{job.key}: completion {m['completion_rate']:.3f}, {m['energy_wh']:.0f} Wh"
            else:
                failed = out / FAILED / f"{job.key.replace('/', '__')}.log"
                failed.parent.mkdir(parents=True, exist_ok=True)
                text = f"job {job.key}\ncommand: {job.command}\n\n{outcome.error}\n"
                failed.write_text(f"{text}--- log ---\n{outcome.log_text}", encoding="utf-8")
                report.failed.append(job.key)
                tail = "\n".join((outcome.error or "").strip().splitlines()[-3:])
                progress.console.print(f"[bold red]failed[/] {job.key} (log: {failed})\n{tail}")
                last = f"{job.key}: FAILED"
            progress.update(bar, advance=1, last=last)

        if ray_address is not None:
            _ray(todo, version, ray_address, workers, on_done)
        else:
            _pool(todo, version, workers, on_done)
    report.wall_s = time.perf_counter() - started
    return report
