"""mavlink_bridge against faults: packet loss, denials, link outages, NACKs, silent and odd peers.

Two kinds of peer, both on 127.0.0.1:
- the mock PX4 fleet (`MockFleet`) with its `FaultConfig`/`FaultState` faults;
- `FakeVehicle`, a bare UDP socket that heartbeats once as PX4 system 42 and then
  says only what a test makes it say: silence, IN_PROGRESS acks, foreign components,
  bursts of STATUSTEXT.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import math
import socket
import time
from collections.abc import AsyncIterator, Callable, Sequence
from typing import Any, cast

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge import (
    BridgeError,
    ChangeSpeed,
    CommandDenied,
    CommandError,
    CommandPolicy,
    CommandTimeout,
    EventKind,
    Land,
    Link,
    LoiterTime,
    MissionItem,
    MissionPolicy,
    MissionTimeout,
    MissionTransferError,
    ReturnToLaunch,
    Takeoff,
    Vehicle,
    VehicleEvent,
    VehicleNotFoundError,
    Waypoint,
    connect,
)
from mavlink_bridge.codec import MavlinkCodec, MavMessage
from mavlink_bridge.px4_modes import Px4Mode
from mock_vehicle.px4.faults import FaultConfig
from mock_vehicle.px4.fleet import MockFleet
from mock_vehicle.px4.vehicle import MockVehicle
from mock_vehicle.scenarios import generate
from mock_vehicle.scenarios.model import Scenario

M = mavlink2
HOST = "127.0.0.1"
ARM = M.MAV_CMD_COMPONENT_ARM_DISARM  # 400
FAKE_SYSID = 42


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])


def scenario() -> Scenario:
    return generate("baseline", 1, 0)


# ---- comparing missions (numbers through float32 and degE7; NaN equals NaN) ----


def same_number(got: Any, want: Any) -> bool:
    if isinstance(got, float) or isinstance(want, float):
        g, w = float(got), float(want)
        if math.isnan(g) or math.isnan(w):
            return math.isnan(g) and math.isnan(w)
        return math.isclose(g, w, rel_tol=1e-6, abs_tol=1.5e-7)  # float32 params, degE7 positions
    return bool(got == want)


def assert_same_items(got: Sequence[MissionItem], want: Sequence[MissionItem]) -> None:
    assert len(got) == len(want)
    for i, (g, w) in enumerate(zip(got, want, strict=True)):
        assert type(g) is type(w), (i, g, w)
        for f in dataclasses.fields(w):
            assert same_number(getattr(g, f.name), getattr(w, f.name)), (i, f.name, g, w)


def ten_items(lat: float, lon: float) -> list[MissionItem]:
    d = 0.0005
    return [
        Takeoff(15.0),
        Waypoint(lat + d, lon, 20.0, hold_s=1.5, acceptance_radius_m=2.0, yaw_deg=90.0),
        Waypoint(lat + d, lon + d, 25.5),
        ChangeSpeed(7.0),
        Waypoint(lat + 2 * d, lon + d, 30.25, acceptance_radius_m=3.5),
        LoiterTime(lat + 2 * d, lon + 2 * d, 30.0, time_s=4.0),
        Waypoint(lat + d, lon + 2 * d, 22.0, hold_s=0.5),
        ChangeSpeed(5.5, ground_speed=False),
        Waypoint(lat, lon + d, 18.0, yaw_deg=-45.0),
        Land(lat + 1e-5, lon - 1e-5),
    ]


async def next_event(
    events: AsyncIterator[VehicleEvent], kind: EventKind, timeout_s: float
) -> tuple[VehicleEvent, list[VehicleEvent]]:
    """The next event of `kind`, and the events before it."""
    before: list[VehicleEvent] = []
    async with asyncio.timeout(timeout_s):
        async for ev in events:
            if ev.kind is kind:
                return ev, before
            before.append(ev)
    raise AssertionError("event stream ended")


# ---- the mock fleet behind a link ----


@contextlib.asynccontextmanager
async def mock_link(
    *,
    seed: int = 0,
    speedup: float = 10.0,
    faults: FaultConfig | None = None,
    **connect_kwargs: Any,
) -> AsyncIterator[tuple[Link, MockVehicle, Vehicle]]:
    port = free_udp_port()
    async with (
        connect(f"udpin://{HOST}:{port}", **connect_kwargs) as link,
        MockFleet(scenario(), (HOST, port), count=1, speedup=speedup, seed=seed, faults=faults) as fleet,
    ):
        vehicle = await link.vehicle(1, timeout_s=5.0)
        yield link, fleet.vehicles[0], vehicle


# ---- 20 % packet loss ----


class CountingSend:
    """Wraps a vehicle's sender to count the COMMAND_LONGs the bridge puts on the wire."""

    def __init__(self, send: Callable[[MavMessage], None]) -> None:
        self.send = send
        self.command_longs = 0

    def __call__(self, msg: MavMessage) -> None:
        if msg.get_type() == "COMMAND_LONG":
            self.command_longs += 1
        self.send(msg)


LOSS_SEEDS = (11, 22, 33)
TOGGLES = 4  # arm + disarm, this many times per seed


async def _round_trip_under_loss(seed: int) -> tuple[int, int]:
    # Commands: 0.25 s per attempt, 11 attempts. With the default CommandPolicy (4 attempts)
    # a command fails 0.36**4 ≈ 1.7 % of the time at 20 % loss each way: too flaky for CI.
    commands = CommandPolicy(ack_timeout_s=0.25, retries=10)
    async with mock_link(seed=seed, faults=FaultConfig(packet_loss=0.2), command=commands) as (_, mock, v):
        assert v.mission_policy == MissionPolicy()  # 0.5 s per step, 5 retries
        assert v.mission_policy.step_timeout_s == 0.5
        assert v.mission_policy.retries == 5
        origin = scenario().origin
        items = ten_items(origin.lat_deg + 0.01, origin.lon_deg + 0.01)

        await v.upload_mission(items)  # the default budget

        # What the vehicle stored is exactly what was sent...
        stored = mock.missions.mission
        assert len(stored) == len(items)
        assert [s.seq for s in stored] == list(range(10))
        # ...and it downloads back equal. A download has no vehicle-side retries: with the
        # default budget each of its 11 steps fails 0.36**6 ≈ 0.2 % of the time (≈2.5 % per
        # download, measured 14 in 411), so the download gets a larger budget.
        v.mission_policy = MissionPolicy(step_timeout_s=0.25, retries=15)
        assert_same_items(await v.download_mission(), items)

        counting = CountingSend(v._send)
        v._send = counting
        for _ in range(TOGGLES):
            await v.arm()
            await v.disarm()
        assert mock.faults.dropped_in > 0
        assert mock.faults.dropped_out > 0
        return counting.command_longs, 2 * TOGGLES


@pytest.mark.slow
async def test_mission_round_trip_and_commands_survive_20_percent_loss() -> None:
    # Seeds run concurrently (one link and one fleet each): the transfers spend their time
    # waiting for step timeouts.
    results = await asyncio.gather(*(_round_trip_under_loss(seed) for seed in LOSS_SEEDS))
    sent = sum(r[0] for r in results)
    issued = sum(r[1] for r in results)
    # Every command succeeded, and resends did it: P(no command lost either way) = 0.64**24.
    assert sent > issued


# ---- command denied ----


async def test_denied_command_raises_command_denied_then_succeeds() -> None:
    async with mock_link() as (_, mock, v):
        mock.faults.deny_next_commands = 1
        with pytest.raises(CommandDenied) as info:
            await v.arm()
        err = info.value
        assert err.result == M.MAV_RESULT_DENIED == 2
        assert err.command == ARM == 400
        assert isinstance(err, CommandError)
        assert isinstance(err, BridgeError)
        assert "MAV_CMD_COMPONENT_ARM_DISARM" in str(err)
        assert "MAV_RESULT_DENIED" in str(err)
        assert not mock.armed
        assert mock.faults.deny_next_commands == 0

        await v.arm()
        assert mock.armed
        await v.wait_until(lambda s: s.armed, 3.0)


# ---- link down ----


@pytest.mark.slow
async def test_link_down_window_gives_link_lost_then_link_regained() -> None:
    speedup = 10.0
    start_s, end_s = 15.0, 65.0  # simulated: 1.5 s to 6.5 s of wall time, a 5 s outage
    timeout_s = 1.5
    slack_s = 0.75
    faults = FaultConfig(link_down=[(start_s, end_s)])
    async with mock_link(speedup=speedup, faults=faults, heartbeat_timeout_s=timeout_s) as (_, mock, v):
        events = v.events()
        assert mock.sim_time_s < start_s, "the window began before the test was ready"
        assert v.state.link_up

        async def crossing(sim_s: float) -> float:
            while mock.sim_time_s < sim_s:
                await asyncio.sleep(0.005)
            return time.monotonic()

        window_start = asyncio.create_task(crossing(start_s))
        window_end = asyncio.create_task(crossing(end_s))

        lost, before = await next_event(events, EventKind.LINK_LOST, 5.0)
        assert not v.state.link_up
        assert EventKind.LINK_REGAINED not in {e.kind for e in before}
        t_start = await window_start
        # The last heartbeat came at most 1 s before the window: lost after 0.5–1.5 s (+ watchdog tick).
        assert 0.0 < lost.time_s - t_start <= timeout_s + slack_s
        assert not window_end.done()

        regained, between = await next_event(events, EventKind.LINK_REGAINED, 10.0)
        t_end = await window_end
        assert EventKind.LINK_LOST not in {e.kind for e in between}
        assert v.state.link_up
        # The first heartbeat after the window (1 Hz of mission time: 10 Hz of wall time at 10x)
        # brings it back; `t_end` is seen by polling the mock's clock every 5 ms (later on a busy
        # machine), so the event may come a few milliseconds before it.
        poll_slack_s = 0.05
        assert -poll_slack_s <= regained.time_s - t_end <= 1.0 + slack_s
        assert regained.time_s - lost.time_s > 3.0
        assert mock.faults.dropped_in > 0  # our heartbeats were lost too

        await v.arm()  # and the link works again
        assert mock.armed


# ---- mission NACK ----


async def test_nacked_upload_raises_with_the_code_then_next_upload_succeeds() -> None:
    faults = FaultConfig(nack_next_uploads=1, nack_code=M.MAV_MISSION_NO_SPACE)
    async with mock_link(faults=faults) as (_, mock, v):
        origin = scenario().origin
        items = ten_items(origin.lat_deg, origin.lon_deg)
        with pytest.raises(MissionTransferError) as info:
            await v.upload_mission(items)
        err = info.value
        assert not isinstance(err, MissionTimeout)
        assert err.code == M.MAV_MISSION_NO_SPACE == 4
        assert err.operation == "upload"
        assert "MAV_MISSION_NO_SPACE" in str(err)
        assert mock.missions.mission == []

        await v.upload_mission(items)
        assert len(mock.missions.mission) == 10
        assert_same_items(await v.download_mission(), items)


# ---- a fake vehicle: one heartbeat, then only what the test says ----


class FakeVehicle(asyncio.DatagramProtocol):
    """A UDP socket that speaks as PX4 autopilot `sysid`:1 to the link's port."""

    def __init__(self, link_port: int, sysid: int = FAKE_SYSID) -> None:
        self.link_addr = (HOST, link_port)
        self.codec = MavlinkCodec(sysid, M.MAV_COMP_ID_AUTOPILOT1)
        self.transport: asyncio.DatagramTransport | None = None
        self.received: list[MavMessage] = []
        self.on_message: Callable[[MavMessage], None] | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.DatagramTransport, transport)  # not a subclass on 3.11

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        for msg in self.codec.decode(data):
            self.received.append(msg)
            if self.on_message is not None:
                self.on_message(msg)

    @property
    def mav(self) -> mavlink2.MAVLink:
        return self.codec.mav

    def send(self, msg: MavMessage, codec: MavlinkCodec | None = None) -> None:
        """Send `msg` as this vehicle, or as `codec`'s (system, component), from this socket."""
        assert self.transport is not None
        self.transport.sendto((codec or self.codec).encode(msg), self.link_addr)

    def heartbeat(self, codec: MavlinkCodec | None = None) -> None:
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        msg = self.mav.heartbeat_encode(
            M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base, Px4Mode.HOLD.custom_mode, M.MAV_STATE_STANDBY
        )
        self.send(msg, codec)

    def ack(self, command: int, result: int, codec: MavlinkCodec | None = None) -> None:
        self.send(self.mav.command_ack_encode(command, result, 0, 0, 255, 190), codec)

    def statustext(self, text: str, codec: MavlinkCodec | None = None) -> None:
        self.send(self.mav.statustext_encode(M.MAV_SEVERITY_INFO, text.encode()), codec)

    def of_type(self, kind: str) -> list[MavMessage]:
        return [m for m in self.received if m.get_type() == kind]

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()


@contextlib.asynccontextmanager
async def fake_link(**connect_kwargs: Any) -> AsyncIterator[tuple[Link, FakeVehicle, Vehicle]]:
    port = free_udp_port()
    loop = asyncio.get_running_loop()
    async with connect(f"udpin://{HOST}:{port}", **connect_kwargs) as link:
        _, fake = await loop.create_datagram_endpoint(lambda: FakeVehicle(port), local_addr=(HOST, 0))
        try:
            fake.heartbeat()
            vehicle = await link.vehicle(FAKE_SYSID, timeout_s=2.0)
            assert vehicle.state.mode == "AUTO.LOITER"
            yield link, fake, vehicle
        finally:
            fake.close()


async def settle(predicate: Callable[[], bool], timeout_s: float = 2.0) -> None:
    async with asyncio.timeout(timeout_s):
        while not predicate():
            await asyncio.sleep(0.005)


# How much later than planned a timeout may fire on a loaded machine: generous, since only
# waiting too little (a missed timeout) or forever (a lost one) is a fault; the attempt counts
# say how often it tried.
LATE_S = 2.0


def assert_waited(elapsed_s: float, planned_s: float) -> None:
    """`elapsed_s` is the planned wait: never (by more than clock granularity) shorter, and not
    far longer."""
    assert planned_s - 0.02 <= elapsed_s <= planned_s + LATE_S, (elapsed_s, planned_s)


async def test_silent_vehicle_times_out_commands_and_uploads() -> None:
    commands = CommandPolicy(ack_timeout_s=0.1, retries=2)
    missions = MissionPolicy(step_timeout_s=0.1, retries=2)
    async with fake_link(command=commands, mission=missions) as (link, fake, v):
        t0 = time.monotonic()
        with pytest.raises(CommandTimeout) as info:
            await v.arm()
        elapsed = time.monotonic() - t0
        assert info.value.command == ARM
        assert info.value.attempts == 3
        assert isinstance(info.value, BridgeError)
        assert "MAV_CMD_COMPONENT_ARM_DISARM" in str(info.value)
        assert_waited(elapsed, 3 * 0.1)  # (retries + 1) × ack_timeout_s
        await settle(lambda: len(fake.of_type("COMMAND_LONG")) >= 3)
        sent = fake.of_type("COMMAND_LONG")
        assert [m.command for m in sent] == [ARM] * 3
        assert [m.confirmation for m in sent] == [0, 1, 2]  # resends count up the confirmation

        t0 = time.monotonic()
        with pytest.raises(MissionTimeout) as minfo:
            await v.upload_mission([ReturnToLaunch()])
        elapsed = time.monotonic() - t0
        assert isinstance(minfo.value, MissionTransferError)
        assert minfo.value.code is None
        assert minfo.value.operation == "upload"
        assert "timeout" in str(minfo.value)
        assert_waited(elapsed, 3 * 0.1)
        assert len(fake.of_type("MISSION_COUNT")) == 3

        t0 = time.monotonic()
        with pytest.raises(VehicleNotFoundError) as vinfo:
            await link.vehicle(99, timeout_s=0.3)
        assert vinfo.value.system_id == 99
        assert isinstance(vinfo.value, BridgeError)
        assert_waited(time.monotonic() - t0, 0.3)
        assert [x.system_id for x in link.vehicles()] == [FAKE_SYSID]


async def test_upload_resends_on_time_even_while_mission_current_streams() -> None:
    """The upload's step timeout is a deadline: a MISSION_CURRENT stream (which also lands in
    the mission inbox) faster than the step timeout must not postpone resends forever."""
    missions = MissionPolicy(step_timeout_s=0.2, retries=2)
    async with fake_link(mission=missions) as (_, fake, v):

        async def stream_mission_current() -> None:
            while True:
                fake.send(fake.mav.mission_current_encode(0, 0, 0, 0))
                await asyncio.sleep(0.05)

        streamer = asyncio.create_task(stream_mission_current())
        try:
            t0 = time.monotonic()
            # Postponed resends would never end the upload while the stream goes on: wait_for
            # would then raise a plain TimeoutError, not MissionTimeout.
            with pytest.raises(MissionTimeout):
                await asyncio.wait_for(v.upload_mission([ReturnToLaunch()]), 0.6 + LATE_S)
            assert_waited(time.monotonic() - t0, 3 * 0.2)
            assert len(fake.of_type("MISSION_COUNT")) == 3
        finally:
            streamer.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await streamer


async def test_in_progress_ack_waits_for_the_final_result_without_resending() -> None:
    async with fake_link(command=CommandPolicy(ack_timeout_s=0.2, retries=3)) as (_, fake, v):
        loop = asyncio.get_running_loop()

        def answer(msg: MavMessage) -> None:
            if msg.get_type() == "COMMAND_LONG" and msg.command == ARM:
                fake.ack(msg.command, M.MAV_RESULT_IN_PROGRESS)
                loop.call_later(1.0, fake.ack, msg.command, M.MAV_RESULT_ACCEPTED)
            elif msg.get_type() == "COMMAND_LONG":
                fake.ack(msg.command, M.MAV_RESULT_ACCEPTED)

        fake.on_message = answer
        t0 = time.monotonic()
        ack = await v.command_long(ARM, 1.0)
        elapsed = time.monotonic() - t0
        assert ack.result == M.MAV_RESULT_ACCEPTED
        # Past (retries + 1) × ack_timeout_s = 0.8 s: it waited for the final result.
        assert_waited(elapsed, 1.0)
        # A later command on the same link, answered at once: the fake has everything the bridge
        # sent before it, so a resend of ARM would be in its log by now.
        await v.command_long(M.MAV_CMD_DO_SET_HOME, 1.0)
        assert [m.command for m in fake.of_type("COMMAND_LONG")] == [ARM, M.MAV_CMD_DO_SET_HOME]


async def test_messages_from_other_components_and_unknown_systems_are_not_routed_to_the_vehicle() -> None:
    async with fake_link(command=CommandPolicy(ack_timeout_s=0.3, retries=0)) as (link, fake, v):
        camera = MavlinkCodec(FAKE_SYSID, 100)  # another component of the same system
        stranger = MavlinkCodec(77, M.MAV_COMP_ID_AUTOPILOT1)  # a system that never heartbeated
        other_gcs = MavlinkCodec(200, 190)
        events = v.events()
        foreign_before = link.foreign_messages
        received_before = v.messages_received

        # Command acks from the wrong sender must not complete a command.
        def answer(msg: MavMessage) -> None:
            if msg.get_type() == "COMMAND_LONG":
                fake.ack(msg.command, M.MAV_RESULT_DENIED, camera)
                fake.ack(msg.command, M.MAV_RESULT_DENIED, stranger)
                fake.ack(msg.command, M.MAV_RESULT_ACCEPTED)

        fake.on_message = answer
        await v.arm()

        wrong_lat, wrong_lon = int(10.5e7), int(20.5e7)
        fake.send(
            fake.mav.heartbeat_encode(M.MAV_TYPE_CAMERA, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE),
            camera,
        )
        fake.heartbeat(camera)  # even one that looks like an autopilot's
        fake.send(fake.mav.global_position_int_encode(0, wrong_lat, wrong_lon, 0, 0, 0, 0, 0, 0), camera)
        fake.statustext("from the camera", camera)
        fake.send(fake.mav.global_position_int_encode(0, wrong_lat, wrong_lon, 0, 0, 0, 0, 0, 0), stranger)
        fake.statustext("from a stranger", stranger)
        fake.send(
            fake.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE),
            other_gcs,
        )
        foreign_sent = 2 + 7  # the two wrong acks, then seven more

        # Then the vehicle itself: a position and a text, which must arrive after all the above.
        lat, lon = int(47.1e7), int(8.2e7)
        fake.send(fake.mav.global_position_int_encode(0, lat, lon, 500_000, 20_000, 0, 0, 0, 0))
        fake.statustext("from the autopilot")
        first_text, _ = await next_event(events, EventKind.STATUSTEXT, 2.0)
        assert first_text.text == "from the autopilot"

        state = v.state
        assert state.lat_deg == pytest.approx(47.1)
        assert state.lon_deg == pytest.approx(8.2)
        assert link.foreign_messages - foreign_before == foreign_sent
        assert v.messages_received - received_before == 3  # the accepted ack, the position, the text
        assert [x.system_id for x in link.vehicles()] == [FAKE_SYSID]
        assert v.component_id == M.MAV_COMP_ID_AUTOPILOT1


async def test_a_slow_event_consumer_loses_the_oldest_events_and_the_link_keeps_working() -> None:
    async with fake_link(command=CommandPolicy(ack_timeout_s=0.3, retries=0)) as (link, fake, v):
        events = v.events(maxsize=4)  # subscribed now; never read while the burst arrives
        before = v.messages_received
        for i in range(20):
            fake.statustext(f"text {i}")
        await settle(lambda: v.messages_received - before == 20)

        assert v.events_dropped == 16
        texts = [(await asyncio.wait_for(anext(events), 1.0)).text for _ in range(4)]
        assert texts == [f"text {i}" for i in range(16, 20)]

        # The link and the stream still work.
        fake.on_message = lambda m: (
            fake.ack(m.command, M.MAV_RESULT_ACCEPTED) if m.get_type() == "COMMAND_LONG" else None
        )
        await v.arm()
        fake.statustext("after")
        after = await asyncio.wait_for(anext(events), 1.0)
        assert after.kind is EventKind.STATUSTEXT
        assert after.text == "after"
        assert v.events_dropped == 16
        assert v.state.link_up
        assert link.stats.bad_frames == 0
