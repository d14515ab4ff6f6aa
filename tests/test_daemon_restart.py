"""kill -9 of the daemon process with a task in each live state, restarted at once or after the
vehicles finished their missions: a real mosquitto, real mock vehicles, `uavsched run` as a child.

At the kill, vehicle 1 is over task `near` (in_progress), vehicle 2 is on its way to task `far`
(assigned), and task `wait` is accepted with nobody free to take it. Every task must end
completed, each flown once, with every status change one the store allows: the old recovery
tried `assigned → completed`, swallowed the refusal, and left `far` assigned until its deadline
failed it, while its vehicle was handed new work.
"""

from __future__ import annotations

import asyncio
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from scheduler.mqtt_api import TaskSubmit, Topics
from scheduler.store import TaskState, TaskStore
from uavsched_testing import DaemonFactory, FleetHandle, StatusLog, check_sequence, wait_until

SPEEDUP = 50.0
SUBMIT = Topics("test").submit
MISSION_STATE_COMPLETE = 5


def payload(task: TaskSubmit) -> bytes:
    return task.model_dump_json(exclude_none=True).encode()


def start_daemon(config_path: Path, log_path: Path) -> subprocess.Popen[bytes]:
    with log_path.open("ab") as log:
        return subprocess.Popen(
            [sys.executable, "-m", "scheduler.cli", "run", "--config", str(config_path)],
            stdout=subprocess.DEVNULL,
            stderr=log,
        )


async def stop(proc: subprocess.Popen[bytes], sig: int) -> None:
    proc.send_signal(sig)
    # Off the loop: the daemon's last publishes go to the broker meanwhile.
    await asyncio.to_thread(proc.wait, 20)


@pytest.mark.slow
@pytest.mark.parametrize("restart", ["at once", "after the missions ended"])
@pytest.mark.mock_fleet(2, seed=5, speedup=SPEEDUP)
async def test_kill_9_in_every_task_state_then_restart(
    restart: str,
    tmp_path: Path,
    mock_fleet: FleetHandle,
    uavsched_daemon_factory: DaemonFactory,
    status_log: StatusLog,
) -> None:
    store_path = tmp_path / "store.db"
    cfg = uavsched_daemon_factory.config(
        mock_fleet, store_path=store_path, mqtt={"client_id": "uavsched-restart"}, log_level="WARNING"
    )
    cfg_path = tmp_path / "fleet.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg.model_dump(mode="json", exclude_none=True)), encoding="utf-8")
    daemon_log = tmp_path / "daemon.log"
    depot = mock_fleet.depot
    client, log = status_log.client, status_log
    assert client is not None
    near = mock_fleet.task("near", depot.east_m + 150.0, depot.north_m, deadline_in_s=6000.0, service_s=150.0)
    far = mock_fleet.task(
        "far", depot.east_m - 1800.0, depot.north_m + 600.0, deadline_in_s=6000.0, service_s=30.0
    )
    wait = mock_fleet.task("wait", depot.east_m, depot.north_m + 400.0, deadline_in_s=6000.0)
    proc = start_daemon(cfg_path, daemon_log)
    try:
        await wait_until(lambda: len(log.vehicles) == 2, 60.0, what="the daemon up, both vehicles seen")
        await client.publish(SUBMIT, payload(near), qos=1)
        await client.publish(SUBMIT, payload(far), qos=1)
        await log.wait_state("near", "in_progress", 60.0)
        await client.publish(SUBMIT, payload(wait), qos=1)
        await log.wait_state("wait", "accepted", 20.0)
        assert log.last("far") == "assigned", log.by_task["far"]  # still on its way
        assert log.last("near") == "in_progress"
        proc.send_signal(signal.SIGKILL)
        await asyncio.to_thread(proc.wait, 10)
        with TaskStore.open(store_path) as store:  # what the restarted daemon finds
            found = {t.id: t.state for t in store.open_tasks()}
        assert found == {
            "near": TaskState.IN_PROGRESS,
            "far": TaskState.ASSIGNED,
            "wait": TaskState.ACCEPTED,
        }
        if restart != "at once":
            await wait_until(
                lambda: all(v.mission_state == MISSION_STATE_COMPLETE for v in mock_fleet.vehicles),
                60.0,
                what="both vehicles' missions complete while the daemon is down",
            )
        proc = start_daemon(cfg_path, daemon_log)
        final = await log.wait_terminal(["near", "far", "wait"], timeout_s=120.0)
    finally:
        await stop(proc, signal.SIGTERM)
    errors = daemon_log.read_text(encoding="utf-8", errors="replace")
    assert "refused change of state" not in errors, errors[-3000:]
    assert "Traceback" not in errors, errors[-3000:]
    assert final == {"near": "completed", "far": "completed", "wait": "completed"}, log.summary()
    for task_id in ("near", "far", "wait"):
        states = log.states(task_id)
        check_sequence(states)
        assert states.count("assigned") == 1, (task_id, states)  # flown once, never handed on
    # The vehicle that flew `far` was not handed `wait` while `far` was still its task.
    with TaskStore.open(store_path) as store:
        history: list[Any] = store.history("far")
    assert [e.state for e in history] == [
        TaskState.ACCEPTED,
        TaskState.ASSIGNED,
        TaskState.IN_PROGRESS,
        TaskState.COMPLETED,
    ]
    assert not any(v.crashed for v in mock_fleet.vehicles)
