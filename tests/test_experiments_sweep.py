"""Sweeps: jobs on a process pool (or Ray), one result file per job, reruns skip, failures reported."""

from __future__ import annotations

import io
import json
import sys
from pathlib import Path
from typing import Any

import pytest
from rich.console import Console
from typer.testing import CliRunner

from experiments.episode_cache import CODE_VERSION, EpisodeCache
from experiments.profiles import PROFILES
from experiments.runner import run_profile
from experiments.sweep import EPISODES, FAILED, Job, TrainJob, code_version, grid, run_sweep
from policies.sim.metrics import TIMING_FIELDS
from policies.sim.paired import play
from scheduler.cli import app

QUIET = Console(file=io.StringIO(), width=120)


def _record(out: Path, job: Job) -> dict[str, Any]:
    record = EpisodeCache(out / EPISODES).find(job)
    assert record is not None, job.key
    return record


def _metrics_sans_wall(out: Path, job: Job) -> dict[str, float]:
    raw = _record(out, job)["metrics"]
    return {k: v for k, v in raw.items() if k not in TIMING_FIELDS}


def test_jobs_grid_key_and_command() -> None:
    jobs = grid(["greedy", "ortools:limit=0.5"], [("temporal", 3), ("baseline", 10)], [1, 2])
    assert len(jobs) == 8
    job = Job("ortools:limit=0.5", "temporal", 3, 7)
    assert job.key == "ortools_limit_0.5/temporal-n3-s7"
    assert (
        job.command
        == "uavsched simulate --policy ortools:limit=0.5 --scenario temporal --n 3 --seed 7 --json"
    )
    assert job.identity()["policy"] == {"name": "ortools", "options": {"limit": "0.5"}, "files": {}}


def test_a_sweep_files_every_episode_in_one_cache_and_a_rerun_skips(tmp_path: Path) -> None:
    jobs = grid(["greedy"], [("temporal", 3), ("multi_constraint", 3)], [100, 101])
    report = run_sweep(jobs, tmp_path, workers=1, console=QUIET)
    assert (report.total, report.played, report.skipped, report.failed) == (4, 4, 0, [])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episodes.jsonl.gz"]  # one file, no journal
    version = code_version()
    for job in jobs:
        payload = _record(tmp_path, job)
        assert (payload["policy"], payload["scenario"], payload["n"], payload["seed"]) == (
            job.policy,
            job.scenario,
            job.n,
            job.seed,
        )
        assert (payload["commit"], payload["code_version"]) == (version, CODE_VERSION)
        assert payload["command"] == job.command
        direct = play(job.policy, job.scenario, job.n, job.seed).as_dict()
        expected = {k: v for k, v in direct.items() if k not in TIMING_FIELDS}
        assert _metrics_sans_wall(tmp_path, job) == expected
    before = {j: _record(tmp_path, j) for j in jobs}
    again = run_sweep([*jobs, Job("greedy", "temporal", 3, 102)], tmp_path, workers=1, console=QUIET)
    assert (again.total, again.played, again.skipped) == (5, 1, 4)
    assert {j: _record(tmp_path, j) for j in jobs} == before


def test_a_failing_job_is_reported_with_its_log_and_the_sweep_goes_on(tmp_path: Path) -> None:
    good = Job("greedy", "temporal", 3, 100)
    bad = Job("no-such-policy", "temporal", 3, 100)
    worse = Job("greedy", "no-such-scenario", 3, 100)
    report = run_sweep([bad, good, worse], tmp_path, workers=1, console=QUIET)
    assert report.played == 1
    assert sorted(report.failed) == sorted([bad.key, worse.key])
    cache = EpisodeCache(tmp_path / EPISODES)
    assert cache.find(good) is not None
    assert cache.find(bad) is None
    logs = sorted((tmp_path / FAILED).iterdir())
    assert len(logs) == 2
    text = (tmp_path / FAILED / f"{bad.key.replace('/', '__')}.log").read_text(encoding="utf-8")
    assert "Traceback" in text
    assert "no-such-policy" in text
    assert bad.command in text
    # Failed jobs are not marked done: the next run tries them again.
    assert run_sweep([bad, good], tmp_path, workers=1, console=QUIET).failed == [bad.key]


@pytest.mark.slow
def test_quick_profile_end_to_end_on_a_process_pool(tmp_path: Path) -> None:
    out = tmp_path / "reports"
    result = CliRunner().invoke(app, ["experiments", "--profile", "quick", "--out", str(out), "--jobs", "2"])
    assert result.exit_code == 0, result.output
    profile = PROFILES["quick"]
    jobs = profile.jobs(out)
    trains = [j for j in jobs if isinstance(j, TrainJob)]
    assert len(trains) == 2  # ahsmdp and h-smdp, one training seed
    summary = json.loads((out / "sweep.json").read_text(encoding="utf-8"))
    assert summary["played"] == len(jobs)
    assert summary["failed"] == []
    assert summary["missing"] == []
    assert summary["backend"] == "process-pool"
    for job in jobs:
        if isinstance(job, TrainJob):
            assert job.result_path(out).is_file()
        else:
            assert EpisodeCache(out / EPISODES).find(job) is not None
        assert job.key in summary["results"]
    for train in trains:
        done = json.loads(train.result_path(out).read_text(encoding="utf-8"))
        assert done["job"] == train.key
        assert done["episodes"] == 3
        assert (train.checkpoint(out) / "metrics.csv").is_file()
    readme = (out / "README.md").read_text(encoding="utf-8")
    assert "uavsched experiments --profile quick" in readme
    for policy in ("greedy", "ga-replan:population=8,generations=4,replan_generations=2"):
        assert f"| {policy} |" in readme
    assert "| ahsmdp |" in readme
    assert "| h-smdp |" in readme
    assert "missing" not in readme
    assert "not played" not in readme
    for png in ("scenarios.png", "ablations-training.png"):
        assert (out / png).stat().st_size > 1000
        assert f"]({png})" in readme
    # The pool gives what one process gives, job for job (training included: the episodes
    # of each checkpoint are the same).
    serial = tmp_path / "serial"
    run_profile(profile, serial, workers=1, console=QUIET)
    for job, twin in zip(jobs, profile.jobs(serial), strict=True):
        if isinstance(job, Job):
            assert isinstance(twin, Job)
            assert _metrics_sans_wall(out, job) == _metrics_sans_wall(serial, twin)
    rerun = CliRunner().invoke(app, ["experiments", "--profile", "quick", "--out", str(out), "--jobs", "2"])
    assert rerun.exit_code == 0
    assert f"0 played, {len(jobs)} already done" in rerun.output


def test_unknown_profile_is_a_clean_error(tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["experiments", "--profile", "nope", "--out", str(tmp_path)])
    assert result.exit_code == 2
    assert "unknown profile 'nope'" in result.output


def test_ray_address_without_ray_says_how_to_get_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` fails as on a machine without it
    with pytest.raises(RuntimeError, match=r"uavsched\[ray\]"):
        run_sweep(
            [Job("greedy", "temporal", 3, 100)], tmp_path, workers=1, ray_address="local", console=QUIET
        )
    result = CliRunner().invoke(
        app, ["experiments", "--profile", "quick", "--out", str(tmp_path), "--ray-address", "local"]
    )
    assert result.exit_code == 2
    assert "uavsched[ray]" in result.output


@pytest.mark.slow
def test_ray_matches_the_pool(tmp_path: Path) -> None:
    # Ray is a dev dependency: a missing package fails this test rather than skipping it.
    profile = PROFILES["quick"]
    run_profile(profile, tmp_path / "pool", workers=2, console=QUIET)
    run_profile(profile, tmp_path / "ray", workers=2, ray_address="local", console=QUIET)
    for job, twin in zip(profile.jobs(tmp_path / "ray"), profile.jobs(tmp_path / "pool"), strict=True):
        if isinstance(job, Job):
            assert isinstance(twin, Job)
            assert _metrics_sans_wall(tmp_path / "ray", job) == _metrics_sans_wall(tmp_path / "pool", twin)


def test_a_sweep_logged_to_a_file_prints_a_line_per_job(tmp_path: Path) -> None:
    log = io.StringIO()
    jobs = grid(["greedy"], [("temporal", 3)], [100, 101])
    run_sweep(jobs, tmp_path, workers=1, console=Console(file=log, width=200))
    lines = [line for line in log.getvalue().splitlines() if line.startswith("[")]
    assert [line.split(",")[0] for line in lines] == ["[1/2", "[2/2"]
    assert "greedy/temporal-n3-s10" in lines[0]
    assert "completion" in lines[1]
