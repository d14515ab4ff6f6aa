"""Sweeps: sets of independent episode jobs, run on a process pool or a Ray cluster.

A job is one episode: (policy spec, scenario, N, seed), or one episode on a shipped
E-VRPTW instance (`experiments.evrptw_bench.EvrptwJob`), or the daemon flying one
(`experiments.daemon_parity.DaemonJob`), or the training of one AH-SMDP variant
(`experiments.train_jobs.TrainJob`). `run_sweep` plays the jobs not finished yet and
files each episode in the sweep's episode cache, `OUT/episodes.jsonl.gz`
(`experiments.episode_cache`, the cache `experiments/baselines_table.py` keeps too: policy,
scenario, n, seed, commit, metrics), with the job's key, identity and the code version
that played it, the command that replays it alone, the git commit (with "-dirty" when the
tree had uncommitted changes), the worker's host and its wall time. A training job writes
its `job.json` beside its checkpoint. A rerun skips every job already there; cached
episodes of another code version stop the sweep with an error unless `allow_stale`.
A job that raises is reported with its traceback and the log it wrote
(`OUT/failed/<key>.log`) and the sweep goes on; it is retried on the next run.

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
import subprocess
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import ExitStack, contextmanager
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

from experiments.episode_cache import EpisodeCache, require_fresh, stamp
from experiments.evrptw_bench import EvrptwJob
from experiments.jobs import EPISODES, Job, grid
from experiments.train_jobs import TrainJob
from policies.sim.paired import play
from policies.threads import limit_blas_threads

ROOT = Path(__file__).resolve().parents[1]
FAILED = "failed"
__all__ = ["EPISODES", "FAILED", "Job", "TrainJob", "code_version", "grid", "run_sweep"]

log = logging.getLogger(__name__)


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


AnyJob = Job | TrainJob | EvrptwJob


@dataclass(frozen=True)
class Outcome:
    """What a worker hands back: the result payload, or the error and the job's log."""

    job: AnyJob
    payload: dict[str, Any] | None
    error: str | None = None
    log_text: str = ""


def _episode_payload(job: Job, version: str) -> dict[str, Any]:
    started = time.perf_counter()
    metrics = play(job.policy, job.scenario, job.n, job.seed)
    return {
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


def run_job(job: AnyJob, version: str, out: Path) -> Outcome:
    """Run one job in this process; never raises (a failure comes back as an Outcome).
    `out` is where a training job writes its checkpoint (episode jobs write nothing here)."""
    buffer = io.StringIO()
    handler = logging.StreamHandler(buffer)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    try:
        payload = _episode_payload(job, version) if isinstance(job, Job) else job.run(out, version)
    except Exception:  # a job's failure must not end the sweep
        return Outcome(job, None, traceback.format_exc(), buffer.getvalue())
    finally:
        root.removeHandler(handler)
    return Outcome(job, payload, None, buffer.getvalue())


def is_done(job: AnyJob, out: Path, cache: EpisodeCache | None = None) -> bool:
    """A training job: its `job.json` names it; an episode: the cache holds exactly it."""
    if isinstance(job, TrainJob):
        return _payload_key(job.result_path(out)) == job.key
    cache = cache if cache is not None else EpisodeCache(out / EPISODES)
    return cache.metrics(job) is not None


def _payload_key(path: Path) -> object:
    try:
        return json.loads(path.read_text(encoding="utf-8")).get("job")
    except (OSError, ValueError, AttributeError):
        return None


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
    out: Path | None = None  # the folder the results went to


Runner = Callable[[Sequence[AnyJob], Callable[[Outcome], None]], None]


def _pool(version: str, out: Path, workers: int) -> Runner:
    def run(jobs: Sequence[AnyJob], on_done: Callable[[Outcome], None]) -> None:
        if workers <= 1 or len(jobs) <= 1:
            for job in jobs:
                on_done(run_job(job, version, out))
            return
        with ProcessPoolExecutor(
            max_workers=workers, mp_context=get_context("spawn"), initializer=limit_blas_threads
        ) as pool:
            futures = [pool.submit(run_job, job, version, out) for job in jobs]
            for future in as_completed(futures):
                on_done(future.result())

    return run


@contextmanager
def _ray(version: str, out: Path, address: str, workers: int) -> Iterator[Runner]:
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
    remote = ray.remote(run_job)

    def run(jobs: Sequence[AnyJob], on_done: Callable[[Outcome], None]) -> None:
        pending = {remote.remote(job, version, out.resolve()): job for job in jobs}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                pending.pop(ref)
                on_done(ray.get(ref))

    try:
        yield run
    finally:
        if started_here:
            ray.shutdown()


def _summary(outcome: Outcome) -> str:
    payload = outcome.payload or {}
    if isinstance(outcome.job, TrainJob):
        return f"{outcome.job.key}: trained in {payload.get('train_wall_s', 0.0):.0f} s"
    m = payload["metrics"]
    return f"{outcome.job.key}: completion {m['completion_rate']:.3f}, {m['energy_wh']:.0f} Wh"


_COLUMNS = (
    TextColumn("[bold]sweep"),
    BarColumn(),
    MofNCompleteColumn(),
    TimeElapsedColumn(),
    TextColumn("ETA"),
    TimeRemainingColumn(),
    TextColumn("{task.fields[last]}"),
)


def _write_failure(outcome: Outcome, out: Path) -> Path:
    """OUT/failed/<key>.log: the job, the command that replays it, the traceback and its log."""
    job = outcome.job
    failed = out / FAILED / f"{job.key.replace('/', '__')}.log"
    failed.parent.mkdir(parents=True, exist_ok=True)
    command = job.command_for(out) if isinstance(job, TrainJob) else job.command
    text = f"job {job.key}\ncommand: {command}\n\n{outcome.error}\n"
    failed.write_text(f"{text}--- log ---\n{outcome.log_text}", encoding="utf-8")
    return failed


def run_sweep(
    jobs: Sequence[AnyJob],
    out: Path,
    workers: int | None = None,
    ray_address: str | None = None,
    console: Console | None = None,
    allow_stale: bool = False,
) -> SweepReport:
    """Run the jobs without a result in `out`, training jobs first; see the module docstring.
    Raises `experiments.episode_cache.StaleCacheError` when `out` holds episodes of these jobs
    played by another code version and `allow_stale` is False (nothing is played then)."""
    console = console or Console(stderr=True)
    workers = workers or os.cpu_count() or 1
    unique = sorted(set(jobs), key=lambda j: (not isinstance(j, TrainJob), j.key))
    cache = EpisodeCache(out / EPISODES)
    require_fresh(cache, [j for j in unique if not isinstance(j, TrainJob)], allow_stale)
    todo = [j for j in unique if not is_done(j, out, cache)]
    report = SweepReport(total=len(unique), skipped=len(unique) - len(todo), out=out)
    version = code_version()
    started = time.perf_counter()
    with Progress(*_COLUMNS, console=console, transient=False) as progress:
        bar = progress.add_task("jobs", total=len(todo), last="")

        def on_done(outcome: Outcome) -> None:
            job = outcome.job
            if outcome.payload is not None:
                if isinstance(job, TrainJob):
                    _write_json(job.result_path(out), outcome.payload)
                else:
                    cache.put(stamp(job, outcome.payload))
                report.played += 1
                last = _summary(outcome)
            else:
                failed = _write_failure(outcome, out)
                report.failed.append(job.key)
                tail = "\n".join((outcome.error or "").strip().splitlines()[-3:])
                progress.console.print(f"[bold red]failed[/] {job.key} (log: {failed})\n{tail}")
                last = f"{job.key}: FAILED"
            progress.update(bar, advance=1, last=last)
            if not console.is_terminal:  # a log file gets one line per job instead of a live bar
                finished = report.played + len(report.failed)
                phase["done"] += 1
                # A training job takes minutes and an episode seconds: the ETA is the phase's own.
                phase_s = time.perf_counter() - phase["started"]
                eta = phase_s / phase["done"] * (phase["total"] - phase["done"])
                console.print(
                    f"[{finished}/{len(todo)}, {time.perf_counter() - started:.0f} s, "
                    f"{phase['name']} ETA {eta:.0f} s] {last}"
                )

        phase: dict[str, Any] = {}

        def run_phase(runner: Runner, name: str, jobs: list[AnyJob]) -> None:
            phase.update(name=name, done=0, total=len(jobs), started=time.perf_counter())
            runner(jobs, on_done)

        with ExitStack() as stack:
            if ray_address is not None:
                runner = stack.enter_context(_ray(version, out, ray_address, workers))
            else:
                runner = _pool(version, out, workers)
            # Episodes of a trained checkpoint need it trained: the training jobs go first.
            run_phase(runner, "training", [j for j in todo if isinstance(j, TrainJob)])
            try:
                run_phase(runner, "episodes", [j for j in todo if not isinstance(j, TrainJob)])
            finally:  # what was played is kept even when the sweep is stopped
                cache.flush()
    report.wall_s = time.perf_counter() - started
    return report
