"""A smoke run of benchmarks/bench_decision.py: a small fleet, one pass, every timer reported."""

from __future__ import annotations

import argparse
import importlib.util
import json
from pathlib import Path
from types import ModuleType

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_decision.py"


def load_bench() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_decision", BENCH)
    assert spec is not None
    assert spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_bench_decision_smoke(capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("torch")
    bench = load_bench()
    args = argparse.Namespace(
        n=5, seed=0, repeats=1, scenario="multi_constraint", reference=True, clock="cpu"
    )
    out = bench.run(args)
    assert out["decisions"] == out["snapshots"] > 0
    assert out["weights"] in ("checkpoint", "random")
    for key in ("featurize", "forward", "decode", "pipeline", "decide", "greedy", "ref_featurize"):
        assert out[f"{key}_median_ms"] > 0
        assert out[f"{key}_p99_ms"] >= out[f"{key}_median_ms"]
    json.dumps(out)
    text = capsys.readouterr().out
    assert "AH-SMDP weights:" in text
    assert "AH-SMDP / greedy" in text


def test_bench_decision_times_the_named_baselines(capsys: pytest.CaptureFixture[str]) -> None:
    bench = load_bench()
    args = argparse.Namespace(
        n=3,
        seed=0,
        repeats=1,
        scenario="baseline",
        reference=False,
        clock="cpu",
        baselines=["greedy-fast", "pyvrp:iters=5"],
        baseline_repeats=1,
    )
    out = bench.run(args)
    assert set(out["baselines"]) == {"greedy-fast", "pyvrp:iters=5"}
    for timing in out["baselines"].values():
        assert timing["median_ms"] > 0
        assert timing["p99_ms"] >= timing["median_ms"]
    assert "pyvrp:iters=5" in capsys.readouterr().out
    assert bench.baseline_specs(["greedy"]) == ["greedy"]
    assert "greedy+micro:pretrained" in bench.baseline_specs(["all"])
