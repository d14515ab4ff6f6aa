"""The real MAVSDK client (mavsdk 4.x, native API) flies the mock vehicle without knowing it."""

from __future__ import annotations

import asyncio
import math
import socket
from collections.abc import AsyncIterator, Callable
from typing import TypeVar

# mavsdk 4.x is a dev dependency: imported plainly, so a missing package fails the run
# instead of skipping these tests unseen.
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mission import MissionAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.mission import MissionItem, MissionPlan

from mock_vehicle.px4.fleet import MockFleet
from mock_vehicle.scenarios import generate

T = TypeVar("T")


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


async def first(stream: AsyncIterator[T], pred: Callable[[T], bool], timeout_s: float) -> T:
    async def scan() -> T:
        async for item in stream:
            if pred(item):
                return item
        raise AssertionError("stream ended")

    return await asyncio.wait_for(scan(), timeout_s)


def waypoint(lat: float, lon: float, alt_m: float) -> MissionItem:
    return MissionItem(
        latitude_deg=lat,
        longitude_deg=lon,
        relative_altitude_m=alt_m,
        speed_m_s=10.0,
        is_fly_through=True,
        acceptance_radius_m=2.0,
        loiter_time_s=math.nan,
        vehicle_action=MissionItem.VehicleAction(0),
        camera_action=MissionItem.CameraAction(0),
    )


async def test_mavsdk_flies_a_mission_with_rtl_on_the_mock() -> None:
    port = free_udp_port()
    scenario = generate("baseline", 1, 0)
    drone = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    async with drone:
        await drone.add_any_connection(f"udpin://127.0.0.1:{port}")
        async with MockFleet(scenario, ("127.0.0.1", port), speedup=20.0) as fleet:
            vehicle = fleet.vehicles[0]
            system = await drone.first_autopilot(10.0)
            assert system is not None
            telemetry, action, mission = TelemetryAsync(system), ActionAsync(system), MissionAsync(system)

            health = await first(
                telemetry.subscribe_health(),
                lambda h: h.is_armable and h.is_global_position_ok and h.is_home_position_ok,
                15.0,
            )
            assert health.is_gyrometer_calibration_ok

            home = await first(telemetry.subscribe_position(), lambda p: True, 5.0)
            lat, lon = home.latitude_deg, home.longitude_deg
            plan = MissionPlan(
                [
                    waypoint(lat + 0.002, lon, 20.0),
                    waypoint(lat + 0.002, lon + 0.003, 20.0),
                    waypoint(lat, lon + 0.003, 20.0),
                ]
            )
            await mission.set_return_to_launch_after_mission(True)
            await mission.upload_mission(plan)
            assert len(vehicle.missions.mission) >= 4  # 3 waypoints (+ speed items) and the RTL
            assert vehicle.missions.mission[-1].command == 20  # MAV_CMD_NAV_RETURN_TO_LAUNCH

            await action.arm()
            await mission.start_mission()

            seen: list[int] = []

            async def progress() -> None:
                async for p in mission.subscribe_mission_progress():
                    if not seen or seen[-1] != p.current:
                        seen.append(p.current)
                    if p.total > 0 and p.current == p.total:
                        return

            await asyncio.wait_for(progress(), 60.0)
            assert seen == sorted(seen)
            assert seen[-1] == 3

            await first(telemetry.subscribe_in_air(), lambda in_air: not in_air, 60.0)
            await first(telemetry.subscribe_armed(), lambda armed: not armed, 30.0)
            assert not vehicle.airborne
            # Back home after the RTL: within a couple of metres of where it started.
            assert math.hypot(vehicle.east_m - vehicle.home[0], vehicle.north_m - vehicle.home[1]) < 2.0
            assert vehicle.energy_wh > 0.0
