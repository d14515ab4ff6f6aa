"""The daemon-in-the-loop engine: `uavsched evaluate --engine daemon`, its metrics, its pairing, its
ports, and the parity profile's report. Two short episodes at a time (temporal N = 2, 8 tasks, 200×):
about 20 s in all."""

from __future__ import annotations

import asyncio
import dataclasses
import errno
import json
import socket
import tempfile
from pathlib import Path
from typing import cast

import pytest
from typer.testing import CliRunner

from experiments.daemon_parity import DaemonJob
from experiments.episode_cache import EpisodeCache
from experiments.profiles import daemon_profile
from experiments.runner import run_profile
from experiments.sweep import AnyJob, is_done
from mock_vehicle.scenarios import generate
from policies.greedy import GreedyPolicy
from policies.interface import Charge, FleetSnapshot, Hold, Serve, TaskView
from policies.sim import EventSimulator
from policies.sim.paired import play
from scheduler.bus import MqttBus
from scheduler.cli import app
from scheduler.config import DaemonConfig
from scheduler.daemon_engine import (
    DaemonEngineError,
    DecideMeter,
    closing_counts,
    daemon_episode,
    invalid_actions,
)
from scheduler.demo import runner
from scheduler.demo.clock import EpisodeClock
from scheduler.demo.feeder import TaskFeeder
from scheduler.demo.recorder import Recorder
from scheduler.embedded_broker import EmbeddedBroker
from scheduler.mqtt_api import TaskSubmit, Topics

SCENARIO, N, SEED, SPEEDUP = "temporal", 2, 1000, 200.0


def test_evaluate_pairs_two_policies_flown_by_the_daemon() -> None:
    """Two daemon episodes side by side in a pool of two (two brokers, two fleets, two daemons),
    paired as the event engine's are; each episode's metrics are those of a real flight."""
    args = ["evaluate", "--engine", "daemon", "--policy", "greedy", "--against", "greedy-fast"]
    args += ["--scenario", SCENARIO, "--n", str(N), "--seeds", str(SEED), "--speedup", f"{SPEEDUP:g}"]
    result = CliRunner().invoke(app, [*args, "--jobs", "2", "--json"])
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout.strip().splitlines()[-1])
    assert (payload["engine"], payload["speedup"]) == ("daemon", SPEEDUP)
    scenario = generate(SCENARIO, N, SEED)
    (episode,) = payload["per_seed"]
    for side in ("a", "b"):
        m = episode[side]
        event = play("greedy", SCENARIO, N, SEED)
        assert m["tasks_total"] == len(scenario.tasks)
        assert m["tasks_completed"] + m["tasks_failed"] + m["tasks_expired"] == m["tasks_total"]
        assert m["tasks_completed"] >= 1
        assert m["completion_rate"] == m["tasks_completed"] / m["tasks_total"]
        # The mock's batteries against the simulator's on the same seed: the same physics.
        assert 0.5 * event.energy_wh < m["energy_wh"] < 1.5 * event.energy_wh
        assert m["distance_m"] > 1000.0
        assert m["decision_epochs"] >= 1
        assert m["decisions"] >= m["tasks_completed"]
        assert m["decide_cpu_s"] > 0.0
        assert 0.0 < m["makespan_s"] <= m["end_time_s"] <= scenario.horizon_s + 60.0
        assert 0.0 < m["wall_s"] < 60.0
        assert m["vehicles_lost"] == 0
    assert episode["completion_diff"] == episode["a"]["completion_rate"] - episode["b"]["completion_rate"]
    assert payload["completion_diff"]["mean"] == episode["completion_diff"]


def test_the_parity_profile_writes_its_table_and_resumes(tmp_path: Path) -> None:
    profile = daemon_profile("greedy", ((SCENARIO, N),), (SEED,), SPEEDUP, cli=("python", "-m", "x"))
    report = run_profile(profile, tmp_path, workers=1)
    assert (report.played, report.failed) == (2, [])
    daemon_job = DaemonJob("greedy", SCENARIO, N, SEED, SPEEDUP)
    payload = EpisodeCache(tmp_path / "episodes").find(daemon_job)
    assert payload is not None
    assert payload["engine"] == "daemon"
    assert payload["daemon"]["finished_by"] in ("all tasks terminal", "horizon")
    assert is_done(cast(AnyJob, daemon_job), tmp_path)
    text = (tmp_path / "README.md").read_text()
    assert "`python -m x --out " in text
    assert f"| {SCENARIO} N={N} | 1 of 1 |" in text
    assert "Vehicles stranded by the daemon: 0" in text
    assert f"| {SCENARIO} N={N} | {SEED} |" in text  # the episode's own row
    again = run_profile(profile, tmp_path, workers=1)
    assert (again.played, again.skipped) == (0, 2)


def test_a_udp_port_taken_before_the_daemon_binds_it_is_replaced(monkeypatch: pytest.MonkeyPatch) -> None:
    """The port picked for the daemon is free when picked; if someone binds it before the daemon
    does, the daemon's bind fails and another port is tried (nothing was sent to the first)."""
    scenario = generate(SCENARIO, N, SEED)
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    taken_port = taken.getsockname()[1]
    picks = iter([taken_port])
    real_pick = runner._free_udp_port
    monkeypatch.setattr(runner, "_free_udp_port", lambda: next(picks, None) or real_pick())

    async def main() -> int:
        async with EmbeddedBroker() as broker:
            with tempfile.TemporaryDirectory() as workdir:

                def config_for(port: int) -> DaemonConfig:
                    return runner._daemon_config(
                        scenario,
                        "demo-test",
                        port,
                        broker.host,
                        broker.port,
                        "greedy",
                        SPEEDUP,
                        Path(workdir),
                    )

                daemon, port = await runner._open_daemon(config_for, GreedyPolicy())
                try:
                    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
                        with pytest.raises(OSError, match="in use") as held:
                            probe.bind(("127.0.0.1", port))
                        assert held.value.errno == errno.EADDRINUSE  # the daemon holds it
                finally:
                    await daemon.__aexit__(None, None, None)
                return port

    try:
        assert asyncio.run(main()) != taken_port
    finally:
        taken.close()


def test_open_tasks_at_the_end_close_as_the_simulator_closes_them() -> None:
    scenario = generate(SCENARIO, N, SEED)
    recorder = Recorder(scenario, Topics("t"), EpisodeClock())
    states = [
        "completed",
        "failed",
        "expired",
        "assigned",
        "in_progress",
        "accepted",
        "submitted",
        "rejected",
    ]
    for record, state in zip(recorder.tasks.values(), states, strict=True):
        record.state = state
    # Held by a vehicle: failed; held by nobody: expired; rejected: neither.
    assert closing_counts(recorder) == {"failed": 3, "expired": 3}


def _snapshot() -> FleetSnapshot:
    sim = EventSimulator(generate("baseline", 2, 0), GreedyPolicy(), 0)
    for v in sim.vehicles:
        sim._next_step(v, 0.0)
    snap = sim.snapshot(0.0)
    tasks = (TaskView("a", 0, 0, 0, 900, 10, 1), TaskView("b", 0, 0, 0, 900, 10, 1, assigned_to="uav1"))
    return dataclasses.replace(snap, tasks=tasks)


def test_invalid_actions_are_those_the_simulator_refuses() -> None:
    snap = _snapshot()
    assert [v.id for v in snap.free_vehicles] == ["uav0", "uav1"]
    assert invalid_actions(snap, {"uav0": Serve("a"), "uav1": Serve("b")}) == 0
    assert invalid_actions(snap, {"uav0": Serve("b")}) == 1  # held by another vehicle
    assert invalid_actions(snap, {"uav0": Serve("a"), "uav1": Serve("a")}) == 1  # given twice
    assert invalid_actions(snap, {"uav0": Serve("nope"), "uav1": Charge("nowhere")}) == 2
    assert invalid_actions(snap, {"uav0": Charge("depot", target_soc=1.5), "uav1": Hold()}) == 1
    assert invalid_actions(snap, {"ghost": Serve("nope")}) == 0  # not a free vehicle: not read


def test_the_meter_counts_decisions_and_leaves_the_policy_what_it_is() -> None:
    policy = GreedyPolicy()
    meter = DecideMeter(policy)
    snap = _snapshot()
    policy.decide(snap)
    policy.decide(snap)
    assert isinstance(policy, GreedyPolicy)
    assert (meter.epochs, meter.invalid) == (2, 0)
    assert meter.cpu_s >= 0.0


def test_a_clairvoyant_policy_is_refused_before_anything_starts() -> None:
    with pytest.raises(DaemonEngineError, match="in advance"):
        asyncio.run(daemon_episode(generate(SCENARIO, N, SEED), "oracle", SEED, speedup=SPEEDUP))


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--engine", "daemon", "--speedup", "1000"], "--speedup must be in"),
        (["--speedup", "50"], "--speedup applies to --engine daemon only"),
    ],
)
def test_evaluate_refuses_a_bad_speedup(extra: list[str], message: str) -> None:
    args = ["evaluate", "--policy", "greedy", "--scenario", SCENARIO, "--n", str(N), "--seeds", "1", *extra]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2
    assert message in result.output


class _FrozenClock(EpisodeClock):
    """A clock a nanosecond short of the next release, that never moves on by itself (as a
    virtual clock that cannot advance by less than its resolution)."""

    def __init__(self, releases: list[float]) -> None:
        super().__init__()
        self.releases = releases
        self.feeder: TaskFeeder | None = None

    def now(self) -> float:
        sent = self.feeder.sent if self.feeder is not None else 0
        return self.releases[min(sent, len(self.releases) - 1)] - 1e-9


class _Bus:
    def __init__(self) -> None:
        self.sent: list[str] = []

    async def publish(self, topic: str, payload: TaskSubmit, qos: int = 0) -> None:
        self.sent.append(payload.id)


def test_the_feeder_sends_a_task_its_clock_is_a_hair_short_of() -> None:
    scenario = generate(SCENARIO, N, SEED)
    releases = sorted(t.release_s for t in scenario.tasks)
    clock = _FrozenClock(releases)
    bus = _Bus()
    feeder = TaskFeeder(cast(MqttBus, bus), Topics("t"), scenario, clock, 1.0)
    clock.feeder = feeder
    asyncio.run(asyncio.wait_for(feeder.run(), timeout=5.0))
    assert len(bus.sent) == len(scenario.tasks)
