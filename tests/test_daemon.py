"""The daemon end to end: a real broker, mock vehicles on loopback, tasks over MQTT.

Brokers, fleets, daemons and the status watcher come from the testing kit's fixtures
(uavsched_testing, docs/testing.md), the same ones users write their tests with.
"""

from __future__ import annotations

import asyncio
import json
import math
import statistics
from pathlib import Path
from typing import Any

import pytest

from mock_vehicle.scenarios import Scenario, generate
from policies.greedy import GreedyPolicy
from policies.sim import EventSimulator
from scheduler.daemon import Daemon
from scheduler.mqtt_api import TaskSubmit, Topics
from uavsched_testing import (
    TERMINAL,
    DaemonFactory,
    FleetFactory,
    FleetHandle,
    MqttBroker,
    StatusLog,
    check_sequence,
    run_daemon,
    submit,
    wait_until,
)

SPEEDUP = 50.0
SUBMIT = Topics("test").submit


def compressed(scenario: Scenario, release_scale: float) -> Scenario:
    """The scenario with releases squeezed (a shorter test) and deadlines moved with them."""
    tasks = []
    for t in scenario.tasks:
        release = round(t.release_s * release_scale, 1)
        tasks.append(
            t.model_copy(update={"release_s": release, "deadline_s": release + (t.deadline_s - t.release_s)})
        )
    return scenario.model_copy(update={"tasks": tasks})


def payload(task: TaskSubmit) -> bytes:
    return task.model_dump_json(exclude_none=True).encode()


@pytest.mark.slow
async def test_five_vehicles_twenty_tasks_match_the_fast_simulator(
    mock_fleet_factory: FleetFactory, uavsched_daemon_factory: DaemonFactory, status_log: StatusLog
) -> None:
    scenario = compressed(generate("baseline", 5, 7), 0.25)
    assert len(scenario.tasks) == 20
    fleet = await mock_fleet_factory(scenario=scenario, seed=7, speedup=SPEEDUP)
    daemon = await uavsched_daemon_factory(fleet)
    assert status_log.client is not None
    start = daemon.mission_now()
    order = sorted(range(len(scenario.tasks)), key=lambda i: scenario.tasks[i].release_s)
    for i in order:
        t = scenario.tasks[i]
        wait_s = (start + t.release_s - daemon.mission_now()) / SPEEDUP
        if wait_s > 0:
            await asyncio.sleep(wait_s)
        # Published at its release time, not waiting for the answer: the daemon sees them as they come.
        await status_log.client.publish(SUBMIT, payload(fleet.scenario_task(i)), qos=1)
    ids = [t.id for t in scenario.tasks]
    await status_log.wait_terminal(ids, timeout_s=240.0)
    for task_id in ids:
        check_sequence(status_log.states(task_id))
        assert status_log.states(task_id)[0] == "accepted"
    energy_wh = sum(v.energy_wh for v in fleet.vehicles)
    lost = sum(1 for v in fleet.vehicles if v.crashed)
    completed = sum(1 for task_id in ids if status_log.last(task_id) == "completed")
    sim = statistics.fmean(
        EventSimulator(scenario, GreedyPolicy(), seed).run().completion_rate for seed in range(3)
    )
    sim_energy = statistics.fmean(
        EventSimulator(scenario, GreedyPolicy(), seed).run().energy_wh for seed in range(3)
    )
    print(f"daemon: completion {completed / len(ids):.2f}, energy {energy_wh:.0f} Wh; "
          f"fast simulator: completion {sim:.2f}, energy {sim_energy:.0f} Wh")  # fmt: skip
    assert lost == 0
    # Ground truth, from what the vehicles flew (their flight records), not the daemon's word:
    # no vehicle stranded, and every task reported completed served there by its vehicle.
    records = {r.name: r for r in fleet.mock.records().values()}
    assert not fleet.mock.stranded()
    by_id = {t.id: t for t in scenario.tasks}
    for task_id in ids:
        if status_log.last(task_id) != "completed":
            continue
        vehicle = status_log.by_task[task_id][-1]["vehicle"]
        t = by_id[task_id]
        served_s = records[vehicle].time_within_s(t.east_m, t.north_m, 8.0)
        assert served_s >= t.service_s - 2.0, (task_id, vehicle, served_s, t.service_s)
    # Stated tolerance: completion within 10 points, energy within 30 % of the fast simulator.
    assert completed / len(ids) == pytest.approx(sim, abs=0.10)
    assert energy_wh == pytest.approx(sim_energy, rel=0.30)


@pytest.mark.mock_fleet(1, seed=0, speedup=SPEEDUP)
async def test_bad_payloads_are_rejected_with_a_reason_and_the_daemon_keeps_going(
    mock_fleet: FleetHandle, uavsched_daemon: Daemon, status_log: StatusLog
) -> None:
    client, log = status_log.client, status_log
    assert client is not None
    lat, lon = mock_fleet.to_geodetic(500.0, 500.0)
    await client.publish(SUBMIT, b"{not json", qos=1)
    await client.publish(
        SUBMIT, json.dumps({"id": "nolat", "lon": lon, "deadline_in_s": 100}).encode(), qos=1
    )
    await client.publish(
        SUBMIT, json.dumps({"id": "past", "lat": lat, "lon": lon, "deadline": 1.0}).encode(), qos=1
    )
    await client.publish(
        SUBMIT,
        json.dumps({"id": "far", "lat": lat + 1.0, "lon": lon, "deadline_in_s": 600}).encode(),
        qos=1,
    )
    await client.publish(SUBMIT, b'{"id": "big", "pad": "' + b"x" * 20000 + b'"}', qos=1)
    good = mock_fleet.task("good", 500.0, 500.0, deadline_in_s=3000, service_s=10)
    await client.publish(SUBMIT, payload(good), qos=1)

    await log.wait_for(
        lambda: (
            len(log.rejected) >= 2
            and all(log.last(i) for i in ("nolat", "past", "far"))
            and log.last("good") in TERMINAL
        ),
        60.0,
    )
    # Unreadable payloads (no id to answer on) are rejected on tasks/rejected.
    assert "JSON" in log.rejected[0]["reason"]
    assert "16384" in log.rejected[1]["reason"]
    reasons = {i: log.by_task[i][-1] for i in ("nolat", "past", "far")}
    assert all(r["state"] == "rejected" for r in reasons.values())
    assert "lat" in reasons["nolat"]["reason"]
    assert "past" in reasons["past"]["reason"]
    assert "outside" in reasons["far"]["reason"]
    assert log.last("good") == "completed"  # still running after all that
    assert not mock_fleet.vehicles[0].crashed


@pytest.mark.mock_fleet(2, seed=3, speedup=SPEEDUP)
async def test_a_vehicle_whose_link_goes_down_has_its_task_finished_by_another(
    mock_fleet: FleetHandle, uavsched_daemon: Daemon, status_log: StatusLog
) -> None:
    depot = mock_fleet.depot
    far = mock_fleet.task("far", depot.east_m + 1500.0, depot.north_m, deadline_in_s=3000.0, service_s=60.0)
    assert (await submit(uavsched_daemon, far)).state == "accepted"
    await status_log.wait_state("far", "assigned", 10.0)
    first = status_log.by_task["far"][-1]["vehicle"]
    victim = mock_fleet.vehicle(first)
    victim.faults.link_down = [(victim.sim_time_s, victim.sim_time_s + 100000.0)]  # gone for good
    await status_log.wait_state("far", TERMINAL, 120.0)
    states = status_log.states("far")
    check_sequence(states)
    assert states[-1] == "completed"
    finisher = status_log.by_task["far"][-1]["vehicle"]
    assert finisher != first
    assert "accepted" in states[1:]  # released back to the pool when the link went


class StubbornPolicy:
    """Always sends the vehicle to the first open task; never to charge."""

    name = "stubborn"

    def reset(self, seed: int) -> None:
        return None

    def decide(self, snapshot: Any) -> dict[str, Any]:
        from policies.interface import Serve

        open_tasks = [t for t in snapshot.tasks if t.assigned_to is None]
        return {v.id: Serve(open_tasks[0].id) for v in snapshot.free_vehicles if open_tasks}


@pytest.mark.mock_fleet(1, seed=4, speedup=SPEEDUP)
@pytest.mark.uavsched_daemon(policy=StubbornPolicy())
async def test_a_critical_battery_sends_the_vehicle_to_charge_whatever_the_policy_says(
    mock_fleet: FleetHandle, uavsched_daemon: Daemon, status_log: StatusLog
) -> None:
    mock = mock_fleet.vehicles[0]
    mock.params.set("COM_LOW_BAT_ACT", 0)  # the vehicle's own failsafe off: the daemon must act
    depot = mock_fleet.depot
    long = mock_fleet.task(
        "long", depot.east_m + 1200.0, depot.north_m + 300.0, deadline_in_s=5000.0, service_s=600.0
    )
    assert (await submit(uavsched_daemon, long)).state == "accepted"
    await status_log.wait_state("long", "in_progress", 60.0)
    mock.set_soc(0.12)  # below the daemon's 15 % critical threshold
    await status_log.wait_state("long", "accepted", 20.0)  # released by the supervisor
    # It flies to a station and lands there, and charges.
    await wait_until(lambda: not mock.airborne and mock.charging, 60.0, what="landed and charging")
    assert not mock.crashed
    station = next(
        (
            st
            for st in mock_fleet.scenario.stations
            if math.hypot(st.east_m - mock.east_m, st.north_m - mock.north_m) < 6.0
        ),
        None,
    )
    assert station is not None, f"landed at ({mock.east_m:.0f}, {mock.north_m:.0f}), at no station"


class ScriptedPolicy:
    """Gives its actions, one per decision, to the first free vehicle (a Serve once its task
    is open); holds otherwise."""

    name = "scripted"

    def __init__(self, actions: list[Any]) -> None:
        self.actions = list(actions)

    def reset(self, seed: int) -> None:
        return None

    def decide(self, snapshot: Any) -> dict[str, Any]:
        from policies.interface import Hold, Serve

        free = [v.id for v in snapshot.free_vehicles]
        nxt = self.actions[0] if self.actions else None
        if (
            nxt is None
            or not free
            or (isinstance(nxt, Serve) and not any(t.id == nxt.task_id for t in snapshot.tasks))
        ):
            return {vid: Hold() for vid in free}
        return {free[0]: self.actions.pop(0)}


def _farthest_station(fleet: FleetHandle) -> str:
    depot = fleet.depot
    far = max(
        fleet.scenario.stations,
        key=lambda st: math.hypot(st.east_m - depot.east_m, st.north_m - depot.north_m),
    )
    assert far.id != depot.id
    return far.id


@pytest.mark.parametrize("to_home", [False, True], ids=["far-station", "home-station"])
@pytest.mark.mock_fleet(1, seed=4, speedup=SPEEDUP)
async def test_a_failsafe_return_on_the_way_to_charge_does_not_hold_the_vehicle_for_good(
    to_home: bool, mock_fleet: FleetHandle, uavsched_daemon_factory: DaemonFactory, status_log: StatusLog
) -> None:
    """PX4's battery failsafe returns a vehicle home mid-mission (the mission pauses). Its
    charge job ends once it is down: given up where home is not its station (the supervisor
    then sends it to charge where it is), charged on where home is that station."""
    from policies.interface import Charge, Serve

    mock = mock_fleet.vehicles[0]
    home = mock_fleet.depot  # where it armed: PX4's home
    # Home as the station: out to a task first, then sent back to charge there.
    actions = (
        [Serve("out"), Charge(home.id, 0.3)] if to_home else [Charge(_farthest_station(mock_fleet), 0.3)]
    )
    mock.set_soc(0.5)
    daemon = await uavsched_daemon_factory(mock_fleet, policy=ScriptedPolicy(actions))
    tracked = daemon.vehicles[mock_fleet.vehicle_ids[0]]
    if to_home:
        out = mock_fleet.task("out", home.east_m + 900.0, home.north_m, deadline_in_s=3000.0)
        assert (await submit(daemon, out)).state == "accepted"
        await status_log.wait_state("out", "completed", 60.0)
    await wait_until(
        lambda: mock.airborne and tracked.job is not None and tracked.job.kind == "charge",
        30.0,
        what="in the air for the station",
    )
    await asyncio.sleep(0.5)
    mock.set_soc(mock.params["BAT_CRIT_THR"] - 0.002)  # critical, above the emergency level
    await wait_until(lambda: not mock.airborne and not mock.armed, 60.0, what="home and disarmed")
    assert math.hypot(mock.east_m - home.east_m, mock.north_m - home.north_m) < 6.0
    if to_home:
        await wait_until(lambda: tracked.job is None, 60.0, what="the charge job's end")
        assert mock.soc >= 0.285  # the job ends on a report of 29 % (target less a point), rounded
    else:
        await wait_until(
            lambda: tracked.job is None or tracked.job.station_id == home.id,
            20.0,
            what="the far station's job given up",
        )


@pytest.mark.parametrize("mode", ["RTL", "LAND"])
@pytest.mark.mock_fleet(1, seed=4, speedup=SPEEDUP)
async def test_a_return_or_land_from_elsewhere_frees_the_task_once_the_vehicle_is_down(
    mode: str, mock_fleet: FleetHandle, uavsched_daemon_factory: DaemonFactory, status_log: StatusLog
) -> None:
    """Another ground station (or PX4's own failsafe) switches a vehicle on its way to a task
    to RTL or LAND: our mission pauses. Once the vehicle is down and disarmed its serve job
    ends and the task goes back to the pool, not at the task's deadline, as it used to."""
    from mavlink_bridge.px4_modes import Px4Mode
    from policies.interface import Serve

    mock = mock_fleet.vehicles[0]
    home = mock_fleet.depot
    daemon = await uavsched_daemon_factory(mock_fleet, policy=ScriptedPolicy([Serve("far")]))
    tracked = daemon.vehicles[mock_fleet.vehicle_ids[0]]
    far = mock_fleet.task("far", home.east_m + 1800.0, home.north_m, deadline_in_s=6000.0)
    assert (await submit(daemon, far)).state == "accepted"
    await wait_until(
        lambda: mock.airborne and tracked.job is not None and tracked.job.task_id == "far",
        30.0,
        what="in the air for the task",
    )
    await asyncio.sleep(0.5)
    mock.set_mode(Px4Mode[mode])
    await wait_until(lambda: not mock.airborne and not mock.armed, 60.0, what="down and disarmed")
    if mode == "RTL":
        assert math.hypot(mock.east_m - home.east_m, mock.north_m - home.north_m) < 6.0
    # The deadline is 6000 mission s away (120 wall s): the job ends on the landing, not then.
    await wait_until(lambda: tracked.job is None or tracked.job.task_id != "far", 10.0, what="the job's end")

    def back_in_the_pool() -> bool:
        states = status_log.states("far")
        return "assigned" in states and "accepted" in states[states.index("assigned") :]

    await status_log.wait_for(back_in_the_pool, 10.0, what="the task back in the pool")


@pytest.mark.mock_fleet(1, seed=4, speedup=SPEEDUP)
@pytest.mark.uavsched_daemon(policy=StubbornPolicy())
async def test_the_snapshot_shows_a_vehicle_over_its_task_as_serving(
    mock_fleet: FleetHandle, uavsched_daemon: Daemon, status_log: StatusLog
) -> None:
    """As the simulator does: the policies' estimate of when a busy vehicle frees up reads
    SERVING (the rest of the service), where CRUISING would count the whole service again at
    every decision."""
    from policies.interface import VehicleStatus

    depot = mock_fleet.depot
    hover = mock_fleet.task(
        "hover", depot.east_m + 300.0, depot.north_m, deadline_in_s=3000.0, service_s=600.0
    )
    assert (await submit(uavsched_daemon, hover)).state == "accepted"
    vid = mock_fleet.vehicle_ids[0]

    def status() -> VehicleStatus:
        return uavsched_daemon.snapshot(uavsched_daemon.mission_now()).vehicle(vid).status

    await status_log.wait_state("hover", "assigned", 30.0)
    assert status() is VehicleStatus.CRUISING
    await status_log.wait_state("hover", "in_progress", 60.0)
    assert status() is VehicleStatus.SERVING


class HoldOncePolicy:
    """Holds the free vehicle until `hold_s` mission seconds after its first decision, then
    holds without an end; records the mission time of every decision."""

    name = "hold-once"

    def __init__(self, hold_s: float) -> None:
        self.hold_s = hold_s
        self.asked_s: list[float] = []

    def reset(self, seed: int) -> None:
        return None

    def decide(self, snapshot: Any) -> dict[str, Any]:
        from policies.interface import Hold

        self.asked_s.append(snapshot.time_s)
        until = self.asked_s[0] + self.hold_s if len(self.asked_s) == 1 else None
        return {v.id: Hold(until_s=until) for v in snapshot.free_vehicles}


@pytest.mark.mock_fleet(1, seed=4, speedup=SPEEDUP)
async def test_a_hold_until_a_time_is_asked_again_at_that_time(
    mock_fleet: FleetHandle, uavsched_daemon_factory: DaemonFactory
) -> None:
    """A Hold's `until_s` wakes the dispatcher then (the simulator's semantics), not at the
    next watchdog tick, here set far beyond the test."""
    policy = HoldOncePolicy(hold_s=100.0)  # 2 wall seconds at 50×
    daemon = await uavsched_daemon_factory(mock_fleet, policy=policy, watchdog_s=600.0)
    depot = mock_fleet.depot
    # A submission wakes the dispatcher (the policy holds whatever is open).
    task = mock_fleet.task("wake", depot.east_m + 100.0, depot.north_m, deadline_in_s=3000.0)
    assert (await submit(daemon, task)).state == "accepted"
    await wait_until(lambda: len(policy.asked_s) >= 1, 20.0, what="the first decision")
    first = policy.asked_s[0]
    await wait_until(
        lambda: any(t >= first + 100.0 for t in policy.asked_s), 10.0, what="a decision at the hold's end"
    )
    again = min(t for t in policy.asked_s if t >= first + 100.0)
    assert again <= first + 100.0 + 25.0, policy.asked_s  # half a wall second at 50×


@pytest.mark.mock_fleet(1, seed=4, speedup=SPEEDUP)
async def test_a_fresh_vehicle_is_asked_about_without_waiting_for_the_watchdog(
    mock_fleet: FleetHandle, uavsched_daemon_factory: DaemonFactory
) -> None:
    """The first decision comes once the vehicle's position and battery are known, with no
    submission and the watchdog set far beyond the test."""
    policy = HoldOncePolicy(hold_s=1000.0)
    await uavsched_daemon_factory(mock_fleet, policy=policy, watchdog_s=600.0)
    await wait_until(lambda: len(policy.asked_s) >= 1, 15.0, what="the first decision")


def start_daemon_process(config_path: Path) -> Any:
    import subprocess
    import sys

    # Its log goes to a file beside the config: a pipe nobody reads fills up (64 KiB), the daemon
    # blocks on a log write and then cannot exit on SIGTERM.
    with (config_path.parent / "daemon.log").open("ab") as log:
        return subprocess.Popen(
            [sys.executable, "-m", "scheduler.cli", "run", "--config", str(config_path)],
            stdout=subprocess.DEVNULL,
            stderr=log,
        )


async def stop_daemon_process(proc: Any, log_path: Path, timeout_s: float = 20.0) -> None:
    """SIGTERM, then wait; a daemon that does not exit in time is killed and its log tail shown."""
    import signal
    import subprocess

    proc.send_signal(signal.SIGTERM)
    try:
        await asyncio.to_thread(proc.wait, timeout_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGUSR1)  # the daemon dumps every thread's stack into its log
        await asyncio.sleep(1.0)
        proc.kill()
        await asyncio.to_thread(proc.wait, 10)
        tail = log_path.read_text(errors="replace")[-4000:] if log_path.exists() else ""
        pytest.fail(f"the daemon did not exit within {timeout_s:g} s of SIGTERM; its log ends:\n{tail}")


@pytest.mark.slow
@pytest.mark.mock_fleet(2, seed=5, speedup=SPEEDUP)
async def test_kill_9_and_restart_loses_no_task_and_serves_none_twice(
    tmp_path: Path, mock_fleet: FleetHandle, uavsched_daemon_factory: DaemonFactory, status_log: StatusLog
) -> None:
    import signal as _signal

    import yaml

    cfg = uavsched_daemon_factory.config(
        mock_fleet, store_path=tmp_path / "store.db", mqtt={"client_id": "uavsched-restart"}
    )
    cfg_path = tmp_path / "fleet.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg.model_dump(mode="json", exclude_none=True)), encoding="utf-8")
    depot = mock_fleet.depot
    client, log = status_log.client, status_log
    assert client is not None
    proc = start_daemon_process(cfg_path)
    try:
        await wait_until(lambda: len(log.vehicles) == 2, 30.0, what="the daemon up and subscribed")
        ids = [f"k{i}" for i in range(6)]
        for n, task_id in enumerate(ids):
            east = depot.east_m + 400.0 * (1 + n % 3) * (1 if n % 2 else -1)
            task = mock_fleet.task(
                task_id, east, depot.north_m + 200.0 * n, deadline_in_s=6000.0, service_s=240.0
            )
            await client.publish(SUBMIT, payload(task), qos=1)
        await log.wait_for(lambda: all(log.last(i) for i in ids), 30.0)
        await log.wait_for(lambda: any(log.last(i) == "in_progress" for i in ids), 60.0)
        proc.send_signal(_signal.SIGKILL)
        await asyncio.to_thread(proc.wait, 10)  # not on the loop: an embedded broker runs there
        first_answers = {i: log.states(i)[0] for i in ids}  # every id answered before the kill
        proc = start_daemon_process(cfg_path)
        await log.wait_terminal(ids, timeout_s=180.0)
    finally:
        # Off the loop: the daemon sends what it has queued before it exits, and an embedded
        # broker, on this loop, must be there to take it.
        await stop_daemon_process(proc, cfg_path.parent / "daemon.log")
    assert first_answers == dict.fromkeys(ids, "accepted")
    for task_id in ids:
        states = log.states(task_id)
        check_sequence(states)
        assert states[-1] == "completed", log.by_task[task_id]
        # Served once: never released and handed out again across the restart.
        assert states.count("assigned") == 1, states
        assert states.count("completed") == 1, states
    assert not any(v.crashed for v in mock_fleet.vehicles)


@pytest.mark.mock_fleet(1, seed=6, speedup=SPEEDUP)
async def test_the_daemon_reconnects_after_a_broker_restart(
    tmp_path: Path, mqtt_broker: MqttBroker, mock_fleet: FleetHandle, uavsched_daemon_factory: DaemonFactory
) -> None:
    from scheduler.store import TaskState as StoreState
    from scheduler.store import TaskStore

    depot = mock_fleet.depot
    lat, lon = mock_fleet.to_geodetic(depot.east_m + 300.0, depot.north_m)
    # Run here rather than from the factory: the store is checked once the daemon has closed it.
    cfg = uavsched_daemon_factory.config(mock_fleet, store_path=tmp_path / "store.db")
    async with run_daemon(cfg) as daemon:
        first = await submit(daemon, TaskSubmit(id="before", lat=lat, lon=lon, deadline_in_s=4000.0))
        assert first.state == "accepted"
        await mqtt_broker.stop()
        await asyncio.sleep(1.0)
        await mqtt_broker.start()
        await daemon.bus.wait_connected(timeout_s=15.0)
        second = await submit(
            daemon, TaskSubmit(id="after", lat=lat, lon=lon + 0.001, deadline_in_s=4000.0), timeout_s=20.0
        )
        assert second.state == "accepted"
        assert daemon.bus.counters.reconnects >= 1
        await wait_until(
            lambda: all(
                (t := daemon.store.get(i)) is not None and t.state == StoreState.COMPLETED
                for i in ("before", "after")
            ),
            60.0,
            what="both tasks completed in the store",
        )
    with TaskStore.open(tmp_path / "store.db") as store:
        assert {t.id for t in store.tasks()} == {"before", "after"}


@pytest.mark.mqtt_broker(users={"daemon": "right-pw", "op": "op-pw"})
@pytest.mark.mock_fleet(1, seed=0, speedup=SPEEDUP)
async def test_mqtt_credentials_are_required_and_a_wrong_password_is_refused(
    mock_fleet: FleetHandle, uavsched_daemon_factory: DaemonFactory
) -> None:
    from scheduler.bus import BusAuthError

    with pytest.raises(BusAuthError):
        await uavsched_daemon_factory(mock_fleet, mqtt={"username": "daemon", "password": "wrong-pw"})
    daemon = await uavsched_daemon_factory(mock_fleet, mqtt={"username": "daemon", "password": "right-pw"})
    await daemon.bus.wait_connected(timeout_s=5.0)
    assert daemon.bus.connected


async def test_signed_mavlink_works_and_an_unsigned_impostor_is_ignored(
    mock_fleet_factory: FleetFactory, uavsched_daemon_factory: DaemonFactory, status_log: StatusLog
) -> None:
    key = bytes(range(32))
    scenario = generate("baseline", 1, 8)
    # The impostor claims the same system id from the far corner of the area, unsigned.
    far = scenario.model_copy(
        update={"fleet": scenario.fleet.model_copy(update={"vehicles": [
            scenario.fleet.vehicles[0].model_copy(update={"east_m": 50.0, "north_m": 50.0})
        ]})}
    )  # fmt: skip
    real = await mock_fleet_factory(scenario=scenario, speedup=SPEEDUP, signing_key=key)
    impostor = await mock_fleet_factory(scenario=far, speedup=SPEEDUP, gcs_port=real.gcs_port)
    signed = {"id": "uav0", "url": real.mavlink_url, "system_id": 1, "signing_key": key.hex()}
    daemon = await uavsched_daemon_factory(real, vehicles=[signed])
    depot = real.depot
    s1 = real.task("s1", depot.east_m + 200.0, depot.north_m, deadline_in_s=3000.0, service_s=20.0)
    assert (await submit(daemon, s1)).state == "accepted"
    assert await status_log.wait_state("s1", TERMINAL, 60.0) == "completed"
    tracked = daemon.vehicles["uav0"].state
    assert tracked is not None
    east, north = daemon.config.to_local(tracked.lat_deg, tracked.lon_deg)
    mock = real.vehicles[0]
    # The real one (telemetry lags a few sim-seconds at 50x), not the impostor 2.8 km away.
    assert math.hypot(east - mock.east_m, north - mock.north_m) < 300.0
    link = next(iter(daemon._links.values()))
    assert link.stats.rejected_signature > 0
    assert not impostor.vehicles[0].armed  # never commanded
    assert mock.energy_wh > 0.0
