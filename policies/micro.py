"""The micro level's vocabulary: what a vehicle may do between checkpoints of a leg.

A leg (toward a task or a charging station) is cut into checkpoints every
`checkpoint_m` metres. At each checkpoint the world asks a `MicroHook` for one
`MicroAction`, which lasts until the next checkpoint (speed levels), for
`hover_s` (hover), or ends the leg (divert to charge). The world runs without
a hook too: then legs are flown in one piece at the speed the macro action named.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum, StrEnum
from typing import Protocol

import numpy as np

from mock_vehicle.physics.leg import eco_airspeed_m_s, track_ground_speed_m_s
from mock_vehicle.scenarios.model import VehicleSpec
from policies.interface import FleetSnapshot, Float32Array, MacroAction, Serve, SpeedLevel

CHECKPOINT_M = 500.0
MICRO_HOVER_S = 10.0
# A hover is a short pause: at most this many in a row on one leg, then the mask closes it.
MAX_HOVERS_PER_LEG = 2
# A diverted vehicle charges to just past the CC–CV knee, as the macro level's Charge does.
DIVERT_CHARGE_TARGET_SOC = 0.85
# Scales that bring the micro features to O(1); the area of every built-in scenario is 4 km.
DISTANCE_SCALE_M = 4000.0
TIME_SCALE_S = 600.0
WIND_SCALE_M_S = 10.0


class MicroAction(IntEnum):
    ECO = 0
    CRUISE = 1
    FAST = 2
    HOVER = 3
    DIVERT = 4


N_MICRO_ACTIONS = len(MicroAction)


def speed_level(action: MicroAction) -> SpeedLevel:
    """The airspeed a speed action flies (cruise for anything else)."""
    if action is MicroAction.ECO:
        return SpeedLevel.ECO
    if action is MicroAction.FAST:
        return SpeedLevel.FAST
    return SpeedLevel.CRUISE


def level_airspeed_m_s(
    level: SpeedLevel,
    track_east: float,
    track_north: float,
    wind_east_m_s: float,
    wind_north_m_s: float,
    spec: VehicleSpec,
) -> float:
    """The airspeed a speed level flies on a track (eco: the best range for the wind on it)."""
    if level is SpeedLevel.CRUISE:
        return spec.cruise_airspeed_m_s
    if level is SpeedLevel.FAST:
        return spec.max_airspeed_m_s
    return eco_airspeed_m_s(
        (track_east, track_north), (wind_east_m_s, wind_north_m_s), spec.max_airspeed_m_s, spec.rotorcraft
    )  # fmt: skip


class LegOutcome(StrEnum):
    ARRIVED_TASK = "arrived_task"
    ARRIVED_STATION = "arrived_station"
    DIVERTED = "diverted"
    ABORTED = "aborted"
    LOST = "lost"


@dataclass(frozen=True, slots=True)
class MicroContext:
    """What a vehicle knows at a checkpoint (all local: no other vehicle appears)."""

    vehicle: int
    time_s: float
    remaining_m: float
    track_east: float  # unit vector of the track
    track_north: float
    soc: float
    on_charge_leg: bool
    wind_east_m_s: float
    wind_north_m_s: float
    cruise_ground_speed_m_s: float
    fast_ground_speed_m_s: float
    # The task the leg leads to (nan on a charge leg).
    release_s: float = math.nan
    deadline_s: float = math.nan
    service_s: float = 0.0
    hovers_on_leg: int = 0

    @property
    def rho_time(self) -> float:
        """ρ_time = t_elapsed / T_deadline of the paper: the used fraction of the task's window."""
        if self.on_charge_leg or not math.isfinite(self.deadline_s):
            return 0.0
        window = max(self.deadline_s - self.release_s, 1e-6)
        return min(max((self.time_s - self.release_s) / window, 0.0), 1.5)

    def slack_s(self, ground_speed_m_s: float) -> float:
        """Time to spare at the deadline flying the rest at `ground_speed_m_s` (inf on a charge leg)."""
        if self.on_charge_leg or not math.isfinite(self.deadline_s):
            return math.inf
        if ground_speed_m_s <= 0.0:
            return -math.inf
        return self.deadline_s - self.time_s - self.remaining_m / ground_speed_m_s - self.service_s


def micro_context(
    *,
    vehicle: int,
    time_s: float,
    east_m: float,
    north_m: float,
    target_east_m: float,
    target_north_m: float,
    soc: float,
    wind_east_m_s: float,
    wind_north_m_s: float,
    spec: VehicleSpec,
    on_charge_leg: bool,
    release_s: float = math.nan,
    deadline_s: float = math.nan,
    service_s: float = 0.0,
    hovers_on_leg: int = 0,
) -> MicroContext | None:
    """What a vehicle at (east, north) on its way to the target knows at a checkpoint: the one
    way to build it, for the simulators and the daemon alike (the daemon from telemetry). None
    when it is at the target already."""
    de, dn = target_east_m - east_m, target_north_m - north_m
    dist = math.hypot(de, dn)
    if dist < 1e-6:
        return None
    ue, un = de / dist, dn / dist
    return MicroContext(
        vehicle=vehicle,
        time_s=time_s,
        remaining_m=dist,
        track_east=ue,
        track_north=un,
        soc=soc,
        on_charge_leg=on_charge_leg,
        wind_east_m_s=wind_east_m_s,
        wind_north_m_s=wind_north_m_s,
        cruise_ground_speed_m_s=track_ground_speed_m_s(
            ue, un, spec.cruise_airspeed_m_s, wind_east_m_s, wind_north_m_s
        ),
        fast_ground_speed_m_s=track_ground_speed_m_s(
            ue, un, spec.max_airspeed_m_s, wind_east_m_s, wind_north_m_s
        ),
        release_s=release_s,
        deadline_s=deadline_s,
        service_s=service_s,
        hovers_on_leg=hovers_on_leg,
    )


MICRO_OBS_DIM = 9


def micro_features(ctx: MicroContext) -> Float32Array:
    """The local state of the paper's micro SMDP: distance, energy, wind, urgency."""
    head = ctx.wind_east_m_s * ctx.track_east + ctx.wind_north_m_s * ctx.track_north
    cross = -ctx.wind_east_m_s * ctx.track_north + ctx.wind_north_m_s * ctx.track_east
    slack_cruise = ctx.slack_s(ctx.cruise_ground_speed_m_s)
    slack_fast = ctx.slack_s(ctx.fast_ground_speed_m_s)

    def clip_slack(s: float) -> float:
        return 3.0 if not math.isfinite(s) and s > 0 else max(-3.0, min(3.0, s / TIME_SCALE_S))

    return np.array(
        [
            ctx.remaining_m / DISTANCE_SCALE_M,
            ctx.soc,
            head / WIND_SCALE_M_S,
            cross / WIND_SCALE_M_S,
            ctx.rho_time,
            clip_slack(slack_cruise),
            clip_slack(slack_fast),
            1.0 if ctx.on_charge_leg else 0.0,
            1.0,  # bias
        ],
        dtype=np.float32,
    )


class MicroHook(Protocol):
    """What the world calls on legs flown under a micro policy."""

    def choose(self, ctx: MicroContext) -> MicroAction: ...

    def leg_ended(self, vehicle: int, time_s: float, outcome: LegOutcome) -> None: ...


class CountingMicro:
    """A `MicroHook` that counts the choices of the one it wraps, by action (`counts`)."""

    def __init__(self, inner: MicroHook) -> None:
        self.inner = inner
        self.counts: dict[str, int] = {a.name.lower(): 0 for a in MicroAction}

    def choose(self, ctx: MicroContext) -> MicroAction:
        action = self.inner.choose(ctx)
        self.counts[action.name.lower()] += 1
        return action

    def leg_ended(self, vehicle: int, time_s: float, outcome: LegOutcome) -> None:
        self.inner.leg_ended(vehicle, time_s, outcome)


def with_micro_speed(
    micro: MicroHook, snap: FleetSnapshot, vehicle_id: str, action: MacroAction
) -> MacroAction:
    """A Serve with the micro level's choice at the start of its leg as its speed (any other
    action as it is). The simulators fly a leg under a micro policy checkpoint by checkpoint;
    the daemon flies it at the Serve's speed, so this is what a policy that carries a micro
    level (`ahsmdp`, `greedy+micro`, `distilled:micro=CKPT`) hands it."""
    if not isinstance(action, Serve):
        return action
    v = snap.vehicle(vehicle_id)
    task = snap.task(action.task_id)
    ctx = micro_context(
        vehicle=0,
        time_s=snap.time_s,
        east_m=v.east_m,
        north_m=v.north_m,
        target_east_m=task.east_m,
        target_north_m=task.north_m,
        soc=v.soc,
        wind_east_m_s=snap.wind_east_m_s,
        wind_north_m_s=snap.wind_north_m_s,
        spec=snap.spec,
        on_charge_leg=False,
        release_s=task.release_s,
        deadline_s=task.deadline_s,
        service_s=task.service_s,
    )
    if ctx is None or ctx.remaining_m < 1.0:
        return action
    return Serve(action.task_id, speed_level(micro.choose(ctx)))
