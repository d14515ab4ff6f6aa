"""The daemon checks that a busy vehicle still flies its mission: a vehicle that reboots faster
than the heartbeat timeout (its link never looks lost) comes back with no mission, and its task
must go back to the pool and be completed by someone, not sit `in_progress` until its deadline.
A real broker and real mock vehicles; the reboot is the vehicle's process started afresh.
"""

from __future__ import annotations

import dataclasses

import pytest

from mock_vehicle.px4.vehicle import MockVehicle
from scheduler.daemon import Daemon
from uavsched_testing import TERMINAL, FleetHandle, StatusLog, check_sequence, submit, wait_until

SPEEDUP = 50.0
MISSION_STATE_ACTIVE = 3


async def reboot(fleet: FleetHandle, index: int) -> MockVehicle:
    """Power-cycle vehicle `index`: a fresh autopilot where the old one was, on the ground,
    disarmed, no mission, its clock from zero; the same system id, so the same link."""
    old = fleet.vehicles[index]
    await old.stop()
    setup = dataclasses.replace(old.setup, start_east_m=old.east_m, start_north_m=old.north_m, soc=old.soc)
    new = MockVehicle(setup, fleet.mock.stations)
    await new.start()
    fleet.mock.vehicles[index] = new  # the fixture stops this one at the end
    return new


@pytest.mark.mock_fleet(2, seed=3, speedup=SPEEDUP)
async def test_a_vehicle_rebooted_mid_task_has_its_task_released_and_completed(
    mock_fleet: FleetHandle, uavsched_daemon: Daemon, status_log: StatusLog
) -> None:
    depot = mock_fleet.depot
    far = mock_fleet.task("far", depot.east_m + 1200.0, depot.north_m, deadline_in_s=6000.0, service_s=60.0)
    assert (await submit(uavsched_daemon, far)).state == "accepted"
    await status_log.wait_state("far", "assigned", 20.0)
    holder = status_log.by_task["far"][-1]["vehicle"]
    index = mock_fleet.vehicle_ids.index(holder)
    victim = mock_fleet.vehicles[index]
    await wait_until(
        lambda: victim.airborne and victim.mission_state == MISSION_STATE_ACTIVE, 30.0, what="on its way"
    )
    await reboot(mock_fleet, index)
    heartbeat_timeout_s = uavsched_daemon.config.thresholds.heartbeat_timeout_s
    await status_log.wait_state("far", "accepted", 20.0)
    released = status_log.by_task["far"][-1]
    assert "mission" in released["reason"], released  # seen as a changed mission, not a lost link
    tracked = uavsched_daemon.vehicles[holder].state
    assert tracked is not None
    assert tracked.link_up, f"the reboot took longer than the {heartbeat_timeout_s} s heartbeat timeout"
    assert await status_log.wait_state("far", TERMINAL, 120.0) == "completed"
    check_sequence(status_log.states("far"))
