"""`uavsched demo` end to end: an embedded broker, mock vehicles on MAVLink, the daemon, tasks over MQTT."""

from __future__ import annotations

import asyncio
import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from rich.console import Console
from typer.testing import CliRunner

from mock_vehicle.scenarios import generate
from policies import registry
from policies.sim import EventSimulator
from scheduler.cli import app
from scheduler.daemon import NEAR_M
from scheduler.demo import DemoOptions, run_demo
from scheduler.demo.clock import EpisodeClock
from scheduler.demo.live_view import DemoInfo
from scheduler.demo.recorder import Recorder
from scheduler.demo.results import demo_metrics, summary_table
from scheduler.demo.runner import DemoResult
from scheduler.mqtt_api import Topics

SCENARIO, N, SEED, SPEEDUP = "multi_constraint", 3, 2, 100.0
# Stated tolerance: the demo's completion rate within 20 points of the fast simulator's for
# the same scenario, seed and policy. Why so wide: with 15 tasks one task is 6.7 points, and the
# two worlds are one physics but not one realisation: the mock vehicles draw their own gusts
# (per vehicle, per physics step) where the simulator draws one per leg, PX4's battery failsafes
# (RTL, land) take over in the mock and not in the simulator, and the daemon hears the world in
# reports (at 100× battery and position every 2.2 mission seconds: docs/mock-vehicle.md; 20–100
# when these figures were measured, with wall-clock telemetry rates). Measured with greedy on
# multi_constraint N=3, seeds 0–4 at 200×: differences of −1 to +2 tasks (−6.7 to +13.3 points);
# with the shipped policy, seed 2: 1.000 twice at 100× against the simulator's 0.933, but 0.733
# once at 200× on a machine saturated by two training runs — hence 100× here. The demo also
# varies from run to run (its decisions follow wall-clock timing).
# Three tasks' margin still fails a broken chain (no dispatch: 0 %; the simulator: 80–93 %).
TOLERANCE = 0.20
SERVICE_SLACK_S = 0.5  # mission s: a hold starts and ends on a physics step (up to 0.2 s at 100×)
DemoRun = tuple[DemoResult, Path, str, list[str]]  # the result, --out, what it printed, threads left
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
TERMINAL = {"completed", "failed", "expired", "cancelled", "rejected"}
VALID_NEXT = {
    None: {"accepted", "rejected"},
    "accepted": {"assigned", "expired", "cancelled"},
    "assigned": {"in_progress", "accepted", "failed", "expired", "cancelled"},
    "in_progress": {"completed", "failed", "accepted", "expired", "cancelled"},
}


def _not_json(constant: str) -> None:
    raise ValueError(f"{constant} is not JSON")


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory: pytest.TempPathFactory) -> DemoRun:
    """One demo for the whole module (the expensive part), with what it printed and the threads
    that were left when it returned."""
    out = tmp_path_factory.mktemp("demo-out")
    printed = io.StringIO()
    before = set(threading.enumerate())
    options = DemoOptions(scenario=SCENARIO, n=N, seed=SEED, speedup=SPEEDUP, out_dir=out, live=False)
    result = asyncio.run(run_demo(options, console=Console(file=printed, width=120)))
    left = [t.name for t in threading.enumerate() if t not in before]
    return result, out, printed.getvalue(), left


def test_the_outputs_exist_and_are_valid(demo_run: DemoRun) -> None:
    result, out, _, _ = demo_run
    assert set(result.files) == {"metrics.json", "events.jsonl", "map.png", "timeline.png"}
    for name in ("map.png", "timeline.png"):
        data = (out / name).read_bytes()
        assert data.startswith(PNG_SIGNATURE), name
        assert len(data) > 20_000, (name, len(data))  # a real picture, not an empty canvas
    metrics = json.loads((out / "metrics.json").read_text(), parse_constant=_not_json)
    for key in ("scenario", "n", "seed", "speedup", "policy", "fast_sim_completion_rate", "loop_lag_s"):
        assert key in metrics, key
    assert (metrics["scenario"], metrics["n"], metrics["seed"]) == (SCENARIO, N, SEED)
    assert metrics["speedup"] == SPEEDUP
    assert metrics["policy"] == registry.DEFAULT_POLICY
    numbers = ("completion_rate", "failure_rate", "tasks_completed", "tasks_failed", "tasks_expired",
               "energy_wh", "makespan_s", "vehicles_lost", "vehicles_stranded")  # fmt: skip
    for key in numbers:
        assert isinstance(metrics[key], int | float), key
    assert metrics["tasks_total"] == len(generate(SCENARIO, N, SEED).tasks)
    assert metrics["energy_wh"] > 10.0
    assert metrics["interrupted"] is False
    # The shipped policy flies its legs with its micro level, in the demo as in the simulator.
    kinds = {"eco", "cruise", "fast", "hover", "divert"}
    assert set(metrics["micro_decisions"]) == set(metrics["fast_simulator_micro_decisions"]) == kinds
    assert set(metrics["speed_commands"]) == {"eco", "cruise", "fast"}
    assert sum(metrics["micro_decisions"].values()) > 0
    assert sum(metrics["fast_simulator_micro_decisions"].values()) > 0
    speed_choices = sum(metrics["micro_decisions"][k] for k in ("eco", "cruise", "fast"))
    assert 0 < sum(metrics["speed_commands"].values()) <= speed_choices
    assert metrics["micro_pauses"] <= metrics["micro_decisions"]["hover"]
    lines = (out / "events.jsonl").read_text().splitlines()
    events = [json.loads(line, parse_constant=_not_json) for line in lines]
    assert len(events) > 50
    for e in events:
        assert set(e) == {"mission_s", "kind", "vehicle", "task", "station", "details"}
        assert isinstance(e["mission_s"], int | float)
    assert events[0]["kind"] == "demo_started"
    assert events[-1]["kind"] == "demo_finished"
    assert [e["mission_s"] for e in events] == sorted(e["mission_s"] for e in events)


def test_every_task_reached_a_terminal_state_through_valid_steps(
    demo_run: DemoRun,
) -> None:
    result, out, _, _ = demo_run
    assert result.finished_by == "all tasks terminal"
    assert result.metrics is not None
    assert result.metrics.tasks_open == 0
    by_task: dict[str, list[str]] = {}
    for line in (out / "events.jsonl").read_text().splitlines():
        e = json.loads(line)
        if e["kind"] == "task_status":
            by_task.setdefault(e["task"], []).append(e["details"]["state"])
    assert set(by_task) == {t.id for t in generate(SCENARIO, N, SEED).tasks}
    for task_id, states in by_task.items():
        previous: str | None = None
        for state in states:
            assert state in VALID_NEXT.get(previous, set()), (task_id, states)
            previous = state
        assert states[-1] in TERMINAL, (task_id, states)


def test_completion_rate_matches_the_fast_simulator(demo_run: DemoRun) -> None:
    result, out, _, _ = demo_run
    assert result.metrics is not None
    sim = EventSimulator(generate(SCENARIO, N, SEED), registry.load(registry.DEFAULT_POLICY), SEED).run()
    print(f"demo completion {result.metrics.completion_rate:.3f}, fast simulator {sim.completion_rate:.3f}")
    assert json.loads((out / "metrics.json").read_text())["fast_sim_completion_rate"] == pytest.approx(
        sim.completion_rate
    )
    assert result.metrics.completion_rate == pytest.approx(sim.completion_rate, abs=TOLERANCE)
    assert result.metrics.vehicles_lost == 0


def test_no_vehicle_was_left_stranded_by_what_the_vehicles_flew(demo_run: DemoRun) -> None:
    result, out, _, _ = demo_run
    records = result.flight_records
    assert set(records) == {v.id for v in generate(SCENARIO, N, SEED).fleet.vehicles}
    stranded = {name: r.landings[-1:] for name, r in records.items() if r.stranded}
    assert stranded == {}, stranded  # name → its last touchdown: where, with what charge
    assert not any(r.crashed for r in records.values())
    metrics = json.loads((out / "metrics.json").read_text())
    assert (metrics["vehicles_stranded"], metrics["vehicles_lost"]) == (0, 0)


def test_every_task_reported_completed_was_served_for_its_time_by_its_vehicle(demo_run: DemoRun) -> None:
    """The daemon's word against the vehicles' own record: the vehicle it names stayed within
    the daemon's `NEAR_M` of the task, in the air for a hover service, for the service time."""
    result, out, _, _ = demo_run
    tasks = {t.id: t for t in generate(SCENARIO, N, SEED).tasks}
    completed: dict[str, str] = {}
    for line in (out / "events.jsonl").read_text().splitlines():
        e = json.loads(line)
        if e["kind"] == "task_status" and e["details"]["state"] == "completed":
            completed[e["task"]] = e["vehicle"]
    assert completed  # the episode served something
    short: dict[str, tuple[str, float, float]] = {}
    for task_id, vehicle in completed.items():
        task = tasks[task_id]
        record = result.flight_records[vehicle]
        stay_s = record.time_within_s(
            task.east_m, task.north_m, NEAR_M, airborne=task.service_mode == "hover"
        )
        # The mission's hold is recorded at both of its edges: a stay is not cut by the sampling.
        if stay_s < task.service_s - SERVICE_SLACK_S:
            short[task_id] = (vehicle, round(stay_s, 1), task.service_s)
    assert short == {}, short  # task → (vehicle, mission seconds within NEAR_M, service time)


def test_stranded_vehicles_count_as_lost_in_the_metrics_and_the_table() -> None:
    scenario = generate(SCENARIO, N, SEED)
    recorder = Recorder(scenario, Topics("t"), EpisodeClock())
    metrics = demo_metrics(
        recorder, energy_wh=1.0, vehicles_crashed=1, vehicles_stranded=2, end_time_s=0.0, wall_s=0.0
    )
    assert (metrics.vehicles_lost, metrics.vehicles_stranded) == (3, 2)
    assert metrics.as_dict()["vehicles_stranded"] == 2  # metrics.json carries it
    sim = EventSimulator(scenario, registry.load("greedy"), SEED).run()
    info = DemoInfo(SCENARIO, N, SEED, "greedy", SPEEDUP, "embedded", scenario.horizon_s)
    printed = io.StringIO()
    Console(file=printed, width=120).print(summary_table(info, metrics, sim))
    rows = {
        line.split("│")[1].strip(): line for line in printed.getvalue().splitlines() if line.count("│") > 2
    }
    assert rows["vehicles lost"].split("│")[2].strip() == "3"
    assert rows["of them stranded"].split("│")[2].strip() == "2"


def test_it_printed_log_lines_and_left_no_thread(demo_run: DemoRun) -> None:
    _, _, printed, left = demo_run
    assert left == []
    assert "completed" in printed
    assert "charging on" in printed  # multi_constraint makes them charge
    assert "fast simulator" in printed  # the summary table


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--scenario", "nope"], "unknown scenario 'nope'"),
        (["--n", "0"], "--n must be in"),
        (["--policy", "no-such-policy"], "unknown policy 'no-such-policy'"),
        (["--mqtt", "mqtt://127.0.0.1:1"], "--mqtt mqtt://127.0.0.1:1"),
    ],
)
def test_bad_input_exits_2_with_one_line(args: list[str], expected: str, tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["demo", *args, "--out", str(tmp_path / "out")])
    assert result.exit_code == 2, (result.output, result.exception)
    assert expected in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr


def test_sigterm_stops_it_cleanly_and_keeps_what_it_saw(tmp_path: Path) -> None:
    out = tmp_path / "out"
    env: dict[str, Any] = {**os.environ, "PYTHONUNBUFFERED": "1"}
    args = ["demo", "--n", "2", "--seed", "1", "--speedup", "50", "--out", str(out)]
    code = "from scheduler.cli import app; app()"
    command = [sys.executable, "-c", code, *args]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True)
    try:
        assert proc.stdout is not None
        deadline = time.monotonic() + 40.0
        seen = ""
        while "accepted" not in seen:  # the episode is running: tasks go through the daemon
            assert time.monotonic() < deadline, seen
            line = proc.stdout.readline()
            assert line, (seen, proc.stderr.read() if proc.stderr else "")
            seen += line
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=30.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["interrupted"] is True
    assert metrics["finished_by"] == "interrupted"
    assert (out / "map.png").read_bytes().startswith(PNG_SIGNATURE)
