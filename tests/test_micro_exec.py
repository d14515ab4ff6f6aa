"""The micro level in the daemon: checkpoint decisions reach mock vehicles as MAVLink commands.

A stub policy serves the task it is given; its micro level plays a script. What the
vehicle received is read at the vehicle (its command handlers), not in the daemon.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import pytest

import mavlink_bridge as mb
from mock_vehicle.px4 import commands
from mock_vehicle.scenarios import generate
from policies.greedy import GreedyPolicy
from policies.interface import FleetSnapshot, MacroAction, Serve, SpeedLevel
from policies.micro import LegOutcome, MicroAction, MicroContext, level_airspeed_m_s
from scheduler.micro_exec import MicroExecutor, fleet_wind
from uavsched_testing import DaemonFactory, FleetFactory, StatusLog, submit, wait_until

SPEEDUP = 50.0
M = commands.M


class ScriptedMicro:
    def __init__(self, script: Sequence[MicroAction]) -> None:
        self.script = list(script)
        self.asked: list[MicroContext] = []

    def choose(self, ctx: MicroContext) -> MicroAction:
        self.asked.append(ctx)
        return self.script[min(len(self.asked), len(self.script)) - 1]

    def leg_ended(self, vehicle: int, time_s: float, outcome: LegOutcome) -> None:
        return None


class ServeFirst:
    """Every free vehicle takes the first task nobody holds; legs flown by `micro`."""

    name = "serve-first"

    def __init__(self, micro: ScriptedMicro) -> None:
        self.micro = micro

    def reset(self, seed: int) -> None:
        return None

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        open_tasks = [t for t in snapshot.tasks if t.assigned_to is None]
        return {v.id: Serve(open_tasks[0].id) for v in snapshot.free_vehicles[:1] if open_tasks}


def record_commands(monkeypatch: pytest.MonkeyPatch) -> list[tuple[int, tuple[float, ...]]]:
    """(command, params) of every DO_CHANGE_SPEED and DO_SET_MODE a mock vehicle carries out."""
    seen: list[tuple[int, tuple[float, ...]]] = []
    for cmd in (M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_CMD_DO_SET_MODE):
        inner = commands._HANDLERS[cmd]

        def recording(
            v: Any, a: commands.CommandArgs, follow: Any, inner: Any = inner, cmd: int = cmd
        ) -> int:
            result = int(inner(v, a, follow))
            if result == M.MAV_RESULT_ACCEPTED:
                seen.append((cmd, a.params))
            return result

        monkeypatch.setitem(commands._HANDLERS, cmd, recording)
    return seen


async def test_checkpoint_decisions_reach_the_vehicle_as_speed_commands_and_a_pause(
    monkeypatch: pytest.MonkeyPatch,
    mock_fleet_factory: FleetFactory,
    uavsched_daemon_factory: DaemonFactory,
    status_log: StatusLog,
) -> None:
    seen = record_commands(monkeypatch)
    scenario = generate("baseline", 1, 0)  # the vehicle at (2000, 2000), nearly no wind
    fleet = await mock_fleet_factory(scenario=scenario, seed=0, speedup=SPEEDUP)
    micro = ScriptedMicro([MicroAction.ECO, MicroAction.HOVER, MicroAction.FAST, MicroAction.CRUISE])
    daemon = await uavsched_daemon_factory(fleet, policy=ServeFirst(micro))
    assert daemon.micro_exec is not None
    # 1950 m north: checkpoints at ~1950 (eco), ~1450 (hover, then fast), ~950 (cruise), ~450 m.
    answer = await submit(daemon, fleet.task("t1", 2000.0, 3950.0, deadline_in_s=2000, service_s=5))
    assert answer.state == "accepted"
    await status_log.wait_terminal(["t1"], timeout_s=30.0)
    assert status_log.last("t1") == "completed"

    stats = daemon.micro_exec.stats
    assert stats.decisions["eco"] == 1
    assert stats.decisions["hover"] == 1
    assert stats.decisions["fast"] == 1
    assert stats.decisions["cruise"] >= 1
    assert stats.speed_commands == {"eco": 1, "cruise": 1, "fast": 1}
    assert stats.pauses == 1
    first = micro.asked[0]
    # Asked once up at the leg's altitude (positions every 20 ms wall: 1 s, 15 m, of mission time).
    assert first.remaining_m == pytest.approx(1950.0, abs=60.0)
    assert [c.hovers_on_leg for c in micro.asked[:3]] == [0, 0, 1]
    # Asked again where it paused, not 500 m on: the pause holds it (a loaded machine lets it
    # coast up to a few telemetry steps, 15 m each, before the Hold lands).
    assert micro.asked[2].remaining_m == pytest.approx(micro.asked[1].remaining_m, abs=100.0)

    spec = scenario.fleet.spec
    speeds = [p[1] for cmd, p in seen if cmd == M.MAV_CMD_DO_CHANGE_SPEED]
    eco = level_airspeed_m_s(SpeedLevel.ECO, first.track_east, first.track_north, 0.0, 0.0, spec)
    assert speeds == pytest.approx([eco, spec.max_airspeed_m_s, spec.cruise_airspeed_m_s], abs=0.5)
    assert all(p[0] == 0.0 for cmd, p in seen if cmd == M.MAV_CMD_DO_CHANGE_SPEED)  # airspeed
    # The pause: PX4 Hold (4/3) between the eco and the fast command, then the mission again (4/4).
    order = [
        ("speed", p[1]) if cmd == M.MAV_CMD_DO_CHANGE_SPEED else ("mode", (p[1], p[2])) for cmd, p in seen
    ]
    i_eco = order.index(("speed", speeds[0]))
    i_fast = order.index(("speed", speeds[1]))
    modes = [x[1] for x in order[i_eco:i_fast] if x[0] == "mode"]
    assert modes == [(4.0, 3.0), (4.0, 4.0)]


async def test_divert_releases_the_task_and_flies_to_the_nearest_station(
    mock_fleet_factory: FleetFactory, uavsched_daemon_factory: DaemonFactory, status_log: StatusLog
) -> None:
    scenario = generate("baseline", 1, 0)
    fleet = await mock_fleet_factory(scenario=scenario, seed=0, speedup=SPEEDUP)
    micro = ScriptedMicro([MicroAction.CRUISE, MicroAction.CRUISE, MicroAction.DIVERT, MicroAction.ECO])
    daemon = await uavsched_daemon_factory(fleet, policy=ServeFirst(micro))
    assert daemon.micro_exec is not None
    # Towards st1 (3190, 1079): the divert at the third checkpoint, ~1 km along, is nearest st1.
    await submit(daemon, fleet.task("t1", 3700.0, 650.0, deadline_in_s=3000, service_s=5))
    tv = daemon.vehicles["uav0"]
    await status_log.wait_for(lambda: len(status_log.states("t1")) >= 3, 20.0, what="t1 released")
    assert status_log.states("t1")[:3] == ["accepted", "assigned", "accepted"]
    await wait_until(lambda: tv.job is not None and tv.job.kind == "charge", 5.0, what="a charge job")
    assert tv.job is not None
    at = micro.asked[2]  # where the divert was decided
    where = (3700.0 - at.track_east * at.remaining_m, 650.0 - at.track_north * at.remaining_m)
    nearest = min(scenario.stations, key=lambda st: math.hypot(st.east_m - where[0], st.north_m - where[1]))
    assert tv.job.station_id == nearest.id == "st1"
    assert tv.job.target_soc == pytest.approx(0.85)
    assert daemon.micro_exec.stats.diverts == 1
    # The charge leg is followed too: the eco choice reaches the vehicle as it flies there.
    stats = daemon.micro_exec.stats
    await wait_until(lambda: stats.speed_commands["eco"] == 1, 10.0, what="the charge leg's speed command")
    assert micro.asked[-1].on_charge_leg
    spec = scenario.fleet.spec
    mock = fleet.vehicles[0]
    eco = level_airspeed_m_s(SpeedLevel.ECO, 1.0, 0.0, 0.0, 0.0, spec)  # no wind: any track
    await wait_until(lambda: abs(mock.speed_m_s - eco) < 0.5, 5.0, what="the eco airspeed on the vehicle")


def test_fleet_wind_averages_the_estimates_it_has() -> None:
    states = [
        mb.VehicleState(1, wind_east_m_s=2.0, wind_north_m_s=-1.0, wind_var_horiz_m2_s2=0.25),
        mb.VehicleState(2, wind_east_m_s=4.0, wind_north_m_s=1.0, wind_var_horiz_m2_s2=0.25),
        mb.VehicleState(3),  # no estimate yet
        None,
    ]
    east, north, gust = fleet_wind(states)
    assert (east, north, gust) == pytest.approx((3.0, 0.0, 0.5))
    assert fleet_wind([mb.VehicleState(1)]) == (0.0, 0.0, 0.0)
    assert not math.isnan(sum(fleet_wind([])))


def test_no_executor_without_a_micro_level() -> None:
    class Plain:
        policy = GreedyPolicy()

    assert MicroExecutor.for_daemon(Plain()) is None  # type: ignore[arg-type]
