"""A smoke run of benchmarks/bench_bridge.py: a few vehicles for a fraction of a second, every field."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path
from types import ModuleType

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_bridge.py"


def load_bench() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_bridge", BENCH)
    assert spec is not None
    assert spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_bench_bridge_smoke(capsys: pytest.CaptureFixture[str]) -> None:
    bench = load_bench()
    args = bench.parse_args(
        ["--vehicles", "3", "--rounds", "2", "--replay-s", "1", "--live-s", "1.2", "--json"]
    )
    out = bench.run(args)
    assert out["replay_messages"] == 3 * 10  # 3 vehicles, 10 ticks
    assert out["replay_events"] >= 3  # a MISSION_ITEM_REACHED per vehicle in the first cycle
    for key in ("bare_us_per_msg_median", "bridge_us_per_msg_median", "overhead_ratio_median"):
        assert out[key] > 0
    assert out["live_frames_sent"] == 3 * 12
    assert out["live_vehicles_heard"] == 3
    assert 0 < out["live_events_seen"] <= out["live_events_sent"]
    assert math.isfinite(out["event_latency_ms_median"])
    assert out["event_latency_ms_p99"] >= out["event_latency_ms_median"]
    text = capsys.readouterr().out
    assert "bridge / bare" in text
    assert json.loads(text.strip().splitlines()[-1]) == out
