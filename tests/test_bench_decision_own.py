"""benchmarks/bench_decision.py --own: each policy timed on the snapshots of its own episode."""

from __future__ import annotations

import argparse
import importlib.util
import json
from pathlib import Path
from types import ModuleType

import pytest

from mock_vehicle.scenarios import generate
from policies.registry import load
from policies.sim import EventSimulator

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_decision.py"


def load_bench() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_decision_own", BENCH)
    if spec is None or spec.loader is None:
        raise ImportError(BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_each_policy_is_timed_on_its_own_episode(capsys: pytest.CaptureFixture[str]) -> None:
    bench = load_bench()
    args = argparse.Namespace(n=5, seed=1, repeats=2, scenario="multi_constraint", clock="cpu")
    out = bench.time_own_episodes(args, ["distilled:micro=pretrained", "greedy-fast"])
    rows = out["policies"]
    assert list(rows) == ["greedy", "distilled:micro=pretrained", "greedy-fast"]  # greedy first
    for spec, row in rows.items():
        # Its own episode: as many epochs as that policy meets when it plays the episode.
        recording = bench.Recording(load(spec))
        EventSimulator(generate("multi_constraint", 5, 1), recording, 1).run()
        assert row["epochs"] == len(recording.snapshots) > 0
        assert 0 < row["median_ms"] <= row["p99_ms"]
        ratio = row["median_ms"] / rows["greedy"]["median_ms"]
        assert row["median_over_greedy"] == pytest.approx(ratio, rel=0.01, abs=0.005)
    assert rows["greedy"]["median_over_greedy"] == 1.0
    json.dumps(out)
    assert "distilled:micro=pretrained" in capsys.readouterr().out


def test_a_replayed_snapshot_builds_its_views_again() -> None:
    bench = load_bench()
    recording = bench.Recording(load("greedy"))
    EventSimulator(generate("baseline", 3, 0), recording, 0).run()
    snap = recording.snapshots[0]
    snap.vehicle(snap.fleet.ids[0])  # memoises the id index
    assert "_vehicle_index" in snap.__dict__
    bench.forget_views(snap)
    assert not set(bench._MEMOISED) & set(snap.__dict__)
    assert "_vehicle_index" in bench._MEMOISED


def test_own_specs_put_greedy_first_and_default_to_the_shipped_policy() -> None:
    bench = load_bench()
    assert bench.own_specs([]) == ["greedy", "distilled:micro=pretrained"]
    assert bench.own_specs(["ortools", "greedy"]) == ["greedy", "ortools"]
