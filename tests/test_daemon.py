"""The daemon end to end: a real mosquitto, mock vehicles on loopback, tasks over MQTT."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import socket
import statistics
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import aiomqtt
import pytest
from mqtt_broker import MosquittoBroker

from mock_vehicle.geo import GeoOrigin
from mock_vehicle.px4.fleet import MockFleet
from mock_vehicle.scenarios import Scenario, generate
from policies.greedy import GreedyPolicy
from policies.sim import EventSimulator
from scheduler.config import DaemonConfig
from scheduler.daemon import Daemon

SPEEDUP = 50.0
TERMINAL = {"completed", "failed", "expired", "cancelled"}
VALID_NEXT = {
    None: {"accepted"},
    "accepted": {"assigned", "expired", "cancelled"},
    "assigned": {"in_progress", "accepted", "failed", "expired", "cancelled"},
    "in_progress": {"completed", "failed", "accepted", "expired", "cancelled"},
}


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def daemon_config(
    scenario: Scenario, port: int, broker: MosquittoBroker, store: Path, **over: Any
) -> DaemonConfig:
    geo = GeoOrigin(scenario.origin.lat_deg, scenario.origin.lon_deg, scenario.origin.alt_m)
    stations = []
    for st in scenario.stations:
        lat, lon, _ = geo.to_geodetic(st.east_m, st.north_m)
        stations.append(
            {
                "id": st.id,
                "lat_deg": lat,
                "lon_deg": lon,
                "pads": st.pads,
                "charge_power_w": st.charge_power_w,
            }
        )
    data: dict[str, Any] = {
        "fleet_id": "test",
        "origin": scenario.origin.model_dump(),
        "area": scenario.area.model_dump(),
        "vehicles": [
            {
                "id": v.id,
                "url": f"udpin://127.0.0.1:{port}",
                "system_id": i + 1,
                "state_of_health": v.state_of_health,
            }
            for i, v in enumerate(scenario.fleet.vehicles)
        ],
        "stations": stations,
        "mqtt": {"url": f"mqtt://127.0.0.1:{broker.port}", "client_id": f"uavsched-test-{port}"},
        "policy": "greedy",
        "store_path": str(store),
        "time_scale": SPEEDUP,
        "vehicle_spec": scenario.fleet.spec.model_dump(),
        "watchdog_s": 0.5,
        **over,
    }
    return DaemonConfig.model_validate(data)


@dataclass
class StatusLog:
    by_task: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    rejected: list[dict[str, Any]] = field(default_factory=list)
    vehicles: dict[str, dict[str, Any]] = field(default_factory=dict)

    def states(self, task_id: str) -> list[str]:
        return [m["state"] for m in self.by_task.get(task_id, [])]

    def last(self, task_id: str) -> str | None:
        s = self.states(task_id)
        return s[-1] if s else None


@contextlib.asynccontextmanager
async def watcher(
    broker: MosquittoBroker, fleet: str = "test"
) -> AsyncIterator[tuple[aiomqtt.Client, StatusLog]]:
    log = StatusLog()
    async with aiomqtt.Client("127.0.0.1", broker.port, identifier=f"watcher-{broker.port}") as client:
        await client.subscribe(f"uavsched/{fleet}/tasks/+/status", qos=1)
        await client.subscribe(f"uavsched/{fleet}/tasks/rejected", qos=1)
        await client.subscribe(f"uavsched/{fleet}/vehicles/+/state", qos=1)

        async def read() -> None:
            async for msg in client.messages:
                body = json.loads(bytes(msg.payload))
                if str(msg.topic).endswith("/rejected"):
                    log.rejected.append(body)
                elif "/vehicles/" in str(msg.topic):
                    log.vehicles[body["id"]] = body
                else:
                    log.by_task.setdefault(body["id"], []).append(body)

        task = asyncio.create_task(read())
        try:
            yield client, log
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task


def task_payload(scenario: Scenario, index: int, deadline_in_s: float) -> bytes:
    t = scenario.tasks[index]
    geo = GeoOrigin(scenario.origin.lat_deg, scenario.origin.lon_deg, scenario.origin.alt_m)
    lat, lon, _ = geo.to_geodetic(t.east_m, t.north_m)
    body = {
        "id": t.id,
        "lat": lat,
        "lon": lon,
        "alt": 30.0,
        "deadline_in_s": deadline_in_s,
        "service_s": t.service_s,
    }
    return json.dumps(body).encode()


async def wait_all_terminal(log: StatusLog, ids: list[str], timeout_s: float) -> None:
    async def poll() -> None:
        while not all(log.last(i) in TERMINAL for i in ids):
            await asyncio.sleep(0.2)

    await asyncio.wait_for(poll(), timeout_s)


def check_sequence(states: list[str]) -> None:
    prev: str | None = None
    for s in states:
        if prev in TERMINAL:
            raise AssertionError(f"status after a terminal one: {states}")
        allowed = VALID_NEXT.get(prev, set())
        assert s in allowed or s == prev, f"{prev} -> {s} in {states}"
        prev = s


def compressed(scenario: Scenario, release_scale: float) -> Scenario:
    """The scenario with releases squeezed (a shorter test) and deadlines moved with them."""
    tasks = []
    for t in scenario.tasks:
        release = round(t.release_s * release_scale, 1)
        tasks.append(
            t.model_copy(update={"release_s": release, "deadline_s": release + (t.deadline_s - t.release_s)})
        )
    return scenario.model_copy(update={"tasks": tasks})


@pytest.mark.slow
async def test_five_vehicles_twenty_tasks_match_the_fast_simulator(tmp_path: Path) -> None:
    scenario = compressed(generate("baseline", 5, 7), 0.25)
    assert len(scenario.tasks) == 20
    port = free_udp_port()
    with MosquittoBroker() as broker:
        cfg = daemon_config(scenario, port, broker, tmp_path / "store.db")
        async with (
            MockFleet(scenario, ("127.0.0.1", port), speedup=SPEEDUP, seed=7) as fleet,
            Daemon(cfg) as daemon,
            watcher(broker) as (client, log),
        ):
            start = daemon.mission_now()
            order = sorted(range(len(scenario.tasks)), key=lambda i: scenario.tasks[i].release_s)
            for i in order:
                t = scenario.tasks[i]
                wait_s = (start + t.release_s - daemon.mission_now()) / SPEEDUP
                if wait_s > 0:
                    await asyncio.sleep(wait_s)
                payload = task_payload(scenario, i, t.deadline_s - t.release_s)
                await client.publish("uavsched/test/tasks/submit", payload, qos=1)
            ids = [t.id for t in scenario.tasks]
            await wait_all_terminal(log, ids, timeout_s=240.0)
            for task_id in ids:
                check_sequence(log.states(task_id))
                assert log.states(task_id)[0] == "accepted"
            energy_wh = sum(v.energy_wh for v in fleet.vehicles)
            lost = sum(1 for v in fleet.vehicles if v.crashed)
    completed = sum(1 for task_id in ids if log.last(task_id) == "completed")
    sim = statistics.fmean(
        EventSimulator(scenario, GreedyPolicy(), seed).run().completion_rate for seed in range(3)
    )
    sim_energy = statistics.fmean(
        EventSimulator(scenario, GreedyPolicy(), seed).run().energy_wh for seed in range(3)
    )
    print(f"daemon: completion {completed / len(ids):.2f}, energy {energy_wh:.0f} Wh; "
          f"fast simulator: completion {sim:.2f}, energy {sim_energy:.0f} Wh")  # fmt: skip
    assert lost == 0
    # Stated tolerance: completion within 10 points, energy within 30 % of the fast simulator.
    assert completed / len(ids) == pytest.approx(sim, abs=0.10)
    assert energy_wh == pytest.approx(sim_energy, rel=0.30)


async def test_bad_payloads_are_rejected_with_a_reason_and_the_daemon_keeps_going(tmp_path: Path) -> None:
    scenario = generate("baseline", 1, 0)
    port = free_udp_port()
    with MosquittoBroker() as broker:
        cfg = daemon_config(scenario, port, broker, tmp_path / "store.db")
        async with (
            MockFleet(scenario, ("127.0.0.1", port), speedup=SPEEDUP) as fleet,
            Daemon(cfg),
            watcher(broker) as (client, log),
        ):
            topic = "uavsched/test/tasks/submit"
            geo = GeoOrigin(scenario.origin.lat_deg, scenario.origin.lon_deg, scenario.origin.alt_m)
            lat, lon, _ = geo.to_geodetic(500.0, 500.0)
            await client.publish(topic, b"{not json", qos=1)
            await client.publish(
                topic, json.dumps({"id": "nolat", "lon": lon, "deadline_in_s": 100}).encode(), qos=1
            )
            await client.publish(
                topic, json.dumps({"id": "past", "lat": lat, "lon": lon, "deadline": 1.0}).encode(), qos=1
            )
            await client.publish(
                topic,
                json.dumps({"id": "far", "lat": lat + 1.0, "lon": lon, "deadline_in_s": 600}).encode(),
                qos=1,
            )
            await client.publish(topic, b'{"id": "big", "pad": "' + b"x" * 20000 + b'"}', qos=1)
            await client.publish(
                topic,
                json.dumps(
                    {"id": "good", "lat": lat, "lon": lon, "deadline_in_s": 3000, "service_s": 10}
                ).encode(),
                qos=1,
            )

            async def settle() -> None:
                while not (
                    len(log.rejected) >= 2
                    and all(log.last(i) for i in ("nolat", "past", "far"))
                    and log.last("good") in TERMINAL
                ):
                    await asyncio.sleep(0.1)

            await asyncio.wait_for(settle(), 60.0)
            # Unreadable payloads (no id to answer on) are rejected on tasks/rejected.
            assert "JSON" in log.rejected[0]["reason"]
            assert "16384" in log.rejected[1]["reason"]
            reasons = {i: log.by_task[i][-1] for i in ("nolat", "past", "far")}
            assert all(r["state"] == "rejected" for r in reasons.values())
            assert "lat" in reasons["nolat"]["reason"]
            assert "past" in reasons["past"]["reason"]
            assert "outside" in reasons["far"]["reason"]
            assert log.last("good") == "completed"  # still running after all that
            assert not fleet.vehicles[0].crashed


def one_task(
    scenario: Scenario, task_id: str, east: float, north: float, deadline_in_s: float, service_s: float
) -> bytes:
    geo = GeoOrigin(scenario.origin.lat_deg, scenario.origin.lon_deg, scenario.origin.alt_m)
    lat, lon, _ = geo.to_geodetic(east, north)
    body = {"id": task_id, "lat": lat, "lon": lon, "deadline_in_s": deadline_in_s, "service_s": service_s}
    return json.dumps(body).encode()


async def wait_for(predicate: Any, timeout_s: float, every_s: float = 0.1) -> None:
    async def poll() -> None:
        while not predicate():
            await asyncio.sleep(every_s)

    await asyncio.wait_for(poll(), timeout_s)


async def test_a_vehicle_whose_link_goes_down_has_its_task_finished_by_another(tmp_path: Path) -> None:
    scenario = generate("baseline", 2, 3)
    port = free_udp_port()
    with MosquittoBroker() as broker:
        cfg = daemon_config(scenario, port, broker, tmp_path / "store.db")
        async with (
            MockFleet(scenario, ("127.0.0.1", port), speedup=SPEEDUP) as fleet,
            Daemon(cfg) as daemon,
            watcher(broker) as (client, log),
        ):
            await wait_for(lambda: all(tv.vehicle is not None for tv in daemon.vehicles.values()), 10.0)
            depot = scenario.stations[0]
            await client.publish(
                "uavsched/test/tasks/submit",
                one_task(scenario, "far", depot.east_m + 1500.0, depot.north_m, 3000.0, 60.0),
                qos=1,
            )
            await wait_for(lambda: log.last("far") == "assigned", 10.0)
            first = log.by_task["far"][-1]["vehicle"]
            victim = next(v for v in fleet.vehicles if v.setup.name == first)
            victim.faults.link_down = [(victim.sim_time_s, victim.sim_time_s + 100000.0)]  # gone for good
            await wait_for(lambda: log.last("far") in TERMINAL, 120.0)
            states = log.states("far")
            check_sequence(states)
            assert states[-1] == "completed"
            finisher = log.by_task["far"][-1]["vehicle"]
            assert finisher != first
            assert "accepted" in states[1:]  # released back to the pool when the link went


async def test_a_critical_battery_sends_the_vehicle_to_charge_whatever_the_policy_says(
    tmp_path: Path,
) -> None:
    scenario = generate("baseline", 1, 4)
    port = free_udp_port()

    class StubbornPolicy:
        """Always sends the vehicle to the first open task; never to charge."""

        name = "stubborn"

        def reset(self, seed: int) -> None:
            return None

        def decide(self, snapshot: Any) -> dict[str, Any]:
            from policies.interface import Serve

            open_tasks = [t for t in snapshot.tasks if t.assigned_to is None]
            return {v.id: Serve(open_tasks[0].id) for v in snapshot.free_vehicles if open_tasks}

    with MosquittoBroker() as broker:
        cfg = daemon_config(scenario, port, broker, tmp_path / "store.db")
        async with (
            MockFleet(scenario, ("127.0.0.1", port), speedup=SPEEDUP) as fleet,
            Daemon(cfg, policy=StubbornPolicy()) as daemon,
            watcher(broker) as (client, log),
        ):
            mock = fleet.vehicles[0]
            mock.params.set("COM_LOW_BAT_ACT", 0)  # the vehicle's own failsafe off: the daemon must act
            depot = scenario.stations[0]
            await wait_for(lambda: daemon.vehicles["uav0"].vehicle is not None, 10.0)
            await client.publish(
                "uavsched/test/tasks/submit",
                one_task(scenario, "long", depot.east_m + 1200.0, depot.north_m + 300.0, 5000.0, 600.0),
                qos=1,
            )
            await wait_for(lambda: log.last("long") == "in_progress", 60.0)
            mock.set_soc(0.12)  # below the daemon's 15 % critical threshold
            await wait_for(lambda: log.last("long") == "accepted", 20.0)  # released by the supervisor
            # It flies to a station and lands there, and charges.
            await wait_for(lambda: not mock.airborne and mock.charging, 60.0)
            assert not mock.crashed
            station = next(
                st
                for st in scenario.stations
                if math.hypot(st.east_m - mock.east_m, st.north_m - mock.north_m) < 6.0
            )
            assert station is not None


def write_config(cfg_data: dict[str, Any], path: Path) -> Path:
    import yaml

    path.write_text(yaml.safe_dump(cfg_data), encoding="utf-8")
    return path


def config_data(
    scenario: Scenario, port: int, broker: MosquittoBroker, store: Path, **over: Any
) -> dict[str, Any]:
    return daemon_config(scenario, port, broker, store, **over).model_dump(mode="json", exclude_none=True)


def start_daemon_process(config_path: Path) -> Any:
    import subprocess
    import sys

    return subprocess.Popen(
        [sys.executable, "-m", "scheduler.cli", "run", "--config", str(config_path)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )


@pytest.mark.slow
async def test_kill_9_and_restart_loses_no_task_and_serves_none_twice(tmp_path: Path) -> None:
    import signal as _signal

    scenario = generate("baseline", 2, 5)
    port = free_udp_port()
    with MosquittoBroker() as broker:
        data = config_data(scenario, port, broker, tmp_path / "store.db")
        data.pop("mqtt", None)
        data["mqtt"] = {"url": f"mqtt://127.0.0.1:{broker.port}", "client_id": "uavsched-restart"}
        cfg_path = write_config(data, tmp_path / "fleet.yaml")
        depot = scenario.stations[0]
        async with (
            MockFleet(scenario, ("127.0.0.1", port), speedup=SPEEDUP) as fleet,
            watcher(broker) as (client, log),
        ):
            proc = start_daemon_process(cfg_path)
            try:
                await wait_for(lambda: len(log.vehicles) == 2, 30.0)  # the daemon is up and subscribed
                ids = [f"k{i}" for i in range(6)]
                for n, task_id in enumerate(ids):
                    east = depot.east_m + 400.0 * (1 + n % 3) * (1 if n % 2 else -1)
                    payload = one_task(scenario, task_id, east, depot.north_m + 200.0 * n, 6000.0, 240.0)
                    await client.publish("uavsched/test/tasks/submit", payload, qos=1)
                await wait_for(lambda: all(log.last(i) for i in ids), 30.0)
                await wait_for(lambda: any(log.last(i) == "in_progress" for i in ids), 60.0)
                proc.send_signal(_signal.SIGKILL)
                proc.wait(timeout=10)
                accepted_before = {i for i in ids if log.states(i)}
                proc = start_daemon_process(cfg_path)
                await wait_all_terminal(log, ids, timeout_s=180.0)
            finally:
                proc.send_signal(_signal.SIGTERM)
                proc.wait(timeout=20)
            assert accepted_before == set(ids)
            for task_id in ids:
                states = log.states(task_id)
                check_sequence(states)
                assert states[-1] == "completed", log.by_task[task_id]
                # Served once: never released and handed out again across the restart.
                assert states.count("assigned") == 1, states
                assert states.count("completed") == 1, states
            assert not any(v.crashed for v in fleet.vehicles)


async def test_the_daemon_reconnects_after_a_broker_restart(tmp_path: Path) -> None:
    from scheduler.mqtt_api import TaskSubmit
    from scheduler.store import TaskState as StoreState
    from scheduler.store import TaskStore
    from scheduler.submit import submit_task

    scenario = generate("baseline", 1, 6)
    port = free_udp_port()
    geo = GeoOrigin(scenario.origin.lat_deg, scenario.origin.lon_deg, scenario.origin.alt_m)
    depot = scenario.stations[0]
    lat, lon, _ = geo.to_geodetic(depot.east_m + 300.0, depot.north_m)
    with MosquittoBroker() as broker:
        cfg = daemon_config(scenario, port, broker, tmp_path / "store.db")
        async with MockFleet(scenario, ("127.0.0.1", port), speedup=SPEEDUP), Daemon(cfg) as daemon:
            first = await submit_task(
                "127.0.0.1",
                broker.port,
                "test",
                TaskSubmit(id="before", lat=lat, lon=lon, deadline_in_s=4000.0),
            )
            assert first.state == "accepted"
            broker.stop()
            await asyncio.sleep(1.0)
            broker.start()
            await daemon.bus.wait_connected(timeout_s=15.0)
            second = await submit_task(
                "127.0.0.1",
                broker.port,
                "test",
                TaskSubmit(id="after", lat=lat, lon=lon + 0.001, deadline_in_s=4000.0),
                timeout_s=20.0,
            )
            assert second.state == "accepted"
            assert daemon.bus.counters.reconnects >= 1
            await wait_for(
                lambda: all(
                    (t := daemon.store.get(i)) is not None and t.state == StoreState.COMPLETED
                    for i in ("before", "after")
                ),
                60.0,
            )
        with TaskStore.open(tmp_path / "store.db") as store:
            assert {t.id for t in store.tasks()} == {"before", "after"}


async def test_mqtt_credentials_are_required_and_a_wrong_password_is_refused(tmp_path: Path) -> None:
    from scheduler.bus import BusAuthError

    scenario = generate("baseline", 1, 0)
    port = free_udp_port()
    with MosquittoBroker(users={"daemon": "right-pw", "op": "op-pw"}) as broker:
        mqtt = {"url": f"mqtt://127.0.0.1:{broker.port}", "username": "daemon", "password": "wrong-pw"}
        bad = daemon_config(scenario, port, broker, tmp_path / "bad.db", mqtt=mqtt)
        with pytest.raises(BusAuthError):
            async with Daemon(bad):
                pass
        good = daemon_config(
            scenario, port, broker, tmp_path / "good.db", mqtt={**mqtt, "password": "right-pw"}
        )
        async with MockFleet(scenario, ("127.0.0.1", port), speedup=SPEEDUP), Daemon(good) as daemon:
            await daemon.bus.wait_connected(timeout_s=5.0)
            assert daemon.bus.connected


async def test_signed_mavlink_works_and_an_unsigned_impostor_is_ignored(tmp_path: Path) -> None:
    key = bytes(range(32))
    scenario = generate("baseline", 1, 8)
    port = free_udp_port()
    with MosquittoBroker() as broker:
        cfg = daemon_config(scenario, port, broker, tmp_path / "store.db")
        data = cfg.model_dump(mode="json", exclude_none=True)
        data["vehicles"][0]["signing_key"] = key.hex()
        cfg = DaemonConfig.model_validate(data)
        # The impostor claims the same system id from the far corner of the area, unsigned.
        far = scenario.model_copy(
            update={"fleet": scenario.fleet.model_copy(update={"vehicles": [
                scenario.fleet.vehicles[0].model_copy(update={"east_m": 50.0, "north_m": 50.0})
            ]})}
        )  # fmt: skip
        async with (
            MockFleet(scenario, ("127.0.0.1", port), speedup=SPEEDUP, signing_key=key) as real,
            MockFleet(far, ("127.0.0.1", port), speedup=SPEEDUP) as impostor,
            Daemon(cfg) as daemon,
            watcher(broker) as (client, log),
        ):
            await wait_for(lambda: daemon.vehicles["uav0"].vehicle is not None, 10.0)
            depot = scenario.stations[0]
            await client.publish(
                "uavsched/test/tasks/submit",
                one_task(scenario, "s1", depot.east_m + 200.0, depot.north_m, 3000.0, 20.0),
                qos=1,
            )
            await wait_for(lambda: log.last("s1") in TERMINAL, 60.0)
            assert log.last("s1") == "completed"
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
