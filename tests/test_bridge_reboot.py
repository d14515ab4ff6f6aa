"""Reboot detection in the bridge: the autopilot's clock (time_boot_ms) going back is a new
boot, counted in `VehicleState.boot_count` and told as a REBOOTED event; the daemon's mission
watch reads it, also for a reboot that kept the same mission."""

from __future__ import annotations

import asyncio

from pymavlink.dialects.v20 import common as mavlink2

import mavlink_bridge as mb
from mavlink_bridge.client import BatteryThresholds, CommandPolicy, MissionPolicy, Vehicle
from mavlink_bridge.state import EventKind
from scheduler.daemon import MissionWatch

MAV = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)


def position(time_boot_ms: int) -> mavlink2.MAVLink_message:
    return MAV.global_position_int_encode(time_boot_ms, 473977420, 85455940, 488000, 0, 0, 0, 0, 0)


def system_time(time_boot_ms: int) -> mavlink2.MAVLink_message:
    return MAV.system_time_encode(1_797_000_000_000_000, time_boot_ms)


async def test_a_clock_that_goes_back_is_a_reboot_and_reordering_is_not() -> None:
    sent: list[bytes] = []
    v = Vehicle(1, 1, MAV, sent.append, CommandPolicy(), MissionPolicy(), BatteryThresholds())
    events = v.events()
    for t in (1000, 2000, 1500, 3000):  # 1500: a packet overtaken by the next (< 1 s back)
        v.handle(position(t))
    assert (v.state.time_boot_ms, v.state.boot_count) == (3000, 0)
    v.handle(system_time(200))  # the new boot's first clock reading
    assert (v.state.time_boot_ms, v.state.boot_count) == (200, 1)
    v.handle(position(1200))
    assert (v.state.time_boot_ms, v.state.boot_count) == (1200, 1)
    event = await asyncio.wait_for(anext(aiter(events)), 1.0)
    assert event.kind is EventKind.REBOOTED


def test_the_mission_watch_sees_a_reboot_that_kept_the_mission() -> None:
    before = mb.VehicleState(1, mission_total=2, mission_state=3, boot_count=0)
    watch = MissionWatch(expected=2, boot_count=0)
    assert watch.off_mission(before) is None
    # PX4 keeps the mission over a reboot: same item count, and here already running again.
    after = before.evolve(boot_count=1)
    reason = watch.off_mission(after)
    assert reason is not None
    assert "rebooted" in reason
