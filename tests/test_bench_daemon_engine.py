"""A smoke run of benchmarks/bench_daemon_engine.py: one short episode by each engine, every field."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from types import ModuleType

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_daemon_engine.py"


def load_bench() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_daemon_engine", BENCH)
    assert spec is not None
    assert spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_bench_daemon_engine_smoke(capsys: pytest.CaptureFixture[str]) -> None:
    bench = load_bench()
    argv = ["--scenario", "temporal", "--n", "2", "--seeds", "1000", "--policy", "greedy"]
    out = bench.run(bench.parse_args([*argv, "--speedup", "200", "--json"]))
    (row,) = out["per_seed"]
    assert row["seed"] == 1000
    assert 0 < out["event_wall_s_median"] < out["daemon_wall_s_median"]
    # The daemon's episode cannot beat its mission time over the speedup, and the whole run
    # (set-up, shut-down) takes longer than the episode.
    floor_s, episode_s = out["daemon_floor_s_median"], out["daemon_episode_wall_s_median"]
    assert 0.9 * floor_s <= episode_s < out["daemon_wall_s_median"]
    assert out["ratio_median"] == row["daemon_wall_s"] / row["event_wall_s"] > 1
    assert row["daemon_mission_s"] > 0
    assert row["event_mission_s"] > 0
    text = capsys.readouterr().out
    assert "daemon / event" in text
    assert json.loads(text.strip().splitlines()[-1]) == json.loads(json.dumps(out))
