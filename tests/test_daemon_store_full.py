"""A full disk under the daemon's store, emulated portably with a size cap on the SQLite file
(`TaskStore.limit_size`: SQLite's max_page_count, the same SQLITE_FULL a full disk gives):
new work is refused with the reason, the daemon stays up and keeps flying what it holds, and
everything is written once space returns. A real broker and a mock vehicle.
"""

from __future__ import annotations

import pytest

from scheduler.daemon import Daemon
from scheduler.mqtt_api import TaskStatusMsg
from scheduler.store import TaskState
from uavsched_testing import FleetHandle, StatusLog, check_sequence, submit, wait_until

SPEEDUP = 50.0
MISSION_STATE_COMPLETE = 5


async def fill_until_refused(daemon: Daemon, fleet: FleetHandle, limit: int = 400) -> TaskStatusMsg:
    """Submit tasks until the store refuses one; that refusal."""
    depot = fleet.depot
    for k in range(limit):
        task = fleet.task(f"fill{k}", depot.east_m + 200.0, depot.north_m + 100.0, deadline_in_s=90000.0)
        answer = await submit(daemon, task)
        if answer.state == "rejected":
            return answer
    raise AssertionError(f"{limit} tasks stored under a size cap")


@pytest.mark.mock_fleet(1, seed=2, speedup=SPEEDUP)
async def test_a_full_store_refuses_new_work_keeps_flying_and_recovers(
    mock_fleet: FleetHandle, uavsched_daemon: Daemon, status_log: StatusLog
) -> None:
    daemon, mock = uavsched_daemon, mock_fleet.vehicles[0]
    depot = mock_fleet.depot
    held = mock_fleet.task("held", depot.east_m + 900.0, depot.north_m, deadline_in_s=6000.0, service_s=120.0)
    assert (await submit(daemon, held)).state == "accepted"
    await status_log.wait_state("held", "assigned", 20.0)

    daemon.store.limit_size(0)  # the disk is full from now on
    refusal = await fill_until_refused(daemon, mock_fleet)
    assert refusal.reason is not None
    assert "cannot take new work" in refusal.reason
    assert "full" in refusal.reason  # SQLite's own words: database or disk is full
    # What it holds it still serves: a resubmission is answered from the store...
    again = await submit(daemon, held)
    assert again.state in ("assigned", "in_progress", "completed"), again
    # ...and the vehicle flies the task to the end.
    await wait_until(lambda: mock.mission_state == MISSION_STATE_COMPLETE, 60.0, what="held flown")
    assert daemon.bus.connected
    assert not daemon.stopped.is_set()  # still running

    daemon.store.limit_size(None)  # space is back
    await status_log.wait_state("held", "completed", 30.0)
    changes = [m["state"] for m in status_log.by_task["held"] if "duplicate" not in (m.get("reason") or "")]
    check_sequence(changes)  # the answers to resubmissions aside
    stored = daemon.store.get("held")
    assert stored is not None
    assert stored.state is TaskState.COMPLETED
    late = mock_fleet.task("late", depot.east_m + 300.0, depot.north_m, deadline_in_s=6000.0)
    assert (await submit(daemon, late)).state == "accepted"
    assert daemon.store.get("late") is not None
    assert not mock.crashed
