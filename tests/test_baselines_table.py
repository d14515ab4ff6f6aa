"""experiments/baselines_table.py: episodes cached per (policy, scenario, N, seed) in one file, a
rerun plays only what is missing, a policy that does not load is skipped and named."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import pytest

from experiments.episode_cache import EpisodeCache

SCRIPT = Path(__file__).resolve().parents[1] / "experiments" / "baselines_table.py"


def load_script() -> ModuleType:
    spec = importlib.util.spec_from_file_location("baselines_table", SCRIPT)
    assert spec is not None
    assert spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_cached_resumable_and_skipping(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bt = load_script()
    settings = [("baseline", 3)]
    seeds = [1, 2]
    specs, skipped = bt.available(["greedy", "greedy-fast", "no-such-policy"])
    assert specs == ["greedy", "greedy-fast"]
    assert "no-such-policy" in skipped
    cache = EpisodeCache(tmp_path / "episodes")
    played, failed = bt.run_missing(specs, settings, seeds, cache, 1)
    assert (played, failed) == (4, {})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episodes.jsonl.gz"]  # one file
    reread = EpisodeCache(tmp_path / "episodes")
    assert bt.cached_metrics(reread, "greedy", "baseline", 3, 2) is not None
    # A rerun plays nothing; dropping one episode replays exactly that one.
    assert bt.run_missing(specs, settings, seeds, reread, 1) == (0, {})
    assert reread.drop(["greedy/baseline-n3-s2"]) == 1
    assert bt.run_missing(specs, settings, seeds, EpisodeCache(tmp_path / "episodes"), 1) == (1, {})
    text, rows = bt.table(specs, settings, seeds, EpisodeCache(tmp_path / "episodes"), "greedy")
    assert [r["policy"] for r in rows] == ["greedy", "greedy-fast"]
    assert "greedy-fast" in text
    assert "/" in text.splitlines()[-1]  # wins/ties/losses against the reference
    capsys.readouterr()
