"""One port per vehicle (as SITL's 14540 + i), and traffic for other systems or components ignored."""

from __future__ import annotations

import asyncio
import contextlib
import socket
import subprocess
import sys
import time

import pytest
from px4_support import HOST, ORIGIN, M, consecutive_ports, gcs
from vehicle_thread import VehicleThread

from mavlink_bridge.codec import MavlinkCodec
from mock_vehicle.px4.fleet import MockFleet
from mock_vehicle.px4.vehicle import VehicleSetup
from mock_vehicle.scenarios import VehicleSpec, generate


def systems_heard(sock: socket.socket, until: set[int], timeout_s: float) -> set[int]:
    """System ids of PX4 heartbeats on this socket until `until` were heard or the timeout passed."""
    codec = MavlinkCodec(255, 190)
    seen: set[int] = set()
    sock.settimeout(0.1)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not until <= seen:
        with contextlib.suppress(TimeoutError):
            for msg in codec.decode(sock.recv(4096)):
                if msg.get_type() == "HEARTBEAT" and msg.autopilot == M.MAV_AUTOPILOT_PX4:
                    seen.add(msg.get_srcSystem())
    return seen


async def _heard_async(sock: socket.socket, until: set[int], timeout_s: float) -> set[int]:
    return await asyncio.to_thread(systems_heard, sock, until, timeout_s)


async def test_vehicle_i_talks_to_port_plus_i_only() -> None:
    with consecutive_ports(3) as socks:
        base = socks[0].getsockname()[1]
        async with MockFleet(
            generate("baseline", 3, 0), (HOST, base), port_per_vehicle=True, speedup=10.0
        ) as f:
            heard = await asyncio.gather(*(_heard_async(s, {i + 1}, 5.0) for i, s in enumerate(socks)))
            assert [v.setup.gcs for v in f.vehicles] == [(HOST, base + i) for i in range(3)]
    assert heard == [{1}, {2}, {3}]


def test_a_fleet_refuses_ports_past_65535() -> None:
    with pytest.raises(ValueError, match="do not fit"):
        MockFleet(generate("baseline", 3, 0), (HOST, 65534), port_per_vehicle=True)


def test_commands_and_params_for_another_component_or_system_are_ignored() -> None:
    with gcs() as g:
        setup = VehicleSetup(1, "v1", VehicleSpec(), ORIGIN, gcs=(HOST, g.port))
        with VehicleThread(setup) as vt:
            g.recv("HEARTBEAT")
            camera, other_system = M.MAV_COMP_ID_CAMERA, 2
            g.mav.command_long_send(1, camera, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            g.mav.command_long_send(other_system, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            g.mav.param_set_send(1, camera, b"MIS_TAKEOFF_ALT", 33.0, M.MAV_PARAM_TYPE_REAL32)
            # Then one for the autopilot: its answer comes after the three above were handled.
            g.mav.command_long_send(
                1, 0, M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0
            )
            acks = []
            while True:
                ack = g.recv(["COMMAND_ACK", "PARAM_VALUE"])
                acks.append((ack.get_type(), getattr(ack, "command", None)))
                if ack.get_type() == "COMMAND_ACK" and ack.command == M.MAV_CMD_REQUEST_MESSAGE:
                    break
            v = vt.vehicle
            assert acks == [("COMMAND_ACK", M.MAV_CMD_REQUEST_MESSAGE)]
            assert vt.call(lambda: (v.armed, v.params["MIS_TAKEOFF_ALT"], v.counters.commands)) == (
                False,
                10.0,
                1,
            )
            vt.assert_healthy()


@pytest.mark.slow
def test_the_mock_command_takes_port_per_vehicle_and_a_mavlink_mode() -> None:
    with consecutive_ports(2) as socks:
        base = socks[0].getsockname()[1]
        cmd = [sys.executable, "-m", "scheduler.cli", "mock", "--count", "2", "--gcs", f"udp://{HOST}:{base}"]
        proc = subprocess.Popen(
            [*cmd, "--port-per-vehicle", "--mavlink-mode", "onboard"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            heard = [systems_heard(s, {i + 1}, 30.0) for i, s in enumerate(socks)]
        finally:
            proc.terminate()
            out, err = proc.communicate(timeout=10)
    assert heard == [{1}, {2}]
    assert proc.returncode == 0, err
    assert f"-> udp://{HOST}:{base + 1}" in out
    bad = subprocess.run([*cmd, "--mavlink-mode", "fast"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2
    assert "--mavlink-mode must be one of normal, onboard" in bad.stderr
