"""mavlink_bridge against mock vehicles on loopback: discovery, missions, events, no cross-talk."""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
from collections.abc import AsyncIterator

import pytest

import mavlink_bridge as mb
from mock_vehicle.px4.fleet import MockFleet
from mock_vehicle.scenarios import generate

SPEEDUP = 20.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@contextlib.asynccontextmanager
async def fleet_on_one_link(n: int, seed: int = 0) -> AsyncIterator[tuple[mb.Link, MockFleet]]:
    port = free_udp_port()
    async with (
        mb.connect(f"udpin://127.0.0.1:{port}") as link,
        MockFleet(generate("baseline", n, seed), ("127.0.0.1", port), speedup=SPEEDUP, seed=seed) as fleet,
    ):
        yield link, fleet


async def ready(vehicle: mb.Vehicle) -> mb.VehicleState:
    return await vehicle.wait_until(
        lambda s: s.armable
        and s.healthy
        and not math.isnan(s.lat_deg)
        and s.landed_state is mb.LandedState.ON_GROUND,
        10.0,
    )


def square(state: mb.VehicleState, n_points: int, size_deg: float = 0.0015) -> list[mb.MissionItem]:
    corners = [(size_deg, 0.0), (size_deg, size_deg), (0.0, size_deg), (0.0, 0.0)]
    items: list[mb.MissionItem] = []
    for k in range(n_points):
        dlat, dlon = corners[k % 4]
        items.append(mb.Waypoint(state.lat_deg + dlat, state.lon_deg + dlon, 20.0, acceptance_radius_m=2.0))
        if k == 0:
            items.append(mb.ChangeSpeed(12.0))  # after the first waypoint: reached in the air, in order
    items.append(mb.ReturnToLaunch())
    return items


async def fly(vehicle: mb.Vehicle, items: list[mb.MissionItem]) -> list[mb.VehicleEvent]:
    """Upload, arm, start; collect events until the vehicle has landed and disarmed."""
    events: list[mb.VehicleEvent] = []
    done = asyncio.Event()

    async def collect() -> None:
        async for ev in vehicle.events():
            events.append(ev)
            if ev.kind is mb.EventKind.DISARMED:
                done.set()
                return

    collector = asyncio.create_task(collect())
    await asyncio.sleep(0)  # subscribe before anything happens
    await vehicle.upload_mission(items)
    await vehicle.arm()
    await vehicle.start_mission()
    await asyncio.wait_for(done.wait(), 90.0)
    await collector
    return events


def expected_sequence(n_items: int) -> list[tuple[mb.EventKind, int | None]]:
    k = mb.EventKind
    return [
        (k.ARMED, None),
        (k.MODE_CHANGED, None),
        (k.IN_AIR, None),
        *[(k.MISSION_ITEM_REACHED, i) for i in range(n_items)],
        (k.MISSION_COMPLETE, None),
        (k.LANDED, None),
        (k.DISARMED, None),
    ]


def flight_events(events: list[mb.VehicleEvent]) -> list[tuple[mb.EventKind, int | None]]:
    ignore = {mb.EventKind.STATUSTEXT, mb.EventKind.BATTERY_LOW, mb.EventKind.BATTERY_CRITICAL}
    return [(e.kind, e.seq) for e in events if e.kind not in ignore]


async def test_three_vehicles_are_discovered_on_one_link() -> None:
    async with fleet_on_one_link(3) as (link, fleet):
        vehicles = await link.wait_for_vehicles(3, timeout_s=5.0)
        assert [v.system_id for v in vehicles] == [1, 2, 3]
        for v in vehicles:
            state = await ready(v)
            assert state.mode == "AUTO.LOITER"
        assert (await link.vehicle(2)).system_id == 2
        with pytest.raises(mb.VehicleNotFoundError):
            await link.vehicle(9, timeout_s=0.2)


async def test_three_vehicles_on_three_links() -> None:
    scenario = generate("baseline", 3, 1)
    async with contextlib.AsyncExitStack() as stack:
        links = []
        for i in range(3):
            port = free_udp_port()
            links.append(await stack.enter_async_context(mb.connect(f"udpin://127.0.0.1:{port}")))
            await stack.enter_async_context(
                MockFleet(scenario, ("127.0.0.1", port), count=1, base_sysid=10 + i, speedup=SPEEDUP)
            )
        for i, link in enumerate(links):
            v = await link.vehicle(10 + i, timeout_s=5.0)
            await ready(v)
            assert [x.system_id for x in link.vehicles()] == [10 + i]  # only its own vehicle


async def test_full_missions_on_three_vehicles_give_every_event_in_order() -> None:
    async with fleet_on_one_link(3, seed=2) as (link, fleet):
        vehicles = await link.wait_for_vehicles(3, timeout_s=5.0)
        plans = []
        for i, v in enumerate(vehicles):
            plans.append(square(await ready(v), n_points=2 + i))
        results = await asyncio.gather(*(fly(v, plan) for v, plan in zip(vehicles, plans, strict=True)))
        for v, plan, events in zip(vehicles, plans, results, strict=True):
            assert flight_events(events) == expected_sequence(len(plan)), f"vehicle {v.system_id}"
            assert all(e.system_id == v.system_id for e in events)
            mode_events = [e for e in events if e.kind is mb.EventKind.MODE_CHANGED]
            assert mode_events[0].mode == "AUTO.MISSION"
            assert not v.state.armed
            assert v.state.landed_state is mb.LandedState.ON_GROUND
        assert link.stats.bad_frames == 0


async def test_ten_concurrent_missions_without_cross_talk() -> None:
    async with fleet_on_one_link(10, seed=3) as (link, fleet):
        vehicles = await link.wait_for_vehicles(10, timeout_s=5.0)
        starts = [await ready(v) for v in vehicles]
        # Each vehicle flies its own plan, of its own length, in its own direction.
        plans = [square(s, n_points=1 + (i % 4), size_deg=0.001 + 0.0002 * i) for i, s in enumerate(starts)]
        await asyncio.gather(*(v.upload_mission(p) for v, p in zip(vehicles, plans, strict=True)))
        downloads = await asyncio.gather(*(v.download_mission() for v in vehicles))
        for plan, got in zip(plans, downloads, strict=True):
            assert len(got) == len(plan)
            for want, have in zip(plan, got, strict=True):
                assert type(want) is type(have)
        results = await asyncio.gather(*(fly(v, p) for v, p in zip(vehicles, plans, strict=True)))
        for i, (v, plan, events) in enumerate(zip(vehicles, plans, results, strict=True)):
            reached = [e.seq for e in events if e.kind is mb.EventKind.MISSION_ITEM_REACHED]
            assert reached == list(range(len(plan))), f"vehicle {v.system_id}"
            mock = fleet.by_sysid(v.system_id)
            # The bridge's idea of each vehicle is that vehicle's own, not a neighbour's.
            lat, lon, _ = mock.geo.to_geodetic(mock.east_m, mock.north_m)
            assert v.state.lat_deg == pytest.approx(lat, abs=2e-5)
            assert v.state.lon_deg == pytest.approx(lon, abs=2e-5)
            assert v.state.mission_total == len(plan), f"vehicle {i}"


async def test_commands_and_telemetry_round_trip() -> None:
    async with fleet_on_one_link(1) as (link, fleet):
        v = await link.vehicle(1, timeout_s=5.0)
        start = await ready(v)
        await v.set_message_interval(33, 10.0)  # GLOBAL_POSITION_INT at 10 Hz
        version = await v.request_message(148)  # AUTOPILOT_VERSION
        assert version.capabilities & 4  # MISSION_INT
        assert version.capabilities & 8192  # MAVLINK2
        assert await v.get_param("MIS_TAKEOFF_ALT") == pytest.approx(10.0)
        await v.arm()
        await v.takeoff(15.0)
        await v.wait_until(lambda s: s.in_air and s.rel_alt_m > 14.0, 20.0)
        await v.wait_until(lambda s: s.mode == "AUTO.LOITER", 10.0)
        await v.set_speed_m_s(8.0)
        await v.goto(start.lat_deg + 0.001, start.lon_deg, 15.0)
        await v.wait_until(lambda s: abs(s.lat_deg - (start.lat_deg + 0.001)) < 2e-5, 30.0)
        assert fleet.vehicles[0].speed_m_s == pytest.approx(8.0)
        with pytest.raises(mb.CommandDenied):
            await v.set_mode("OFFBOARD")
        with pytest.raises(mb.CommandUnsupported):
            await v.command_long(31000)
        await v.return_to_launch()
        await v.wait_until(lambda s: not s.armed, 60.0)
        assert v.state.mode == "AUTO.RTL"


async def test_signed_link_flies_and_an_unsigned_one_is_refused() -> None:
    key = bytes(range(32))
    port, other = free_udp_port(), free_udp_port()
    scenario = generate("baseline", 1, 0)
    async with (
        mb.connect(f"udpin://127.0.0.1:{port}", signing_key=key) as link,
        MockFleet(scenario, ("127.0.0.1", port), speedup=SPEEDUP, signing_key=key) as fleet,
    ):
        v = await link.vehicle(1, timeout_s=5.0)
        await ready(v)
        await v.arm()
        await v.disarm()
    quick = mb.CommandPolicy(ack_timeout_s=0.2, retries=1)
    async with (
        mb.connect(f"udpin://127.0.0.1:{other}", command=quick) as unsigned_link,
        MockFleet(scenario, ("127.0.0.1", other), speedup=SPEEDUP, signing_key=key) as fleet,
    ):
        v = await unsigned_link.vehicle(1, timeout_s=5.0)  # it hears the signed vehicle…
        with pytest.raises(mb.CommandTimeout):
            await v.arm()  # …but the vehicle ignores its unsigned commands
        assert fleet.vehicles[0].codec.stats.rejected_signature >= 2
        assert not fleet.vehicles[0].armed


async def test_leaving_the_link_stops_every_background_task() -> None:
    port = free_udp_port()
    async with MockFleet(generate("baseline", 1, 0), ("127.0.0.1", port), speedup=SPEEDUP):
        async with mb.connect(f"udpin://127.0.0.1:{port}") as link:
            await link.vehicle(1, timeout_s=5.0)
            names = {t.get_name() for t in asyncio.all_tasks()}
            assert {"mavlink-gcs-heartbeat", "mavlink-watchdog"} <= names
        await asyncio.sleep(0)
        left = {t.get_name() for t in asyncio.all_tasks() if t.get_name().startswith("mavlink-")}
        assert left == set()
