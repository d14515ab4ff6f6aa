"""An integration test as a uavsched user writes one: three mock PX4 vehicles, an MQTT broker,
the daemon with the greedy policy, three tasks submitted over MQTT, all of them completed.

Needs only `pip install uavsched pytest pytest-asyncio`: the fixtures come from uavsched's
pytest plugin. Run it with `pytest examples/test_fleet_example.py`.
"""

import pytest

from scheduler.daemon import Daemon
from uavsched_testing import FleetHandle, StatusLog, check_sequence, submit


@pytest.mark.asyncio
@pytest.mark.mock_fleet(n=3, scenario="baseline", seed=0, speedup=20.0)
@pytest.mark.uavsched_daemon(policy="greedy")
async def test_three_tasks_over_mqtt_are_all_completed(
    mock_fleet: FleetHandle, uavsched_daemon: Daemon, status_log: StatusLog
) -> None:
    depot = mock_fleet.depot  # where the baseline scenario starts every vehicle
    tasks = [
        mock_fleet.task(f"survey-{i}", depot.east_m + east, depot.north_m + north, deadline_in_s=1800.0)
        for i, (east, north) in enumerate([(300.0, 0.0), (0.0, 400.0), (-250.0, -250.0)])
    ]

    for task in tasks:
        answer = await submit(uavsched_daemon, task)  # over MQTT, as `uavsched submit` does
        assert answer.state == "accepted"

    final = await status_log.wait_terminal([t.id for t in tasks], timeout_s=60.0)
    assert final == {t.id: "completed" for t in tasks}
    for task in tasks:
        check_sequence(status_log.states(task.id))  # accepted → assigned → in_progress → completed
    assert not any(v.crashed for v in mock_fleet.vehicles)
