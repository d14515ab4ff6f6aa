"""A step of the system clock (NTP, an operator) while the daemon runs moves no deadline.

The daemon reads the wall clock once, at start, and runs its mission clock on
`time.monotonic()` from then on (scheduler/daemon.py). Here `time.time` is stepped by an hour,
forward and back, in the middle of a run against a mock vehicle (the testing kit's fixtures):
the mission clock goes on as the monotonic clock does, tasks are served and none expires
early, and a task nobody can take expires at its deadline, neither an hour early nor late.
Read against the wall clock, a +1 h step would have been 72 000 mission seconds at 20x (every
deadline past), a -1 h step as many back (nothing expires during the test).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable

import pytest

from scheduler.daemon import Daemon
from scheduler.mqtt_api import TaskSubmit
from uavsched_testing import FleetHandle, StatusLog, check_sequence, submit

SPEEDUP = 20.0
HOUR_S = 3600.0

pytestmark = [
    pytest.mark.mock_fleet(n=1, scenario="baseline", seed=0, speedup=SPEEDUP),
    pytest.mark.uavsched_daemon(policy="greedy"),
]


class SteppedClock:
    """`time.time` as the system clock would read after a step of `step_s`."""

    def __init__(self, real: Callable[[], float]) -> None:
        self.real = real
        self.step_s = 0.0

    def __call__(self) -> float:
        return self.real() + self.step_s


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> SteppedClock:
    stepped = SteppedClock(time.time)
    monkeypatch.setattr(time, "time", stepped)
    return stepped


async def mission_rate(daemon: Daemon, step: Callable[[], None]) -> float:
    """Mission seconds per monotonic second across `step` (the time scale if the clock is steady)."""
    m0, t0 = daemon.mission_now(), time.monotonic()
    step()
    await asyncio.sleep(0.2)
    return (daemon.mission_now() - m0) / (time.monotonic() - t0)


def deadline_of(daemon: Daemon, task_id: str) -> float:
    task = daemon.store.get(task_id)
    assert task is not None
    return task.deadline_s


@pytest.mark.parametrize("step_s", [HOUR_S, -HOUR_S], ids=["forward", "back"])
async def test_a_clock_step_expires_nothing_and_the_tasks_are_served(
    step_s: float,
    clock: SteppedClock,
    mock_fleet: FleetHandle,
    uavsched_daemon: Daemon,
    status_log: StatusLog,
) -> None:
    depot = mock_fleet.depot
    before = mock_fleet.task("before", depot.east_m + 300.0, depot.north_m, deadline_in_s=900.0)
    assert (await submit(uavsched_daemon, before)).state == "accepted"
    await status_log.wait_state("before", "assigned", 10.0)
    deadline_before = deadline_of(uavsched_daemon, "before")

    def step() -> None:
        clock.step_s = step_s

    rate = await mission_rate(uavsched_daemon, step)
    assert rate == pytest.approx(SPEEDUP, rel=0.01)  # not +-72 000 mission s in 0.2 s

    after = mock_fleet.task("after", depot.east_m, depot.north_m + 300.0, deadline_in_s=900.0)
    answer = await submit(uavsched_daemon, after)
    assert answer.state == "accepted"
    accepted_at_s = answer.mission_s
    assert accepted_at_s is not None
    assert deadline_of(uavsched_daemon, "after") == pytest.approx(accepted_at_s + 900.0, abs=30.0)
    # A client on the same (stepped) system clock: its absolute deadline means the same.
    absolute = TaskSubmit(
        id="absolute",
        lat=after.lat,
        lon=after.lon,
        deadline=time.time() + 900.0 / SPEEDUP,
    )
    answer = await submit(uavsched_daemon, absolute)
    assert answer.state == "accepted"
    assert answer.mission_s is not None
    assert deadline_of(uavsched_daemon, "absolute") == pytest.approx(answer.mission_s + 900.0, abs=30.0)

    ids = ["before", "after", "absolute"]
    final = await status_log.wait_terminal(ids, timeout_s=90.0)
    assert final == dict.fromkeys(ids, "completed")
    for task_id in ids:
        check_sequence(status_log.states(task_id))
        # Every status's mission time within the run's own span: none an hour off.
        for msg in status_log.by_task[task_id]:
            assert 0.0 <= msg["mission_s"] <= uavsched_daemon.mission_now()
    assert deadline_of(uavsched_daemon, "before") == deadline_before  # stored in mission time


@pytest.mark.parametrize("step_s", [HOUR_S, -HOUR_S], ids=["forward", "back"])
async def test_a_task_nobody_can_take_expires_at_its_deadline_across_a_clock_step(
    step_s: float,
    clock: SteppedClock,
    mock_fleet: FleetHandle,
    uavsched_daemon: Daemon,
    status_log: StatusLog,
) -> None:
    depot = mock_fleet.depot
    # 1.5 km away with 190 s of service before a 200 s deadline: no vehicle can end it in time.
    task = mock_fleet.task("late", depot.east_m + 1500.0, depot.north_m, deadline_in_s=200.0, service_s=190.0)
    answer = await submit(uavsched_daemon, task)
    assert answer.state == "accepted"
    started = time.monotonic()
    deadline_s = deadline_of(uavsched_daemon, "late")
    clock.step_s = step_s

    await status_log.wait_state("late", "expired", timeout_s=30.0)
    waited_s = time.monotonic() - started
    expired = status_log.by_task["late"][-1]
    assert expired["state"] == "expired"
    # At its deadline on the mission clock: not before it, and within a few wall seconds after.
    assert deadline_s <= expired["mission_s"] <= deadline_s + 3.0 * SPEEDUP
    expected_wait_s = (deadline_s - answer.mission_s) / SPEEDUP if answer.mission_s is not None else 10.0
    assert expected_wait_s - 0.5 <= waited_s <= expected_wait_s + 5.0
    assert status_log.states("late") == ["accepted", "expired"]
