"""A daemon that believes only what it has seen, against a real broker and mock vehicles.

Each test gives a mock vehicle one of the faults a hostile or broken vehicle shows
(mock_vehicle/px4/faults.py) and checks what the daemon does about it: a mission claimed
complete is no completion, a crawling vehicle loses its task, a silent battery makes a
vehicle undispatchable (and, in the air, sends it home), and a vehicle is sent to charge
before PX4's own battery failsafe would turn it home or land it in the field.
"""

from __future__ import annotations

import asyncio
import math
from typing import Any

import pytest

from uavsched_testing import DaemonFactory, FleetHandle, StatusLog, submit, wait_until

SPEEDUP = 50.0


class ServeWhatIsOpen:
    """Sends the first free vehicle to the first open, unassigned task; holds otherwise."""

    name = "serve-open"

    def reset(self, seed: int) -> None:
        return None

    def decide(self, snapshot: Any) -> dict[str, Any]:
        from policies.interface import Hold, Serve

        free = [v.id for v in snapshot.free_vehicles]
        open_tasks = [t.id for t in snapshot.tasks if t.assigned_to is None]
        if free and open_tasks:
            return {free[0]: Serve(open_tasks[0])}
        return {vid: Hold() for vid in free}


@pytest.mark.mock_fleet(1, seed=4, speedup=SPEEDUP)
async def test_a_mission_claimed_complete_unseen_completes_nothing(
    mock_fleet: FleetHandle, uavsched_daemon_factory: DaemonFactory, status_log: StatusLog
) -> None:
    """The vehicle's MISSION_CURRENT says complete as soon as it holds a mission: the task 1.8 km
    away with 400 s of service is never completed (it goes back to the pool each time), and
    the vehicle, at it again and again, is put out of service."""
    mock = mock_fleet.vehicles[0]
    mock.faults.claims_mission_complete = True
    daemon = await uavsched_daemon_factory(mock_fleet, policy=ServeWhatIsOpen())
    tracked = daemon.vehicles[mock_fleet.vehicle_ids[0]]
    home = mock_fleet.depot
    far = mock_fleet.task("far", home.east_m + 1800.0, home.north_m, deadline_in_s=20000.0, service_s=400.0)
    assert (await submit(daemon, far)).state == "accepted"
    await wait_until(lambda: not tracked.in_service, 60.0, what="the lying vehicle out of service")
    await status_log.wait_for(lambda: status_log.last("far") == "accepted", 10.0, what="back in the pool")
    states = status_log.states("far")
    assert "completed" not in states, states
    assert "in_progress" not in states, states
    assert states.count("assigned") >= 3, states  # released after each claim, handed out again


@pytest.mark.mock_fleet(1, seed=4, speedup=SPEEDUP)
async def test_a_crawling_vehicle_loses_its_task(
    mock_fleet: FleetHandle, uavsched_daemon_factory: DaemonFactory, status_log: StatusLog
) -> None:
    """A vehicle that acknowledges everything and flies at 1 m/s has its task taken back once it
    is well past its expected leg time, long before the deadline (20 000 s away)."""
    mock = mock_fleet.vehicles[0]
    mock.faults.crawl_m_s = 1.0
    daemon = await uavsched_daemon_factory(mock_fleet, policy=ServeWhatIsOpen())
    home = mock_fleet.depot
    far = mock_fleet.task("far", home.east_m + 1000.0, home.north_m, deadline_in_s=20000.0)
    assert (await submit(daemon, far)).state == "accepted"

    def released() -> bool:
        states = status_log.states("far")
        return "assigned" in states and "accepted" in states[states.index("assigned") :]

    start = daemon.mission_now()
    await status_log.wait_for(released, 40.0, what="the task taken back from the crawler")
    assert daemon.mission_now() - start < 1000.0  # by its leg time (≈ 90 s × 2 + 60), not the deadline
    assert any("no progress" in (m.get("reason") or "") for m in status_log.by_task["far"])


@pytest.mark.mock_fleet(1, seed=4, speedup=SPEEDUP)
async def test_a_silent_battery_makes_a_vehicle_undispatchable(
    mock_fleet: FleetHandle, uavsched_daemon_factory: DaemonFactory, status_log: StatusLog
) -> None:
    """SYS_STATUS and BATTERY_STATUS stop (position still streams), the real charge is 20 %: the
    daemon gives the vehicle no task while its last battery reading is older than the bound,
    and does once the battery speaks again."""
    mock = mock_fleet.vehicles[0]
    daemon = await uavsched_daemon_factory(mock_fleet, policy=ServeWhatIsOpen())
    tracked = daemon.vehicles[mock_fleet.vehicle_ids[0]]
    await wait_until(lambda: daemon.stale_reason(tracked) is None, 10.0, what="fresh readings")
    mock.faults.battery_silent = [(mock.sim_time_s, math.inf)]
    mock.set_soc(0.2)
    bound_s = daemon.config.thresholds.battery_max_age_s
    await wait_until(lambda: daemon.stale_reason(tracked) is not None, 10.0, what="the battery reading stale")
    assert "battery" in (daemon.stale_reason(tracked) or "")
    home = mock_fleet.depot
    near = mock_fleet.task("near", home.east_m + 300.0, home.north_m, deadline_in_s=20000.0, service_s=600.0)
    assert (await submit(daemon, near)).state == "accepted"
    await asyncio.sleep(3 * bound_s / SPEEDUP + 1.0)  # several bounds of mission time, and a watchdog
    assert status_log.states("near") == ["accepted"]
    mock.faults.battery_silent = []
    await status_log.wait_state("near", "assigned", 20.0)


@pytest.mark.mock_fleet(1, seed=4, speedup=SPEEDUP)
async def test_a_vehicle_in_the_air_whose_battery_goes_silent_is_sent_to_charge(
    mock_fleet: FleetHandle, uavsched_daemon_factory: DaemonFactory, status_log: StatusLog
) -> None:
    mock = mock_fleet.vehicles[0]
    daemon = await uavsched_daemon_factory(mock_fleet, policy=ServeWhatIsOpen())
    tracked = daemon.vehicles[mock_fleet.vehicle_ids[0]]
    home = mock_fleet.depot
    far = mock_fleet.task(
        "far", home.east_m + 1700.0, home.north_m - 1700.0, deadline_in_s=20000.0, service_s=300.0
    )
    assert (await submit(daemon, far)).state == "accepted"
    await wait_until(
        lambda: mock.airborne and tracked.job is not None and tracked.job.task_id == "far",
        30.0,
        what="in the air for the task",
    )
    mock.faults.battery_silent = [(mock.sim_time_s, math.inf)]
    await wait_until(
        lambda: tracked.job is not None and tracked.job.kind == "charge", 20.0, what="sent to charge"
    )
    await status_log.wait_for(
        lambda: status_log.last("far") == "accepted", 10.0, what="the task back in the pool"
    )
    reasons = [m.get("reason") or "" for m in status_log.by_task["far"]]
    assert any("battery reading silent" in r for r in reasons), reasons


@pytest.mark.mock_fleet(1, seed=4, speedup=SPEEDUP)
async def test_a_vehicle_is_sent_home_before_px4s_failsafe_would_return_it(
    mock_fleet: FleetHandle, uavsched_daemon_factory: DaemonFactory, status_log: StatusLog
) -> None:
    """2 km out, at 18 % (above the daemon's 15 % critical level), the way back to a pad would
    leave it within a couple of points of PX4's 7 % return threshold: the supervisor sends it
    to charge now, and it lands on a pad, not where PX4's failsafe would have put it."""
    mock = mock_fleet.vehicles[0]
    daemon = await uavsched_daemon_factory(mock_fleet, policy=ServeWhatIsOpen())
    tracked = daemon.vehicles[mock_fleet.vehicle_ids[0]]
    home = mock_fleet.depot
    far = mock_fleet.task(
        "far", home.east_m + 1900.0, home.north_m - 1900.0, deadline_in_s=20000.0, service_s=300.0
    )
    assert (await submit(daemon, far)).state == "accepted"
    await wait_until(
        lambda: mock.airborne and math.hypot(mock.east_m - home.east_m, mock.north_m - home.north_m) > 2000.0,
        60.0,
        what="2 km out",
    )
    assert tracked.job is not None
    assert tracked.job.task_id == "far"
    mock.set_soc(0.18)
    await wait_until(
        lambda: tracked.job is not None and tracked.job.kind == "charge", 10.0, what="sent to charge"
    )
    await status_log.wait_for(
        lambda: any("would reach" in (m.get("reason") or "") for m in status_log.by_task["far"]),
        10.0,
        what="the task released, saying why",
    )
    await wait_until(lambda: not mock.airborne and not mock.armed, 60.0, what="down")
    record = mock_fleet.mock.records()[mock.sysid]
    assert record.landings, record
    assert record.landings[-1].station_id is not None, record.landings  # on a pad
    assert mock.battery_level < 2  # PX4's failsafe never fired: landed above its critical level


@pytest.mark.mock_fleet(1, seed=4, speedup=SPEEDUP)
async def test_the_vehicles_own_failsafe_thresholds_set_the_planning_reserve(
    mock_fleet: FleetHandle, uavsched_daemon_factory: DaemonFactory
) -> None:
    """A vehicle that returns at 12 % (BAT_CRIT_THR 0.12) is read as such at attach, and the
    policy is shown its charge less 5 points, so the policies' 8 % reserve on arrival stays a
    point above where PX4 would turn it home."""
    mock = mock_fleet.vehicles[0]
    mock.params.set("BAT_CRIT_THR", 0.12)
    daemon = await uavsched_daemon_factory(mock_fleet, policy=ServeWhatIsOpen())
    tracked = daemon.vehicles[mock_fleet.vehicle_ids[0]]
    await wait_until(lambda: tracked.failsafe is not None, 10.0, what="the failsafe read")
    assert tracked.failsafe is not None
    assert tracked.failsafe.source == "vehicle"
    assert tracked.failsafe.critical_pct == pytest.approx(12.0, abs=0.01)
    await wait_until(lambda: not math.isnan(daemon.soc_estimate(tracked)), 10.0, what="a battery reading")
    shown = daemon.planning_soc(tracked)
    assert shown == pytest.approx(daemon.soc_estimate(tracked) - 0.05, abs=0.003)


@pytest.mark.mock_fleet(1, seed=4, speedup=SPEEDUP)
async def test_a_second_vehicle_with_the_same_system_id_is_put_out_of_service(
    mock_fleet: FleetHandle, uavsched_daemon_factory: DaemonFactory, status_log: StatusLog
) -> None:
    """Another airframe starts talking with system id 1 on the daemon's link: the bridge refuses
    to command either; the daemon takes the vehicle out of the schedule, releases its task, and
    says why on MQTT — it does not bounce the task between the two."""
    from mock_vehicle.px4.vehicle import MockVehicle, VehicleSetup

    first = mock_fleet.vehicles[0]
    daemon = await uavsched_daemon_factory(mock_fleet, policy=ServeWhatIsOpen())
    tracked = daemon.vehicles[mock_fleet.vehicle_ids[0]]
    home = mock_fleet.depot
    far = mock_fleet.task("far", home.east_m + 1500.0, home.north_m, deadline_in_s=20000.0, service_s=300.0)
    assert (await submit(daemon, far)).state == "accepted"
    await status_log.wait_state("far", "assigned", 20.0)
    twin = MockVehicle(
        VehicleSetup(
            system_id=first.sysid,
            name="twin",
            spec=first.setup.spec,
            origin=first.setup.origin,
            start_east_m=home.east_m + 300.0,
            start_north_m=home.north_m,
            speedup=SPEEDUP,
            gcs=(mock_fleet.host, mock_fleet.gcs_port),
        )
    )
    async with twin:
        await wait_until(lambda: not tracked.in_service, 20.0, what="out of service")
        assert "conflict" in (tracked.reason or "")
        await status_log.wait_for(lambda: status_log.last("far") == "accepted", 10.0, what="released")
        assert not twin.armed  # nothing was sent to the newcomer
    states = status_log.states("far")
    assert states.count("assigned") == 1, states  # released once, never bounced
    assert status_log.vehicles[tracked.id]["in_service"] is False


class ChargeAtFarthest:
    """Sends the free vehicle to charge at the station farthest from the depot, once."""

    name = "charge-far"

    def __init__(self, station_id: str) -> None:
        self.station_id = station_id
        self.sent = False

    def reset(self, seed: int) -> None:
        return None

    def decide(self, snapshot: Any) -> dict[str, Any]:
        from policies.interface import Charge, Hold

        free = [v.id for v in snapshot.free_vehicles]
        if free and not self.sent:
            self.sent = True
            return {free[0]: Charge(self.station_id, 0.3)}
        return {vid: Hold() for vid in free}


@pytest.mark.mock_fleet(1, seed=4, speedup=SPEEDUP)
async def test_a_pack_going_critical_on_the_way_down_to_a_pad_lands_there(
    mock_fleet: FleetHandle, uavsched_daemon_factory: DaemonFactory
) -> None:
    """Over the pad the daemon lands the vehicle in PX4's Land mode: the pack crossing
    BAT_CRIT_THR on the way down does not send it back up for its launch point (as it does
    from a mission's landing item), so it lands on the pad and is not stranded on the way home."""
    from mavlink_bridge.px4_modes import Px4Mode

    mock = mock_fleet.vehicles[0]
    home = mock_fleet.depot
    far = max(
        mock_fleet.scenario.stations,
        key=lambda s: math.hypot(s.east_m - home.east_m, s.north_m - home.north_m),
    )
    assert far.id != home.id
    daemon = await uavsched_daemon_factory(mock_fleet, policy=ChargeAtFarthest(far.id))
    tracked = daemon.vehicles[mock_fleet.vehicle_ids[0]]
    await wait_until(
        lambda: mock.airborne and mock.mode is Px4Mode.LAND, 60.0, what="landing at the far pad in Land mode"
    )
    assert tracked.job is not None
    assert tracked.job.station_id == far.id
    mock.set_soc(mock.params["BAT_CRIT_THR"] - 0.002)
    await wait_until(lambda: not mock.airborne and not mock.armed, 30.0, what="down")
    landing = mock_fleet.mock.records()[mock.sysid].landings[-1]
    assert landing.station_id == far.id, landing
    assert math.hypot(mock.east_m - far.east_m, mock.north_m - far.north_m) < 6.0
    assert not mock_fleet.mock.stranded()
