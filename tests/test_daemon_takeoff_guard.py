"""A vehicle that PX4's failsafe put down during its job's upload is not taken up again.

Seen once in a loaded demo run: a charge job's mission went up slowly, the vehicle's own
battery failsafe landed it meanwhile, and the job then started the mission — up again on a
critical pack, and it crashed. The daemon now refuses to start a mission from the ground
at or below `battery_critical_pct`; here the failsafe's landing is staged by
draining the mock's pack (and arming it, as PX4 is for a moment after touchdown) while
the upload is under way.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

import pytest

import mavlink_bridge as mb
from mock_vehicle.px4 import commands
from mock_vehicle.scenarios import generate
from policies.interface import Charge, FleetSnapshot, MacroAction
from uavsched_testing import DaemonFactory, FleetFactory, wait_until

SPEEDUP = 50.0
CRITICAL_PCT = 15.0  # the default thresholds.battery_critical_pct
M = commands.M


class ChargeAtSt1:
    """Sends every free vehicle to charge at station st1 (a charge job: the supervisor does
    not step in for a vehicle already going to charge, so only the job's own check can)."""

    name = "charge-at-st1"

    def reset(self, seed: int) -> None:
        return None

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        return {v.id: Charge("st1") for v in snapshot.free_vehicles}


async def test_a_vehicle_landed_on_a_critical_pack_mid_upload_is_not_flown_again(
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
    mock_fleet_factory: FleetFactory,
    uavsched_daemon_factory: DaemonFactory,
) -> None:
    starts: list[int] = []
    inner = commands._HANDLERS[M.MAV_CMD_MISSION_START]

    def recording(v: Any, a: commands.CommandArgs, follow: Any) -> int:
        result = int(inner(v, a, follow))
        starts.append(result)
        return result

    monkeypatch.setitem(commands._HANDLERS, M.MAV_CMD_MISSION_START, recording)
    original = mb.Vehicle.upload_mission

    async def upload_then_failsafe(link: mb.Vehicle, *args: Any, **kwargs: Any) -> None:
        await original(link, *args, **kwargs)
        # What the failsafe landing left: on the ground, a critical pack, not yet disarmed.
        mock = fleet.vehicles[0]
        mock.set_soc(0.5 * CRITICAL_PCT / 100.0)
        mock.arm(True, force=True)
        await link.wait_until(lambda s: s.battery_remaining_pct <= CRITICAL_PCT and s.armed, 10.0)

    monkeypatch.setattr(mb.Vehicle, "upload_mission", upload_then_failsafe)
    caplog.set_level(logging.INFO, logger="scheduler")  # the daemon and its parts (jobs, dispatch)
    # One vehicle at the depot station; st1 is 1.5 km away.
    fleet = await mock_fleet_factory(scenario=generate("baseline", 1, 0), seed=0, speedup=SPEEDUP)
    daemon = await uavsched_daemon_factory(fleet, policy=ChargeAtSt1())
    assert daemon.config.thresholds.battery_critical_pct == CRITICAL_PCT
    tracked = daemon.vehicles["uav0"]
    await wait_until(lambda: "not taking off" in caplog.text, 20.0, what="the job refusing to take off")
    # Then the supervisor's ruling: charge where it sits (a station), no flight.
    await wait_until(
        lambda: tracked.job is not None and (tracked.job.kind, tracked.job.station_id) == ("charge", "depot"),
        20.0,
        what="the supervisor's charge at the depot",
    )
    assert starts == [], "the mission was started from the ground on a critical pack"
    assert not fleet.vehicles[0].airborne
