"""Two autopilots with one system id on one link: the bridge sees a second source (a second UDP
address, two clocks read in turn, an impossible position jump), says so in
`VehicleState.conflict` and a CONFLICT event, and sends nothing to that system id any more
(`VehicleConflictError`); its reply address does not follow whoever spoke last. A vehicle that
reboots, or comes back at a new address after going silent, is one vehicle and is not flagged.

Mock PX4 vehicles (`MockVehicle`, system id 1 each) on loopback: straight to the link (two
addresses), or through `Relay`, a UDP forwarder standing in for a router or a shared radio
(both autopilots behind one address). The clock and position rules are also fed by hand.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import AsyncIterator

import pytest
from px4_support import HOST, ORIGIN, free_udp_port
from pymavlink.dialects.v20 import common as mavlink2

import mavlink_bridge as mb
from mavlink_bridge.client import BatteryThresholds, CommandPolicy, MissionPolicy, Vehicle
from mock_vehicle.px4.vehicle import MockVehicle, VehicleSetup
from mock_vehicle.scenarios.model import VehicleSpec

M = mavlink2
MAV = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
Address = tuple[str, int]
LAT_E7, LON_E7 = 473977420, 85455940
QUICK = CommandPolicy(ack_timeout_s=0.2, retries=1)


def mock(gcs: Address, *, east_m: float = 0.0, speedup: float = 10.0, local_port: int = 0) -> MockVehicle:
    setup = VehicleSetup(
        system_id=1,
        name="v1",
        spec=VehicleSpec(),
        origin=ORIGIN,
        start_east_m=east_m,
        speedup=speedup,
        gcs=gcs,
        local=(HOST, local_port),
    )
    return MockVehicle(setup)


async def positioned(vehicle: mb.Vehicle) -> mb.VehicleState:
    return await vehicle.wait_until(lambda s: not math.isnan(s.lat_deg) and s.time_boot_ms >= 0, 10.0)


class Recorder:
    """Every event of a vehicle from now on, kept in a list by a consumer task."""

    def __init__(self, vehicle: mb.Vehicle) -> None:
        self.events: list[mb.VehicleEvent] = []
        self._stream = vehicle.events()
        self._task = asyncio.create_task(self._consume())

    async def _consume(self) -> None:
        async for event in self._stream:
            self.events.append(event)

    async def kinds(self) -> list[mb.EventKind]:
        await asyncio.sleep(0.01)  # let the consumer take what was published
        return [e.kind for e in self.events]

    async def next(self, kind: mb.EventKind, timeout_s: float) -> mb.VehicleEvent:
        """The first `kind` event after those already seen by an earlier `next`."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for k, event in enumerate(self.events):
                if event.kind is kind:
                    del self.events[: k + 1]
                    return event
            await asyncio.sleep(0.02)
        raise AssertionError(f"no {kind} within {timeout_s} s")

    def close(self) -> None:
        self._task.cancel()


async def assert_nothing_sent(vehicle: mb.Vehicle, *mocks: MockVehicle) -> None:
    """Commands, parameters and missions all raise the conflict error; no mock hears a command."""
    before = [m.counters.commands for m in mocks]
    with pytest.raises(mb.VehicleConflictError) as err:
        await vehicle.arm()
    assert err.value.system_id == 1
    assert err.value.reason == vehicle.state.conflict
    with pytest.raises(mb.VehicleConflictError):
        await vehicle.set_mode("AUTO.MISSION")
    with pytest.raises(mb.VehicleConflictError):
        await vehicle.set_param("MIS_TAKEOFF_ALT", 30.0)
    with pytest.raises(mb.VehicleConflictError):
        await vehicle.upload_mission([mb.Takeoff(20.0), mb.ReturnToLaunch()])
    with pytest.raises(mb.VehicleConflictError):
        await vehicle.download_mission()
    await asyncio.sleep(0.3)
    assert [m.counters.commands for m in mocks] == before
    assert not any(m.armed for m in mocks)
    assert all(not m.missions.mission for m in mocks)


# ---- a second UDP address ----


async def test_a_second_address_with_the_same_system_id_is_a_conflict_and_nothing_is_sent() -> None:
    port = free_udp_port()
    async with mb.connect(f"udpin://{HOST}:{port}", command=QUICK) as link:
        first = mock((HOST, port))
        second = mock((HOST, port), east_m=500.0)
        async with first:
            vehicle = await link.vehicle(1, timeout_s=10.0)
            await positioned(vehicle)
            home = link.address(1)
            assert home == first.local_address
            events = Recorder(vehicle)
            started = time.monotonic()
            async with second:
                event = await events.next(mb.EventKind.CONFLICT, 5.0)
                assert time.monotonic() - started < 5.0
                reason = vehicle.state.conflict
                assert reason is not None
                assert event.text == reason
                assert f"{HOST}:{second.local_address[1]}" in reason
                assert f"{HOST}:{first.local_address[1]}" in reason
                # Both keep talking: the reply address stays, the second's messages are dropped,
                # and the second's clock (behind the first's) counts no reboot.
                for _ in range(10):
                    assert link.address(1) == home
                    await asyncio.sleep(0.1)
                assert link.conflict_messages > 0
                assert vehicle.state.boot_count == 0
                assert abs(vehicle.state.lon_deg - first.geodetic()[1]) < 1e-4  # the first's position
                await assert_nothing_sent(vehicle, first, second)
                assert vehicle.state.conflict == reason  # stays until cleared

                # Cleared while both still speak: the next message from the second flags it again.
                vehicle.clear_conflict()
                await events.next(mb.EventKind.CONFLICT_CLEARED, 1.0)
                await events.next(mb.EventKind.CONFLICT, 2.0)
                assert vehicle.state.conflict is not None
                assert link.address(1) == home
            events.close()


async def test_the_warning_names_the_system_id_and_both_addresses(caplog: pytest.LogCaptureFixture) -> None:
    port = free_udp_port()
    async with mb.connect(f"udpin://{HOST}:{port}") as link, mock((HOST, port)) as first:
        vehicle = await link.vehicle(1, timeout_s=10.0)
        with caplog.at_level("WARNING", logger="mavlink_bridge.client"):
            async with mock((HOST, port)) as second:
                await vehicle.wait_until(lambda s: s.conflict is not None, 5.0)
                addresses = [first.local_address, second.local_address]
                await asyncio.sleep(0.5)  # more messages from the second: no second warning
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1
    assert warnings[0].startswith("vehicle 1: system id in conflict")
    heard_from = warnings[0].split("heard from ")[1]
    assert all(f"{host}:{p}" in heard_from for host, p in addresses)


async def test_a_vehicle_back_at_a_new_address_after_going_silent_is_one_vehicle() -> None:
    port = free_udp_port()
    async with mb.connect(f"udpin://{HOST}:{port}", heartbeat_timeout_s=1.0) as link:
        async with mock((HOST, port)) as before:
            vehicle = await link.vehicle(1, timeout_s=10.0)
            await vehicle.wait_until(lambda s: s.time_boot_ms > 5000, 10.0)
            old_address = before.local_address
        await vehicle.wait_until(lambda s: not s.link_up, 3.0)
        async with mock((HOST, port)) as after:  # a new boot (clock from 0) on a new port
            await vehicle.wait_until(lambda s: s.link_up and s.boot_count == 1, 5.0)
            assert link.address(1) == after.local_address != old_address
            await asyncio.sleep(1.0)
            assert vehicle.state.conflict is None
            assert vehicle.state.boot_count == 1
            assert await vehicle.get_param("MIS_TAKEOFF_ALT") > 0  # answered at its new address


async def test_a_vehicle_that_reboots_at_its_own_address_is_one_vehicle() -> None:
    port = free_udp_port()
    async with mb.connect(f"udpin://{HOST}:{port}") as link:
        own_port = free_udp_port()
        async with mock((HOST, port), local_port=own_port):
            vehicle = await link.vehicle(1, timeout_s=10.0)
            await vehicle.wait_until(lambda s: s.time_boot_ms > 5000, 10.0)
        await asyncio.sleep(0.1)  # the old socket closes on the loop's next turn
        async with mock((HOST, port), local_port=own_port):  # back at once, clock from 0
            await vehicle.wait_until(lambda s: s.boot_count == 1, 5.0)
            await asyncio.sleep(1.5)
            assert vehicle.state.conflict is None
            assert vehicle.state.boot_count == 1
            assert link.address(1) == (HOST, own_port)
            assert await vehicle.get_param("MIS_TAKEOFF_ALT") > 0


# ---- two autopilots behind one address ----


class Relay(asyncio.DatagramProtocol):
    """Forwards what the vehicles send to the link from one socket, and the link's replies to
    every vehicle: the link hears both autopilots at one address, as behind a router."""

    def __init__(self, link: Address) -> None:
        self.link = link
        self.vehicles: set[Address] = set()
        self.down: asyncio.DatagramTransport | None = None
        self.up: asyncio.DatagramTransport | None = None

    def datagram_received(self, data: bytes, addr: tuple[str | object, int]) -> None:
        self.vehicles.add((str(addr[0]), int(addr[1])))
        if self.up is not None:
            self.up.sendto(data, self.link)

    def from_link(self, data: bytes) -> None:
        for addr in self.vehicles:
            if self.down is not None:
                self.down.sendto(data, addr)


class _Upstream(asyncio.DatagramProtocol):
    def __init__(self, relay: Relay) -> None:
        self.relay = relay

    def datagram_received(self, data: bytes, addr: tuple[str | object, int]) -> None:
        self.relay.from_link(data)


@contextlib.asynccontextmanager
async def relay_to(link_port: int) -> AsyncIterator[Address]:
    loop = asyncio.get_running_loop()
    relay = Relay((HOST, link_port))
    down, _ = await loop.create_datagram_endpoint(lambda: relay, local_addr=(HOST, 0))
    up, _ = await loop.create_datagram_endpoint(lambda: _Upstream(relay), local_addr=(HOST, 0))
    relay.down, relay.up = down, up
    try:
        yield down.get_extra_info("sockname")[:2]
    finally:
        down.close()
        up.close()


async def test_two_clocks_behind_one_address_are_a_conflict_not_reboots() -> None:
    port = free_udp_port()
    async with mb.connect(f"udpin://{HOST}:{port}", command=QUICK) as link, relay_to(port) as relay:
        first = mock(relay)
        first.sim_time_s = 120.0  # booted two minutes before the second (the same place)
        second = mock(relay)
        async with first:
            vehicle = await link.vehicle(1, timeout_s=10.0)
            await positioned(vehicle)
            events = Recorder(vehicle)
            home = link.address(1)
            async with second:
                event = await events.next(mb.EventKind.CONFLICT, 5.0)
                assert "clock went back twice" in (event.text or "")
                # The first back jump was counted before the second made it two clocks; none since.
                counted = vehicle.state.boot_count
                assert counted <= 1
                await asyncio.sleep(1.5)
                assert vehicle.state.boot_count == counted
                assert link.address(1) == home
                await assert_nothing_sent(vehicle, first, second)
                assert (await events.kinds()).count(mb.EventKind.REBOOTED) <= 1
            events.close()


async def test_two_places_behind_one_address_are_a_conflict() -> None:
    port = free_udp_port()
    async with mb.connect(f"udpin://{HOST}:{port}", command=QUICK) as link, relay_to(port) as relay:
        first = mock(relay, speedup=1.0)
        second = mock(relay, east_m=500.0, speedup=1.0)
        async with first:
            vehicle = await link.vehicle(1, timeout_s=10.0)
            await positioned(vehicle)
            events = Recorder(vehicle)
            second.sim_time_s = first.sim_time_s  # one clock, two places
            async with second:
                event = await events.next(mb.EventKind.CONFLICT, 5.0)
                assert "position jumped" in (event.text or "")
                assert vehicle.state.boot_count == 0
                await assert_nothing_sent(vehicle, first, second)
            events.close()


# ---- the rules, fed by hand ----


def hand_vehicle() -> tuple[Vehicle, list[object]]:
    sent: list[object] = []
    return Vehicle(1, 1, MAV, sent.append, CommandPolicy(), MissionPolicy(), BatteryThresholds()), sent


def position(time_boot_ms: int, east_m: float = 0.0) -> mavlink2.MAVLink_message:
    lon_e7 = LON_E7 + round(east_m / (111_320.0 * math.cos(math.radians(LAT_E7 / 1e7))) * 1e7)
    return MAV.global_position_int_encode(time_boot_ms, LAT_E7, lon_e7, 488000, 0, 0, 0, 0, 0)


async def test_interleaved_clocks_count_one_reboot_at_most_and_then_a_conflict() -> None:
    v, sent = hand_vehicle()
    events = Recorder(v)
    for k in range(20):  # two clocks, 60 s apart, read in turn
        v.handle(position(100_000 + 200 * k))
        v.handle(position(40_000 + 200 * k))
    assert "clock went back twice" in (v.state.conflict or "")
    assert v.state.boot_count == 1  # the first back jump, before a second made it two clocks
    assert v.state.time_boot_ms == 100_000 + 200 * 19  # in conflict the clock only goes forward
    kinds = await events.kinds()
    assert kinds.count(mb.EventKind.REBOOTED) == 1
    assert kinds.count(mb.EventKind.CONFLICT) == 1
    with pytest.raises(mb.VehicleConflictError):
        await v.arm()
    assert sent == []
    events.close()


def test_a_reboot_now_and_another_later_are_two_reboots() -> None:
    v, _ = hand_vehicle()
    v.handle(position(90_000))
    v.handle(position(500))  # a reboot
    v._now_s = time.monotonic()
    v._reboot_at_s -= 10.0  # as if it was ten seconds ago (receive times are the monotonic clock)
    v.handle(position(30_000))
    v.handle(position(400))  # a second one, ten seconds after the first
    assert v.state.boot_count == 2
    assert v.state.conflict is None


def test_a_position_no_airframe_reaches_in_the_time_is_a_conflict() -> None:
    v, _ = hand_vehicle()
    v.handle(position(10_000))
    v.handle(position(10_200, east_m=20.0))  # 100 m/s: fast, possible
    assert v.state.conflict is None
    v.handle(position(10_400, east_m=20.0 + 250.0))  # 250 m in 0.2 s
    assert "position jumped 250 m" in (v.state.conflict or "")


def test_a_queued_burst_far_apart_on_the_autopilot_clock_is_not_a_jump() -> None:
    v, _ = hand_vehicle()
    # Read within microseconds of each other, but 30 s apart on the vehicle's clock (a queue
    # delivered at once, a mock at high speedup): 1 km is 33 m/s.
    v.handle(position(10_000))
    v.handle(position(40_000, east_m=1000.0))
    assert v.state.conflict is None
    # Nor is a report far from the last one heard over a second ago.
    v.handle(position(40_200, east_m=1000.0))
    v._state = v.state.evolve(position_at_s=v.state.position_at_s - 1.5)
    v.handle(position(40_400, east_m=3000.0))
    assert v.state.conflict is None


def test_no_position_at_zero_zero_is_not_a_place() -> None:
    v, _ = hand_vehicle()
    v.handle(MAV.global_position_int_encode(10_000, 0, 0, 0, 0, 0, 0, 0, 0))
    v.handle(position(10_200))
    assert v.state.conflict is None


async def test_clear_conflict_sends_again_and_tells_it() -> None:
    v, sent = hand_vehicle()
    events = Recorder(v)
    v._flag_conflict("a test", "here and there")
    with pytest.raises(mb.VehicleConflictError):
        await v.set_speed_m_s(5.0)
    v.clear_conflict()
    assert v.state.conflict is None
    with pytest.raises(mb.CommandTimeout):  # sent (nobody answers here)
        await v.command_long(M.MAV_CMD_DO_CHANGE_SPEED, 1.0, 5.0, -1.0)
    assert len(sent) == v.command_policy.retries + 1
    assert await events.kinds() == [mb.EventKind.CONFLICT, mb.EventKind.CONFLICT_CLEARED]
    events.close()
