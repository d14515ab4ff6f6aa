"""The daemon end to end: a real mosquitto, mock vehicles on loopback, tasks over MQTT."""

from __future__ import annotations

import asyncio
import contextlib
import json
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

        async def read() -> None:
            async for msg in client.messages:
                body = json.loads(bytes(msg.payload))
                if str(msg.topic).endswith("/rejected"):
                    log.rejected.append(body)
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
