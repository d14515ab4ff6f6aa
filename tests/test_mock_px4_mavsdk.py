"""MAVSDK (4.x, native) reads the mock's telemetry and sets the parameters SITL scripts set."""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator, Callable
from typing import TypeVar

import pytest

pytest.importorskip("mavsdk.asyncio", reason="mavsdk 4.x is in the test extras")

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, System  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.calibration import CalibrationAsync, CalibrationResult  # noqa: E402
from mavsdk.asyncio.plugins.info import InfoAsync, InfoError  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync, ParamError  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402
from px4_support import consecutive_ports, free_udp_port  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from mock_vehicle.px4.fleet import MockFleet  # noqa: E402
from mock_vehicle.px4.params import px4_param_specs  # noqa: E402
from mock_vehicle.px4.streams import StreamMode, hardware_uid  # noqa: E402
from mock_vehicle.scenarios import generate  # noqa: E402

T = TypeVar("T")
TIMEOUT_S = 10.0


async def first(
    stream: AsyncIterator[T], timeout_s: float = TIMEOUT_S, pred: Callable[[T], bool] = lambda _: True
) -> T:
    async def scan() -> T:
        async for item in stream:
            if pred(item):
                return item
        raise AssertionError("stream ended")

    return await asyncio.wait_for(scan(), timeout_s)


class Session:
    """A MAVSDK ground station listening on a free port, and a one-vehicle fleet sending to it."""

    def __init__(self, mode: StreamMode) -> None:
        self.port = free_udp_port()
        self.mode = mode
        self.drone = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        self.fleet = MockFleet(
            generate("baseline", 1, 0), ("127.0.0.1", self.port), speedup=20.0, stream_mode=mode
        )

    async def __aenter__(self) -> System:
        await self.drone.__aenter__()
        await self.drone.add_any_connection(f"udpin://127.0.0.1:{self.port}")
        await self.fleet.start()
        system = await self.drone.first_autopilot(TIMEOUT_S)
        assert system is not None
        return system

    async def __aexit__(self, *exc: object) -> None:
        await self.fleet.stop()
        await self.drone.__aexit__(None, None, None)


async def test_home_local_position_attitude_pressure_and_heading_yield_unrequested() -> None:
    async with Session(StreamMode.NORMAL) as system:
        t = TelemetryAsync(system)
        home = await first(t.subscribe_home())  # MAVSDK's goto.py waits on this
        assert home.latitude_deg == pytest.approx(47.397742, abs=1e-4)
        assert home.absolute_altitude_m == pytest.approx(488.0, abs=0.5)
        pv = await first(t.subscribe_position_velocity_ned())
        assert math.hypot(pv.position.north_m, pv.position.east_m) < 1.0  # at its boot point
        q = await first(t.subscribe_attitude_quaternion())
        assert math.hypot(q.w, q.x, q.y, q.z) == pytest.approx(1.0, abs=1e-4)
        pressure = await first(t.subscribe_scaled_pressure())
        assert 940.0 < pressure.absolute_pressure_hpa < 970.0
        heading = await first(t.subscribe_heading())
        assert math.isfinite(heading.heading_deg)  # still on the ground, and still known


async def test_odometry_and_imu_on_request_on_a_gcs_link() -> None:
    async with Session(StreamMode.NORMAL) as system:
        t = TelemetryAsync(system)
        await t.set_rate_odometry(5.0)  # PX4 streams these on its onboard links only
        await t.set_rate_imu(5.0)
        odo = await first(t.subscribe_odometry())
        assert math.hypot(odo.position_body.x_m, odo.position_body.y_m) < 1.0
        imu = await first(t.subscribe_imu())
        assert imu.acceleration_frd.down_m_s2 == pytest.approx(-9.81, abs=0.05)


async def test_odometry_and_imu_unrequested_on_an_onboard_link() -> None:
    async with Session(StreamMode.ONBOARD) as system:
        t = TelemetryAsync(system)
        await first(t.subscribe_odometry())
        await first(t.subscribe_imu())


async def test_the_parameters_sitl_scripts_set_are_there_with_their_px4_types() -> None:
    async with Session(StreamMode.NORMAL) as system:
        param = ParamAsync(system)
        for name, value in (
            ("NAV_DLL_ACT", 2),
            ("COM_RCL_EXCEPT", 4),
            ("COM_RC_IN_MODE", 1),
            ("COM_ARM_WO_GPS", 0),
        ):
            await asyncio.wait_for(param.set_param_int(name, value), TIMEOUT_S)
            assert await asyncio.wait_for(param.get_param_int(name), TIMEOUT_S) == value
        await asyncio.wait_for(param.set_param_float("MPC_XY_CRUISE", 8.0), TIMEOUT_S)
        assert await asyncio.wait_for(param.get_param_float("MIS_TAKEOFF_ALT"), TIMEOUT_S) == pytest.approx(
            10.0
        )


async def test_get_all_params_returns_pxs_full_set_with_the_profiles_values() -> None:
    """MAVSDK-Python's all_params.py: `param.get_all_params()` lists every parameter."""
    specs = {s.name: s for s in px4_param_specs()}
    async with Session(StreamMode.NORMAL) as system:
        everything = await asyncio.wait_for(ParamAsync(system).get_all_params(), TIMEOUT_S)
    floats = {p.name: p.value for p in everything.float_params}
    ints = {p.name: p.value for p in everything.int_params}
    assert set(floats) | set(ints) == set(specs)
    assert all(specs[n].param_type == mavlink2.MAV_PARAM_TYPE_INT32 for n in ints)
    assert floats["MPC_XY_CRUISE"] == pytest.approx(15.0)  # the baseline vehicle's cruise speed
    assert floats["MPC_XY_ERR_MAX"] == pytest.approx(specs["MPC_XY_ERR_MAX"].default)  # PX4's own
    assert ints["COM_RC_IN_MODE"] == specs["COM_RC_IN_MODE"].default


async def test_an_unknown_parameter_is_an_error_at_once_not_a_timeout() -> None:
    async with Session(StreamMode.NORMAL) as system:
        param = ParamAsync(system)
        loop = asyncio.get_running_loop()
        started = loop.time()
        with pytest.raises(ParamError, match="DOES_NOT_EXIST"):
            await asyncio.wait_for(param.get_param_float("NO_SUCH_PARAM"), TIMEOUT_S)
        assert loop.time() - started < 2.0


async def test_calibration_py_gyro_step_runs_to_success_with_progress() -> None:
    """MAVSDK-Python's examples/calibration.py, its gyro step: NEXT with progress, then SUCCESS."""
    async with Session(StreamMode.NORMAL) as system:
        progress: list[float] = []

        async def calibrate() -> CalibrationResult:
            async for result, data in CalibrationAsync(system).calibrate_gyro():
                if data.has_progress:
                    progress.append(data.progress)
                if result == CalibrationResult.SUCCESS:
                    return result
            raise AssertionError("the calibration ended without SUCCESS")

        assert await asyncio.wait_for(calibrate(), TIMEOUT_S) == CalibrationResult.SUCCESS
    assert progress[0] == 0.0  # "[cal] calibration started"
    assert progress == sorted(progress)
    assert progress[-1] == pytest.approx(1.0)  # "[cal] progress <100>", as a fraction


async def test_hardware_uid_is_the_vehicles_own_and_not_zero() -> None:
    async with Session(StreamMode.NORMAL) as system:
        info = InfoAsync(system)

        async def identification() -> str:
            while True:  # MAVSDK answers once AUTOPILOT_VERSION has arrived
                try:
                    return str((await info.get_identification()).hardware_uid)
                except InfoError:
                    await asyncio.sleep(0.1)

        uid = await asyncio.wait_for(identification(), TIMEOUT_S)
    assert uid.strip("0") != ""
    assert uid == bytes(hardware_uid(1)).hex()  # uid2, as MAVSDK prints it


async def test_one_mavsdk_per_vehicle_drives_each_with_port_per_vehicle() -> None:
    with consecutive_ports(2) as socks:
        base = socks[0].getsockname()[1]  # two free ports, released for MAVSDK to bind
    drones = [
        Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) for _ in range(2)
    ]
    fleet = MockFleet(generate("baseline", 2, 0), ("127.0.0.1", base), speedup=20.0, port_per_vehicle=True)
    for i, drone in enumerate(drones):
        await drone.__aenter__()
        await drone.add_any_connection(f"udpin://127.0.0.1:{base + i}")
    try:
        async with fleet:
            for i, drone in enumerate(drones):
                system = await drone.first_autopilot(TIMEOUT_S)
                assert system is not None
                await first(TelemetryAsync(system).subscribe_health(), pred=lambda h: h.is_armable)
                await asyncio.wait_for(ActionAsync(system).arm(), TIMEOUT_S)
                assert fleet.vehicles[i].armed
            assert all(v.armed for v in fleet.vehicles)
    finally:
        for drone in drones:
            await drone.__aexit__(None, None, None)
