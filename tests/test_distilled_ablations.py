"""experiments/distilled_ablations.py: the table's arithmetic over cached episodes, and the
refusal to run without the variants' checkpoints."""

from __future__ import annotations

from pathlib import Path

import pytest

from experiments.baselines_table import write_cached
from experiments.distilled_ablations import VARIANTS, main, markdown, setting_rows, specs_of
from experiments.episode_cache import EpisodeCache
from policies.sim.metrics import EpisodeMetrics


def metrics(completion: float, energy_wh: float) -> EpisodeMetrics:
    return EpisodeMetrics(
        makespan_s=1000.0,
        completion_rate=completion,
        energy_wh=energy_wh,
        failure_rate=0.0,
        vehicles_lost=0,
        tasks_total=10,
        tasks_completed=round(10 * completion),
        tasks_failed=0,
        tasks_expired=0,
        decisions=5,
        decision_epochs=5,
        invalid_actions=0,
        charges=0,
        end_time_s=1000.0,
        wall_s=0.1,
    )


def test_rows_pair_each_variant_with_the_shipped_configuration_per_test_seed(tmp_path: Path) -> None:
    seeds, training = [2000, 2001], [0, 1]
    shipped, bc = VARIANTS[0], VARIANTS[1]
    # shipped: 1.0 and 0.8 on the two test seeds (both training seeds); bc: 0.9 and 0.6.
    values = {shipped.name: ((1.0, 0.8), 100.0), bc.name: ((0.9, 0.6), 150.0)}
    cache = EpisodeCache(tmp_path / "episodes")
    for v in (shipped, bc):
        (c0, c1), energy = values[v.name]
        for spec in specs_of(v, training):
            for seed, c in zip(seeds, (c0, c1), strict=True):
                write_cached(cache, spec, "temporal", 10, seed, metrics(c, energy))
    cache.flush()
    reread = EpisodeCache(tmp_path / "episodes")
    rows = {r["variant"]: r for r in setting_rows("temporal", 10, seeds, training, reread)}
    assert rows[shipped.name]["completion_mean"] == pytest.approx(0.9)
    assert "delta" not in rows[shipped.name]
    assert rows[bc.name]["delta"] == pytest.approx(-0.15)  # (−0.1 − 0.2) / 2
    assert rows[bc.name]["degradation"] == pytest.approx(0.15 / 0.9)
    assert rows[bc.name]["energy_ratio"] == pytest.approx(1.5)
    assert rows[VARIANTS[2].name]["missing"]  # nothing cached for it
    table = markdown(list(rows.values()))
    assert "(missing episodes)" in table
    assert "-0.150" in table


def test_it_refuses_to_run_before_the_checkpoints_are_trained(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["--training-seeds", "97", "--table-only"])
    assert "checkpoints not trained yet" in capsys.readouterr().err


def test_variants_select_a_subset_and_unknown_names_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cache = EpisodeCache(tmp_path / "episodes")
    base, defer_task_off = VARIANTS[0], next(v for v in VARIANTS if v.name == "defer_task off")
    for v, c in ((base, 1.0), (defer_task_off, 0.9)):
        for spec in specs_of(v, [2]):
            write_cached(cache, spec, "temporal", 10, 2000, metrics(c, 100.0))
    cache.flush()
    out = tmp_path / "table.md"
    args = ["--table-only", "--training-seeds", "2", "--seeds", "2000", "--settings", "temporal:10",
            "--cache", str(tmp_path / "episodes"), "--out", str(out)]  # fmt: skip
    assert main([*args, "--variants", "defer_task off"]) == 0
    table = out.read_text()
    assert "| temporal N=10 | base |" in table
    assert "| temporal N=10 | defer_task off | 0.900" in table
    assert "no last call" not in table.split("Variants:")[0]
    with pytest.raises(SystemExit):
        main([*args, "--variants", "no such variant"])
    assert "unknown ['no such variant']" in capsys.readouterr().err
