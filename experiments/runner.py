"""Running a profile: its sweep into a folder, then its report (`experiments.report`).

`run_profile` checks the folder first: a folder holding the report of another profile is
refused (its README.md and sweep.json would be replaced), and with no folder given the run
goes to a new one, `experiments-out/<profile>-<UTC time>`, never to the tracked `reports/`.
The report's header carries the command as typed (only the options given) and, when that
names no folder, the command that resumes this one.
"""

from __future__ import annotations

import json
import re
import shlex
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from rich.console import Console

from experiments.episode_cache import EpisodeCache, cache_file, require_fresh
from experiments.jobs import EPISODES, Job
from experiments.profiles import Profile
from experiments.report import RunInfo, write_report
from experiments.sweep import AnyJob, SweepReport, run_sweep

DEFAULT_ROOT = Path("experiments-out")
_TITLE = re.compile(r"^# Profile `([^`]+)`")


class ReportClashError(ValueError):
    """The folder holds the report of another profile (or a README that is not a report)."""


@dataclass(frozen=True)
class Options:
    """The options of `uavsched experiments` as typed: None (or empty) where not given."""

    out: Path | None = None
    jobs: int | None = None
    ray_address: str | None = None
    reuse: Path | None = None
    only: tuple[str, ...] = ()
    train: bool = True
    allow_stale: bool = False


def default_out(profile: Profile, now: float | None = None) -> Path:
    """A new folder for a run given none: `experiments-out/<profile>-<YYYYmmdd-HHMMSS>` (UTC)."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(time.time() if now is None else now))
    out = DEFAULT_ROOT / f"{profile.name}-{stamp}"
    k = 1
    while out.exists():  # two runs in the same second
        out, k = DEFAULT_ROOT / f"{profile.name}-{stamp}-{k}", k + 1
    return out


def report_profile(out: Path) -> str | None:
    """Which profile's report `out` holds (sweep.json, else README.md's title); None when neither
    is there; "" for a README.md that is not a profile's report."""
    try:
        summary = json.loads((out / "sweep.json").read_text(encoding="utf-8"))
        if isinstance(summary, dict) and isinstance(summary.get("profile"), str):
            return str(summary["profile"])
    except (OSError, ValueError):
        pass
    try:
        first = (out / "README.md").read_text(encoding="utf-8").splitlines()[:1]
    except OSError:
        return None
    found = _TITLE.match(first[0]) if first else None
    return found.group(1) if found else ""


def check_target(profile: Profile, out: Path) -> None:
    """Refuse to write `profile`'s report over another profile's (or over another README.md)."""
    held = report_profile(out)
    if held is None or held == profile.name:
        return
    what = f"the report of profile {held!r}" if held else "a README.md that is no profile's report"
    raise ReportClashError(
        f"{out} holds {what}; profile {profile.name!r} would replace it. "
        f"Give another --out (or none: a new folder under {DEFAULT_ROOT}/)."
    )


def profile_command(profile: Profile, options: Options, out: Path | None = None) -> str:
    """The command line of these options (with `out` in place of the typed --out when given)."""
    args = list(profile.cli or ("uavsched", "experiments", "--profile", profile.name))
    where = out if out is not None else options.out
    if where is not None:
        args += ["--out", str(where)]
    if options.jobs is not None:
        args += ["--jobs", str(options.jobs)]
    if options.ray_address is not None:
        args += ["--ray-address", options.ray_address]
    if options.reuse is not None:
        args += ["--reuse", str(options.reuse)]
    for name in options.only:
        args += ["--only", name]
    if not options.train:
        args.append("--no-train")
    if options.allow_stale:
        args.append("--allow-stale")
    return shlex.join(args)


def _source_cache(reuse: Path) -> EpisodeCache:
    """`--reuse` names a cache (`DIR/episodes`, stored as `DIR/episodes.jsonl.gz`) or a sweep's folder."""
    if reuse.is_dir() and cache_file(reuse / EPISODES).is_file():
        return EpisodeCache(reuse / EPISODES)
    if not cache_file(reuse).is_file():
        raise ValueError(f"--reuse {reuse}: no episode cache there ({cache_file(reuse)} is missing)")
    return EpisodeCache(reuse)


def reuse_episodes(jobs: Sequence[AnyJob], out: Path, reuse: Path, allow_stale: bool = False) -> int:
    """Copy into OUT's cache the episodes the cache `reuse` holds for exactly these jobs (same
    name, same resolved policy); each keeps the code version and commit it was played at, and
    episodes of another code version are refused unless `allow_stale`. Trained checkpoints'
    episodes are never reused. Returns how many were copied."""
    source = _source_cache(reuse)
    plain = [j for j in jobs if isinstance(j, Job) and not j.label]
    target = EpisodeCache(out / EPISODES)
    wanted = [j for j in plain if target.find(j) is None and source.find(j) is not None]
    require_fresh(source, wanted, allow_stale)
    for job in wanted:
        record = source.find(job)
        if record is not None:
            target.records[job.key] = record
    if wanted:
        target.flush()
    return len(wanted)


def run_profile(
    profile: Profile,
    out: Path | None = None,
    workers: int | None = None,
    ray_address: str | None = None,
    console: Console | None = None,
    reuse: Path | None = None,
    only: Sequence[str] | None = None,
    train: bool = True,
    allow_stale: bool = False,
) -> SweepReport:
    """Run the profile's sweep into `out` (a new folder under experiments-out/ when None; only
    the tables named in `only`, when given; `workers` None: every core) and write the report
    of every table. Raises `ReportClashError` when `out` holds another profile's report and
    `experiments.episode_cache.StaleCacheError` for episodes of another code version."""
    started = time.time()
    options = Options(out, workers, ray_address, reuse, tuple(only or ()), train, allow_stale)
    target = out if out is not None else default_out(profile, started)
    check_target(profile, target)
    command = profile_command(profile, options)
    rerun = profile_command(profile, options, target)
    if ray_address is not None:
        target = (
            target.resolve()
        )  # a Ray worker's working directory is not ours: checkpoints by absolute path
    jobs = profile.jobs(target, only, train)
    reused = reuse_episodes(jobs, target, reuse, allow_stale) if reuse is not None else 0
    report = run_sweep(jobs, target, workers, ray_address, console, allow_stale)
    everything = Options(options.out or target, workers, ray_address, reuse, (), True, allow_stale)
    run = RunInfo(started, command, rerun, profile_command(profile, everything), reused, reuse, ray_address)
    write_report(profile, target, report, run)
    return report
