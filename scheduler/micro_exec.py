"""The micro level in the daemon: legs flown checkpoint by checkpoint, as in the simulators.

When the policy has a micro level (`policy.micro`, a `MicroHook`: the trained
AH-SMDP policy), every job's leg — to a task, or to a station to charge — is
followed from the moment the vehicle is up at the leg's altitude on our
mission. At each checkpoint (`policies.micro.CHECKPOINT_M`, 500 m of the
leg, as in training; none once 750 m or less are left, so the last stretch
is flown in one piece) the daemon builds the `MicroContext` from telemetry
with `policies.micro.micro_context` — the function the simulators use —
asks the micro level, and acts:

- eco / cruise / fast: `MAV_CMD_DO_CHANGE_SPEED` to that level's airspeed
  on this track in the vehicle's wind estimate (`level_airspeed_m_s`, the
  simulators' function); sent only when it differs from the last one sent;
- hover: pause the mission (PX4 Hold), `MICRO_HOVER_S` mission seconds, continue
  it (AUTO.MISSION), then ask again where it stands (at most
  `MAX_HOVERS_PER_LEG` in a row, as the world allows);
- divert (on a task leg): the task goes back to the pool and the vehicle
  flies to the nearest station to charge to `DIVERT_CHARGE_TARGET_SOC`, as
  `FleetWorld._divert_to_charge` does; the charge leg is followed in turn.

Wind: the vehicle's own estimate (WIND_COV, `VehicleState.wind_*`), else the
fleet's mean one, else none; `fleet_wind` gives the fleet's mean (and gust
spread) for the snapshot. A policy without a micro level (greedy) gets no
executor: its legs keep the speeds of their missions.

The follower of a job is a task of its own beside the job; it stops when the
job ends or changes, the link drops, or the vehicle leaves our mission. Each
vehicle is asked once for GLOBAL_POSITION_INT at `POSITION_RATE_HZ`: a
checkpoint is found by position, or by the time 500 m take at the commanded
speed, whichever comes first.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink2

import mavlink_bridge as mb
from mock_vehicle.physics.leg import track_ground_speed_m_s
from policies.interface import SpeedLevel
from policies.micro import (
    CHECKPOINT_M,
    DIVERT_CHARGE_TARGET_SOC,
    MAX_HOVERS_PER_LEG,
    MICRO_HOVER_S,
    CountingMicro,
    MicroAction,
    MicroContext,
    MicroHook,
    level_airspeed_m_s,
    micro_context,
    speed_level,
)
from scheduler.records import CRUISE_ALT_M, Job, TrackedVehicle

if TYPE_CHECKING:
    from scheduler.host import DaemonHost

log = logging.getLogger(__name__)

# Mission items' altitude is kept within this of the target on the way (PX4 climbs first).
ALTITUDE_TOLERANCE_M = 2.0
# A speed command differing less than this from the last one is not sent again.
SPEED_RESEND_M_S = 0.2
# Closer than this to the target the leg is over (the daemon's NEAR_M).
ARRIVED_M = 8.0
STILL_GROUND_SPEED_M_S = 0.5
# Positions are asked for at this rate (PX4 streams 5 Hz on a GCS link): a checkpoint is found
# by position, and at a time scale of 100 five reports a wall second are 300 m apart.
POSITION_RATE_HZ = 20.0


@dataclass(frozen=True)
class Leg:
    """Where a job's vehicle is going, and for which task (NaN times on a charge leg)."""

    vehicle: int
    target_east_m: float
    target_north_m: float
    alt_m: float
    on_charge_leg: bool
    release_s: float = math.nan
    deadline_s: float = math.nan
    service_s: float = 0.0


@dataclass
class MicroStats:
    """What the micro level decided at checkpoints and what went to the vehicles."""

    decisions: dict[str, int] = field(default_factory=lambda: {a.name.lower(): 0 for a in MicroAction})
    speed_commands: dict[str, int] = field(default_factory=lambda: {lv.value: 0 for lv in SpeedLevel})
    pauses: int = 0
    diverts: int = 0
    command_failures: int = 0

    def snapshot(self) -> MicroStats:
        """A copy that no follower updates any more."""
        return MicroStats(
            dict(self.decisions), dict(self.speed_commands), self.pauses, self.diverts, self.command_failures
        )

    def as_dict(self) -> dict[str, object]:
        return {
            "decisions": dict(self.decisions),
            "speed_commands": dict(self.speed_commands),
            "pauses": self.pauses,
            "diverts": self.diverts,
            "command_failures": self.command_failures,
        }


def fleet_wind(states: Iterable[mb.VehicleState | None]) -> tuple[float, float, float]:
    """The fleet's mean wind estimate (east, north, m/s) and gust spread (m/s): 0 where none."""
    known = [
        s
        for s in states
        if s is not None and math.isfinite(s.wind_east_m_s) and math.isfinite(s.wind_north_m_s)
    ]
    if not known:
        return 0.0, 0.0, 0.0
    east = sum(s.wind_east_m_s for s in known) / len(known)
    north = sum(s.wind_north_m_s for s in known) / len(known)
    variances = [s.wind_var_horiz_m2_s2 for s in known if math.isfinite(s.wind_var_horiz_m2_s2)]
    gust = math.sqrt(sum(variances) / len(variances)) if variances else 0.0
    return east, north, gust


class MicroExecutor:
    """Follows every job's leg for the daemon and carries out the micro level's choices."""

    def __init__(self, daemon: DaemonHost, micro: MicroHook) -> None:
        self.daemon = daemon
        self.micro = CountingMicro(micro)
        self.stats = MicroStats(decisions=self.micro.counts)
        self._index = {vid: i for i, vid in enumerate(daemon.vehicles)}
        self._fast_position: set[str] = set()  # vehicles asked for POSITION_RATE_HZ

    @classmethod
    def for_daemon(cls, daemon: DaemonHost) -> MicroExecutor | None:
        """An executor if the daemon's policy has a micro level, else None."""
        micro: MicroHook | None = getattr(daemon.policy, "micro", None)
        return cls(daemon, micro) if micro is not None else None

    def follow(self, tv: TrackedVehicle, job: Job) -> None:
        """Start following `job`'s leg (called when the daemon starts the job)."""
        leg = self._leg(tv, job)
        if leg is not None and tv.vehicle is not None:
            self.daemon.spawn(self._follow(tv, tv.vehicle, job, leg), f"micro-{tv.id}")

    def _leg(self, tv: TrackedVehicle, job: Job) -> Leg | None:
        d = self.daemon
        index = self._index.get(tv.id, 0)
        if job.kind == "charge":
            station = d.stations.get(job.station_id or "")
            if station is None:
                return None

            return Leg(index, station[1], station[2], CRUISE_ALT_M, on_charge_leg=True)
        task = d.get_task(job.task_id or "")
        if task is None:
            return None
        return Leg(
            index,
            task.east_m,
            task.north_m,
            task.alt_m,
            False,
            task.release_s,
            task.deadline_s,
            task.service_s,
        )

    # ---- the follower ----

    async def _follow(self, tv: TrackedVehicle, v: mb.Vehicle, job: Job, leg: Leg) -> None:
        def gone(s: mb.VehicleState) -> bool:
            return tv.job is not job or not s.link_up

        try:
            if tv.id not in self._fast_position:
                self._fast_position.add(tv.id)
                await v.set_message_interval(mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, POSITION_RATE_HZ)
            started = await self._wait(
                v, lambda s: gone(s) or self._under_way(s, leg), self._leg_timeout_wall_s(leg)
            )
            if not started or gone(v.state):
                return
            await self._fly(tv, v, job, leg, gone)
        except mb.BridgeError as err:
            self.stats.command_failures += 1
            log.warning("vehicle %s: micro level command failed: %s", tv.id, err)

    async def _fly(
        self, tv: TrackedVehicle, v: mb.Vehicle, job: Job, leg: Leg, gone: Callable[[mb.VehicleState], bool]
    ) -> None:
        """Checkpoint after checkpoint until the leg's last stretch, a divert, or the job's end."""
        hovers = 0
        last_airspeed: float | None = None
        while True:
            ctx = self._context(v.state, leg, hovers)
            if ctx is None or ctx.remaining_m <= ARRIVED_M:
                return
            action = self.micro.choose(ctx)
            log.debug(
                "vehicle %s: checkpoint %.0f m before the target: %s", tv.id, ctx.remaining_m, action.name
            )
            if action is MicroAction.DIVERT and not leg.on_charge_leg:
                self._divert(tv, job, v.state)
                return
            if action is MicroAction.HOVER and hovers < MAX_HOVERS_PER_LEG:
                hovers += 1
                if not await self._hover(v, gone):
                    return
                last_airspeed = None  # a mode change may reset PX4's mission speed: say it again
                continue
            hovers = 0
            level = speed_level(action)
            airspeed = self._airspeed(level, ctx)
            if last_airspeed is None or abs(airspeed - last_airspeed) > SPEED_RESEND_M_S:
                await v.set_speed_m_s(airspeed, airspeed=True)
                self.stats.speed_commands[level.value] += 1
                last_airspeed = airspeed
            if ctx.remaining_m <= CHECKPOINT_M * 1.5:
                return  # the rest in one piece, as in the world
            if not await self._next_checkpoint(v, leg, ctx, airspeed, gone):
                return

    def _context(self, s: mb.VehicleState, leg: Leg, hovers: int) -> MicroContext | None:
        if math.isnan(s.lat_deg) or math.isnan(s.battery_remaining_pct):
            return None
        d = self.daemon
        east, north = d.config.to_local(s.lat_deg, s.lon_deg)
        we, wn = self._wind(s)
        return micro_context(
            vehicle=leg.vehicle,
            time_s=d.mission_now(),
            east_m=east,
            north_m=north,
            target_east_m=leg.target_east_m,
            target_north_m=leg.target_north_m,
            soc=s.battery_remaining_pct / 100.0,
            wind_east_m_s=we,
            wind_north_m_s=wn,
            spec=d.config.vehicle_spec,
            on_charge_leg=leg.on_charge_leg,
            release_s=leg.release_s,
            deadline_s=leg.deadline_s,
            service_s=leg.service_s,
            hovers_on_leg=hovers,
        )

    def _wind(self, s: mb.VehicleState) -> tuple[float, float]:
        if math.isfinite(s.wind_east_m_s) and math.isfinite(s.wind_north_m_s):
            return s.wind_east_m_s, s.wind_north_m_s
        east, north, _ = fleet_wind(tv.state for tv in self.daemon.vehicles.values())
        return east, north

    def _airspeed(self, level: SpeedLevel, ctx: MicroContext) -> float:
        spec = self.daemon.config.vehicle_spec
        ue, un = ctx.track_east, ctx.track_north
        we, wn = ctx.wind_east_m_s, ctx.wind_north_m_s
        airspeed = level_airspeed_m_s(level, ue, un, we, wn, spec)
        if track_ground_speed_m_s(ue, un, airspeed, we, wn) <= 0.0:
            return spec.max_airspeed_m_s  # the world keeps a flyable speed; full speed is one
        return airspeed

    async def _hover(self, v: mb.Vehicle, gone: Callable[[mb.VehicleState], bool]) -> bool:
        """Pause the mission where it is, wait MICRO_HOVER_S mission seconds, continue it.
        False if the job ended meanwhile (then the mission is left as the daemon left it)."""
        await v.hold()
        self.stats.pauses += 1
        await asyncio.sleep(self.daemon.wall_seconds(MICRO_HOVER_S))
        if gone(v.state):
            return False
        await v.set_mode("AUTO.MISSION")
        return True

    async def _next_checkpoint(
        self,
        v: mb.Vehicle,
        leg: Leg,
        ctx: MicroContext,
        airspeed: float,
        gone: Callable[[mb.VehicleState], bool],
    ) -> bool:
        """Wait until the vehicle has flown CHECKPOINT_M further (by its position, or by the time
        that takes at the commanded speed: positions come a few times a wall second, which at a
        high time scale is hundreds of metres); False if the leg ended otherwise."""
        start = (
            leg.target_east_m - ctx.track_east * ctx.remaining_m,
            leg.target_north_m - ctx.track_north * ctx.remaining_m,
        )
        ground = track_ground_speed_m_s(
            ctx.track_east, ctx.track_north, airspeed, ctx.wind_east_m_s, ctx.wind_north_m_s
        )
        expected_wall_s = self.daemon.wall_seconds(CHECKPOINT_M / max(ground, STILL_GROUND_SPEED_M_S))
        to_local = self.daemon.config.to_local

        def moved_on(s: mb.VehicleState) -> bool:
            if math.isnan(s.lat_deg):
                return False
            e, n = to_local(s.lat_deg, s.lon_deg)
            return math.hypot(e - start[0], n - start[1]) >= CHECKPOINT_M

        await self._wait(v, lambda s: gone(s) or not self._on_mission(s) or moved_on(s), expected_wall_s)
        s = v.state
        return not gone(s) and self._on_mission(s)

    # ---- divert ----

    def _divert(self, tv: TrackedVehicle, job: Job, s: mb.VehicleState) -> None:
        """Release the task and send the vehicle to the nearest station to charge (the world's rule)."""
        d = self.daemon
        east, north = d.config.to_local(s.lat_deg, s.lon_deg)
        station_id = min(
            d.stations, key=lambda sid: math.hypot(d.stations[sid][1] - east, d.stations[sid][2] - north)
        )
        self.stats.diverts += 1
        log.info("vehicle %s: micro level diverts it to charge on %s", tv.id, station_id)
        d.cancel_job(tv, release_reason="the micro level diverted the vehicle to charge")
        charge = replace(
            job,
            kind="charge",
            task_id=None,
            station_id=station_id,
            target_soc=DIVERT_CHARGE_TARGET_SOC,
            task=None,
        )
        d.start_job(tv, charge)
        d.decision(tv, "charge", None, station_id, "micro: divert to charge")

    # ---- helpers ----

    @staticmethod
    def _on_mission(s: mb.VehicleState) -> bool:
        # A mission finished before this job's was uploaded is not the leg (PX4 stays in
        # AUTO.MISSION after the last item; the upload's MISSION_CURRENT ends "complete").
        return s.in_air and s.mode == "AUTO.MISSION" and s.mission_state != mavlink2.MISSION_STATE_COMPLETE

    def _under_way(self, s: mb.VehicleState, leg: Leg) -> bool:
        """Up at the leg's altitude, flying our mission: where the world's cruise step begins."""
        return (
            self._on_mission(s)
            and not math.isnan(s.rel_alt_m)
            and s.rel_alt_m >= leg.alt_m - ALTITUDE_TOLERANCE_M
        )

    def _leg_timeout_wall_s(self, leg: Leg) -> float:
        d = self.daemon
        if leg.on_charge_leg or not math.isfinite(leg.deadline_s):
            return d.wall_seconds(3600.0)
        return max(d.wall_seconds(leg.deadline_s - d.mission_now()), 0.1)

    @staticmethod
    async def _wait(v: mb.Vehicle, predicate: Callable[[mb.VehicleState], bool], timeout_s: float) -> bool:
        """Wait for `predicate`; False when `timeout_s` passed first."""
        try:
            await v.wait_until(predicate, timeout_s)
        except TimeoutError:
            return False
        return True
