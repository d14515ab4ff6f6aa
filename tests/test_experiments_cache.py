"""The episode cache (experiments.episode_cache) and `uavsched experiments`' output folder:
one deterministic compressed file, keyed on the resolved policy, stale episodes refused, a
default folder that is new and never the tracked reports/, and another profile's report kept."""

from __future__ import annotations

import functools
import gzip
import io
import json
import shutil
from dataclasses import replace
from pathlib import Path

import pytest
from rich.console import Console
from typer.testing import CliRunner

from experiments.episode_cache import (
    CODE_VERSION,
    LEGACY,
    EpisodeCache,
    StaleCacheError,
    cache_file,
    episode_key,
    resolve_policy,
    stamp,
)
from experiments.jobs import EPISODES, Job
from experiments.profiles import PROFILES, Profile, Table
from experiments.runner import ReportClashError, run_profile
from experiments.sweep import run_sweep
from policies.registry import PRETRAINED_DIR
from policies.sim.metrics import EpisodeMetrics
from policies.sim.paired import play
from scheduler.cli import app

QUIET = Console(file=io.StringIO(), width=120)
TINY = Profile(
    "tiny",
    "one greedy episode",
    (Table("scenarios", "greedy, temporal N = 3", ("greedy",), (("temporal", 3),), (100,), "greedy"),),
)


@functools.cache
def _played() -> EpisodeMetrics:
    return play("greedy", "temporal", 3, 100)


def _record(job: Job, completion: float, version: str = CODE_VERSION) -> dict[str, object]:
    metrics = replace(_played(), completion_rate=completion)
    return stamp(job, {"policy": job.policy, "metrics": metrics.as_dict()}, version)


def test_the_cache_file_is_the_same_bytes_for_the_same_episodes(tmp_path: Path) -> None:
    jobs = [Job("greedy", "temporal", 3, s) for s in (102, 100, 101)]
    a, b = EpisodeCache(tmp_path / "a" / "episodes"), EpisodeCache(tmp_path / "b" / "episodes")
    for job in jobs:
        a.put(_record(job, 0.5))
    for job in reversed(jobs):
        b.put(_record(job, 0.5))
    a.flush()
    b.flush()
    assert a.path == tmp_path / "a" / "episodes.jsonl.gz"
    assert a.path.read_bytes() == b.path.read_bytes()
    assert a.path.read_bytes()[4:8] == b"\0\0\0\0"  # gzip's timestamp: 0
    lines = gzip.decompress(a.path.read_bytes()).decode().splitlines()
    assert [json.loads(line)["name"] for line in lines] == sorted(j.key for j in jobs)
    assert not a.journal.exists()


def test_episodes_a_killed_sweep_journalled_are_kept(tmp_path: Path) -> None:
    cache = EpisodeCache(tmp_path / "episodes")
    job = Job("greedy", "temporal", 3, 100)
    cache.put(_record(job, 0.5))  # journalled, never flushed
    with cache.journal.open("a", encoding="utf-8") as f:
        f.write('{"name": "half a li')  # the line being written when it was killed
    reopened = EpisodeCache(tmp_path / "episodes")
    assert reopened.find(job) is not None
    assert len(reopened) == 1
    assert not reopened.journal.exists()
    assert cache_file(tmp_path / "episodes").is_file()


def test_two_sweeps_sharing_a_cache_lose_none_of_each_others_episodes(tmp_path: Path) -> None:
    """Each opens the cache, plays, flushes; the second to open folds the first's journal and
    the first flushes last: every episode either played is in the file."""
    first, ours, theirs = (Job("greedy", "temporal", 3, s) for s in (100, 101, 102))
    a = EpisodeCache(tmp_path / "episodes")
    a.put(_record(first, 0.5))
    b = EpisodeCache(tmp_path / "episodes")  # folds a's journal into the file, removes it
    a.put(_record(ours, 0.6))  # a new journal, which b's flush removes
    b.put(_record(theirs, 0.7))
    b.flush()
    a.flush()
    reread = EpisodeCache(tmp_path / "episodes")
    assert len(reread) == 3
    assert reread.metrics(ours) is not None
    assert reread.metrics(theirs) is not None
    assert reread.metrics(ours).completion_rate == 0.6  # type: ignore[union-attr]
    a.drop([theirs.key])  # what a drops stays dropped, though b wrote it
    assert EpisodeCache(tmp_path / "episodes").find(theirs) is None


def test_the_key_is_the_resolved_policy_and_changes_with_its_manifest(tmp_path: Path) -> None:
    checkpoint = tmp_path / "distilled"
    shutil.copytree(PRETRAINED_DIR / "distilled", checkpoint)
    job = Job(f"distilled:checkpoint={checkpoint}", "temporal", 3, 100)
    resolved = resolve_policy(job.policy)
    assert resolved["name"] == "distilled"
    assert set(resolved["files"]["checkpoint"]) == {"manifest.json", "weights.npz"}
    cache = EpisodeCache(tmp_path / "episodes")
    cache.put(_record(job, 0.5))
    before = episode_key(job.identity())
    assert cache.find(job) is not None
    manifest = checkpoint / "manifest.json"
    manifest.write_text(manifest.read_text(encoding="utf-8").replace("}", ', "stop_margin": 9}', 1))
    assert episode_key(job.identity()) != before
    assert cache.find(job) is None  # the same name, another policy: to be played again
    # A bare name resolves to the files it loads by default; the label is not part of it.
    assert resolve_policy("distilled")["files"]["checkpoint"]["manifest.json"]
    assert resolve_policy("ga-replan")["options"] == {"replan": "true"}
    assert Job("greedy", "temporal", 3, 1).identity() == Job("greedy", "temporal", 3, 1, "x").identity()


def test_a_stale_cache_is_refused_unless_allowed(tmp_path: Path) -> None:
    job = Job("greedy", "temporal", 3, 100)
    cache = EpisodeCache(tmp_path / EPISODES)
    cache.put(_record(job, 0.25, LEGACY))
    cache.flush()
    with pytest.raises(StaleCacheError, match=r"1 cached episodes .*legacy.*--allow-stale"):
        run_sweep([job], tmp_path, workers=1, console=QUIET)
    report = run_sweep([job], tmp_path, workers=1, console=QUIET, allow_stale=True)
    assert (report.played, report.skipped) == (0, 1)
    record = EpisodeCache(tmp_path / EPISODES).find(job)
    assert record is not None
    assert record["code_version"] == LEGACY  # used as it is, not replayed


def test_without_out_a_run_goes_to_a_new_folder_and_says_what_was_typed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setitem(PROFILES, "tiny", TINY)
    result = CliRunner().invoke(app, ["experiments", "--profile", "tiny"])
    assert result.exit_code == 0, result.output
    (folder,) = (tmp_path / "experiments-out").iterdir()
    assert folder.name.startswith("tiny-")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["experiments-out"]  # no reports/
    readme = (folder / "README.md").read_text(encoding="utf-8")
    rerun = f"uavsched experiments --profile tiny --out experiments-out/{folder.name}"
    assert (
        f"- Command: `uavsched experiments --profile tiny` (to resume into this folder: `{rerun}`)" in readme
    )
    assert "--jobs" not in readme  # none typed
    assert json.loads((folder / "sweep.json").read_text())["rerun"] == rerun
    again = CliRunner().invoke(app, ["experiments", "--profile", "tiny"])
    assert again.exit_code == 0
    assert len(list((tmp_path / "experiments-out").iterdir())) == 2  # a new folder again
    given = CliRunner().invoke(app, ["experiments", "--profile", "tiny", "--out", str(folder), "--jobs", "1"])
    assert given.exit_code == 0
    header = (folder / "README.md").read_text(encoding="utf-8")
    assert f"- Command: `uavsched experiments --profile tiny --out {folder} --jobs 1`\n" in header


def test_a_sweep_refuses_to_write_over_another_profiles_report(tmp_path: Path) -> None:
    out = tmp_path / "reports"
    out.mkdir()
    (out / "sweep.json").write_text(json.dumps({"profile": "paper"}))
    with pytest.raises(ReportClashError, match="holds the report of profile 'paper'; profile 'tiny'"):
        run_profile(TINY, out, workers=1, console=QUIET)
    result = CliRunner().invoke(app, ["experiments", "--profile", "quick", "--out", str(out)])
    assert result.exit_code == 2
    assert "profile 'paper'" in result.output
    assert "profile 'quick'" in result.output
    index = tmp_path / "index"
    index.mkdir()
    (index / "README.md").write_text("# Reports\n\nEvery folder is one sweep.\n")
    with pytest.raises(ReportClashError, match="a README.md that is no profile's report"):
        run_profile(TINY, index, workers=1, console=QUIET)
    assert (index / "README.md").read_text().startswith("# Reports")
    assert not cache_file(out / EPISODES).exists()  # nothing was played into either


def test_the_ray_option_names_the_ray_extra() -> None:
    result = CliRunner().invoke(app, ["experiments", "--help"], env={"COLUMNS": "200"})
    assert "uavsched[ray]" in result.output
    assert "the uavsched extra" not in result.output
