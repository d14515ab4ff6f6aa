"""Profiles, training jobs and the report: what the `paper` profile would run and write."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
from typer.testing import CliRunner

from experiments.ablations import variant, variant_config
from experiments.episode_cache import LEGACY, EpisodeCache, StaleCacheError, stamp
from experiments.jobs import EPISODES, Job
from experiments.paper_claims import PAPER_CLAIMS, claims_section
from experiments.profiles import PROFILES, Table, TrainedTable
from experiments.report import RunInfo, write_report
from experiments.rows import Row, table_rows
from experiments.runner import reuse_episodes
from experiments.sweep import SweepReport
from experiments.train_jobs import TrainJob
from policies.sim.metrics import EpisodeMetrics
from scheduler.cli import app


def _metrics(completion: float, energy_wh: float = 500.0, failed: int = 0) -> EpisodeMetrics:
    return EpisodeMetrics(
        makespan_s=2000.0,
        completion_rate=completion,
        energy_wh=energy_wh,
        failure_rate=failed / 50,
        vehicles_lost=0,
        tasks_total=50,
        tasks_completed=round(50 * completion),
        tasks_failed=failed,
        tasks_expired=0,
        decisions=100,
        decision_epochs=80,
        invalid_actions=0,
        charges=3,
        end_time_s=3600.0,
        wall_s=1.0,
    )


def test_sensitivity_variants_change_one_reward_parameter() -> None:
    cfg = variant_config("kappa_e=8", "multi_constraint", 10, 1, 50)
    base = variant_config("ahsmdp", "multi_constraint", 10, 1, 50)
    assert cfg.env.reward.kappa_e == 8.0
    assert cfg.env.reward.model_copy(update={"kappa_e": base.env.reward.kappa_e}) == base.env.reward
    assert cfg.env.masking == base.env.masking
    assert cfg.hierarchy == base.hierarchy
    assert variant_config("rho_threshold=0.4", "temporal", 5, 0, 9).env.reward.rho_threshold == 0.4
    for bad in ("kappa_t=3", "rho_threshold=", "nonsense"):
        with pytest.raises(ValueError, match="unknown variant"):
            variant(bad)
    with pytest.raises(ValueError, match="unknown variant"):
        TrainJob("kappa_x=1", "multi_constraint", 10, 0, 10)


def test_a_training_job_names_its_checkpoint_command_and_episodes() -> None:
    job = TrainJob("rho_threshold=0.8", "multi_constraint", 10, 2, 1000)
    out = Path("reports/paper")
    assert job.key == "train/multi_constraint-n10-e1000-s2/rho_threshold_0.8"
    assert job.checkpoint(out) == out / "train/multi_constraint-n10-e1000-s2/rho_threshold_0.8"
    assert job.result_path(out) == job.checkpoint(out) / "job.json"
    # By hand, experiments/ablations.py trains the same checkpoint folder.
    assert job.command_for(out) == (
        "python experiments/ablations.py --variants rho_threshold=0.8 --scenario multi_constraint --n 10 "
        "--episodes 1000 --seed 2 --out reports/paper/train/multi_constraint-n10-e1000-s2"
    )
    episode = job.policy_job(out, "multi_constraint", 50, 2003)
    assert episode.policy == str(job.checkpoint(out))
    assert episode.key == "trained-rho_threshold_0.8-s2/multi_constraint-n50-s2003"


def test_the_paper_profile_covers_the_papers_section_4() -> None:
    paper = PROFILES["paper"]
    out = Path("reports/paper")
    names = [t.name for t in paper.tables]
    assert names == ["scenarios", "scale", "ablations", "allocator", "kappa_e", "rho_threshold"]
    scenarios, scale = paper.tables[0], paper.tables[1]
    assert isinstance(scenarios, Table)
    assert isinstance(scale, Table)
    for algo in ("pretrained", "mappo", "ippo", "smdp", "ga", "ga-replan", "ortools", "oracle", "greedy"):
        assert algo in scenarios.policies
    assert {s for s, _ in scenarios.settings} == {"baseline", "temporal", "multi_constraint"}
    assert [n for _, n in scale.settings] == [10, 20, 30, 50]
    ablations = paper.tables[2]
    assert isinstance(ablations, TrainedTable)
    assert len(ablations.train_seeds) >= 3
    allocator = paper.tables[3]
    assert isinstance(allocator, Table)
    # Table 2's other side: AH-SMDP from scratch beside the allocator trained three ways, 3 seeds each
    assert allocator.policies[0] == "pretrained"
    assert sum("experiments/results/finetune/seed-" in p for p in allocator.policies) == 3
    assert sum("distilled-family/checkpoints/seed-" in p for p in allocator.policies) == 3
    assert sum("distilled/checkpoints/seed-" in p for p in allocator.policies) == 3
    jobs = paper.jobs(out)
    trains = [j for j in jobs if isinstance(j, TrainJob)]
    # 6 ablations + κ_e at 2, 8, 11 + ρ_threshold at 0.4, 0.8 (the defaults are the ahsmdp run), 3 seeds each
    assert len(trains) == (6 + 3 + 2) * 3
    assert len({j.key for j in jobs}) == len(jobs)
    assert all(j.seed in range(2000, 2005) for j in jobs if isinstance(j, Job))


def test_an_unplayed_profile_reports_what_is_missing(tmp_path: Path) -> None:
    paper = PROFILES["paper"]
    total = len(paper.jobs(tmp_path))
    command = "uavsched experiments --profile paper --out x"
    write_report(paper, tmp_path, SweepReport(total=total), RunInfo(0.0, command))
    readme = (tmp_path / "README.md").read_text(encoding="utf-8")
    assert f"- Command: `{command}`" in readme
    assert f"0 of {total} jobs have results ({total} to go" in readme
    assert "(5 of 5 episodes missing)" in readme
    assert "(0 of 3 training seeds played)" in readme
    assert readme.count("(not all played yet)") == len(PAPER_CLAIMS)
    assert json.loads((tmp_path / "sweep.json").read_text())["missing"]


def _row(policy: str, completion: float, scenario: str = "temporal") -> Row:
    eps = tuple(_metrics(completion) for _ in range(5))
    return Row("scenarios", policy, scenario, 10, eps, tuple(range(2000, 2005)), 5)


def test_a_claim_holds_or_not_by_the_numbers() -> None:
    rows = {"scenarios": [_row("pretrained", 0.9), _row("mappo", 0.8), _row("ippo", 0.7)]}
    text = claims_section("paper", rows)
    assert (
        "| Temporal scenario: AH-SMDP (98.7 %) completes more than MAPPO (70.2 %) and PPO (60.5 %) | AH-SMDP"
        in text
    )
    assert "| MAPPO 80.0%, independent PPO 70.0% | yes |" in text
    temporal = next(c for c in PAPER_CLAIMS if c.paper.startswith("Temporal"))
    assert temporal.measure(rows) == ("AH-SMDP 90.0%, MAPPO 80.0%, independent PPO 70.0%", True)
    mappo = next(c for c in PAPER_CLAIMS if c.paper.startswith("Temporal scenario: MAPPO"))
    assert mappo.measure(rows) == ("MAPPO 80.0%, independent PPO 70.0%", True)
    rows["scenarios"][1] = _row("mappo", 0.95)
    got = temporal.measure(rows)
    assert got is not None
    assert got[1] is False
    # A baseline above AH-SMDP on every seed is listed with its interval.
    ahead = replace(_row("ortools", 0.95), episodes=tuple(_metrics(0.9 + 0.01 * k) for k in range(1, 6)))
    text = claims_section("paper", {"scenarios": [_row("pretrained", 0.9), ahead]})
    assert "temporal N = 10: `ortools` +0.030" in text
    assert claims_section("quick", rows) == ""


def _cache_with(folder: Path, *jobs: Job, version: str | None = None) -> EpisodeCache:
    cache = EpisodeCache(folder)
    for job in jobs:
        payload = {"commit": "abc", "metrics": _metrics(0.5).as_dict()}
        cache.put(stamp(job, payload) if version is None else stamp(job, payload, version))
    cache.flush()
    return cache


def test_rows_read_the_episode_cache(tmp_path: Path) -> None:
    table = PROFILES["quick"].tables[0]
    _cache_with(tmp_path / EPISODES, Job("greedy", "multi_constraint", 3, 100))
    rows = {(r.policy, r.scenario): r for r in table_rows(table, tmp_path)}
    got = rows[("greedy", "multi_constraint")]
    assert (len(got.episodes), got.expected, got.complete) == (1, 2, False)
    assert got.episodes[0].completion_rate == 0.5
    assert got.decision_ms is None  # a result from before decide_cpu_s was measured
    timed = replace(
        got, episodes=(replace(_metrics(0.5), decide_cpu_s=0.4), replace(_metrics(0.5), decide_cpu_s=0.8))
    )
    assert timed.decision_ms == pytest.approx(1000 * 0.6 / 80)  # median of 0.4 and 0.8 s over 80 epochs


def test_reuse_copies_only_matching_plain_episodes(tmp_path: Path) -> None:
    plain = Job("greedy", "temporal", 3, 100)
    trained = TrainJob("ahsmdp", "multi_constraint", 3, 0, 3).policy_job(tmp_path / "out", "temporal", 3, 100)
    other = Job("greedy", "temporal", 3, 101)
    _cache_with(tmp_path / "cache" / "episodes", plain, trained, Job("ortools", "temporal", 3, 101))
    out = tmp_path / "out"
    assert reuse_episodes([plain, trained, other], out, tmp_path / "cache" / "episodes") == 1
    copied = EpisodeCache(out / EPISODES).find(plain)
    assert copied is not None
    assert copied["commit"] == "abc"
    assert EpisodeCache(out / EPISODES).find(trained) is None  # a trained checkpoint's: never reused
    assert EpisodeCache(out / EPISODES).find(other) is None  # another policy's episode of that seed
    assert reuse_episodes([plain], out, tmp_path / "cache") == 0  # a sweep's folder; already there


def test_reuse_refuses_stale_episodes_unless_allowed(tmp_path: Path) -> None:
    plain = Job("greedy", "temporal", 3, 100)
    _cache_with(tmp_path / "cache", plain, version=LEGACY)
    with pytest.raises(StaleCacheError, match="legacy"):
        reuse_episodes([plain], tmp_path / "out", tmp_path / "cache")
    assert EpisodeCache(tmp_path / "out" / EPISODES).find(plain) is None
    assert reuse_episodes([plain], tmp_path / "out", tmp_path / "cache", allow_stale=True) == 1


def test_a_report_of_stale_episodes_says_which_code_versions_it_holds(tmp_path: Path) -> None:
    quick = PROFILES["quick"]
    table = quick.tables[0]
    assert isinstance(table, Table)
    jobs = [j for j in table.jobs(tmp_path) if isinstance(j, Job)]
    _cache_with(tmp_path / EPISODES, *jobs[:2], version=LEGACY)
    _cache_with(tmp_path / EPISODES, *jobs[2:])
    write_report(quick, tmp_path, SweepReport(total=len(jobs)), RunInfo(0.0, "x"))
    readme = (tmp_path / "README.md").read_text(encoding="utf-8")
    assert "- Built from episodes of several code versions: legacy (2 episodes), results-" in readme
    summary = json.loads((tmp_path / "sweep.json").read_text())
    assert summary["results_code_versions"][LEGACY] == 2


def test_only_runs_the_named_tables(tmp_path: Path) -> None:
    paper = PROFILES["paper"]
    scale = paper.jobs(tmp_path, only=["scale"])
    assert {(j.scenario, j.n) for j in scale if isinstance(j, Job)} == {
        ("multi_constraint", n) for n in (10, 20, 30, 50)
    }
    assert not any(isinstance(j, TrainJob) for j in scale)
    with pytest.raises(ValueError, match="has no table nope"):
        paper.jobs(tmp_path, only=["nope"])
    result = CliRunner().invoke(
        app, ["experiments", "--profile", "paper", "--out", str(tmp_path), "--only", "nope", "--jobs", "1"]
    )
    assert result.exit_code == 2
    assert (
        "has no table nope (tables: scenarios, scale, ablations, allocator, kappa_e, rho_threshold)"
        in result.output
    )


def test_no_train_plays_only_what_is_trained(tmp_path: Path) -> None:
    paper = PROFILES["paper"]
    assert not paper.jobs(tmp_path, only=["ablations"], train=False)
    done = TrainJob("h-smdp", "multi_constraint", 10, 1, 1000)
    done.result_path(tmp_path).parent.mkdir(parents=True)
    done.result_path(tmp_path).write_text(json.dumps({"job": done.key}))
    jobs = paper.jobs(tmp_path, only=["ablations"], train=False)
    assert [j for j in jobs if isinstance(j, TrainJob)] == [done]
    episodes = [j for j in jobs if isinstance(j, Job)]
    assert {j.label for j in episodes} == {"trained-h-smdp-s1"}
    assert sorted(j.seed for j in episodes) == list(range(2000, 2005))
    assert len(paper.jobs(tmp_path, only=["ablations"])) == 6 * 3 * (1 + 5)  # with training: all of it
