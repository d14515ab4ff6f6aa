"""What the distilled allocator reads off a decision epoch, as flat arrays: `Epoch`.

The student sees what its teacher sees: the rolling-horizon `RoutingInstance` of
`policies/planning/routing.py` (every vehicle at its expected free time and place, the
open unassigned tasks, legs at the planned airspeed with their margins, windows on
arrival, the energy budget and the way home). It reads only part of it: the legs from
each start to each task, between tasks and from each task home. `epoch_of(inst)` slices
those blocks out of a built instance (DAgger does, since its teacher needs the whole
instance); `lean_epoch(snapshot, …)` computes the same numbers directly, without the
station rows, the per-vehicle records or the full matrices, its arithmetic compiled
(`kernels.py`): the daemon's and the simulators' path, one decision at N = 50 in under a
millisecond. A test holds the two equal on recorded episodes of every scenario.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from mock_vehicle.physics.leg import J_PER_WH, MIN_GROUND_SPEED_M_S
from policies.distill.kernels import (
    FREE,
    OTHER,
    SERVING,
    STATION,
    TO_TASK,
    Costs,
    IntArray,
    expected_starts,
    leg_blocks,
    start_blocks,
    task_blocks_cached,
)
from policies.estimates import SpecCosts, spec_costs
from policies.interface import (
    BoolArray,
    Charge,
    FleetSnapshot,
    FloatArray,
    MacroAction,
    Serve,
    SpeedLevel,
    TaskView,
    VehicleStatus,
)
from policies.planning.margins import RoutingConfig, landed_floor_j
from policies.planning.routing import RoutingInstance
from policies.planning.starts import Commitment, expected_start, pad_free_at_s


@dataclass(frozen=True, eq=False)
class Epoch:
    """One epoch for the allocator: vehicles (not lost, fleet order) at their expected
    start, open unassigned tasks, and the instance blocks between them (same units and
    margins as `RoutingInstance`)."""

    time_s: float
    vehicle_ids: tuple[str, ...]
    free: BoolArray  # (vehicles,)
    start_time_s: FloatArray
    start_east_m: FloatArray
    start_north_m: FloatArray
    soc: FloatArray  # at the expected start
    capacity_wh: FloatArray
    on_ground: BoolArray
    energy_budget_j: FloatArray  # above the reserve, at the expected start
    tasks: tuple[TaskView, ...]
    leg_s: FloatArray  # (vehicles, tasks): `travel_s` start → task
    leg_j: FloatArray  # (vehicles, tasks): `energy_j` start → task
    home_j: FloatArray  # (tasks,): `energy_j` task → end (its service and the way home)
    task_leg_s: FloatArray  # (tasks, tasks): `travel_s` between tasks
    window_open_s: FloatArray  # (tasks,)
    window_close_s: FloatArray  # (tasks,)
    service_s: FloatArray  # (tasks,)

    @property
    def n_vehicles(self) -> int:
        return len(self.vehicle_ids)

    def free_at_s(self, k: int, j: int) -> float:
        """When start `k` frees up after serving task `j` as planned (`commitment_for`)."""
        depart = max(float(self.start_time_s[k]), float(self.window_open_s[j]))
        return depart + float(self.leg_s[k, j]) + float(self.service_s[j])

    def commitment(self, k: int, j: int, action: MacroAction) -> Commitment:
        return Commitment(action, self.time_s, self.free_at_s(k, j))

    def energy_limited(self, k: int) -> bool:
        """`routing.energy_limited`: some task is reachable in time but not on the charge."""
        if not self.tasks:
            return False
        on_time = self.start_time_s[k] + self.leg_s[k] <= self.window_close_s
        need = self.leg_j[k] + self.home_j
        return bool((on_time & (need > self.energy_budget_j[k])).any())


def epoch_of(inst: RoutingInstance) -> Epoch:
    """The allocator's blocks of a built instance."""
    nv = inst.n_vehicles
    tn = np.asarray(inst.task_nodes, dtype=np.int64)
    s = inst.starts
    return Epoch(
        time_s=inst.time_s,
        vehicle_ids=tuple(x.vehicle_id for x in s),
        free=np.array([x.free for x in s], dtype=np.bool_),
        start_time_s=np.array([x.time_s for x in s], dtype=np.float64),
        start_east_m=np.array([x.east_m for x in s], dtype=np.float64),
        start_north_m=np.array([x.north_m for x in s], dtype=np.float64),
        soc=np.array([x.soc for x in s], dtype=np.float64),
        capacity_wh=np.array([x.capacity_wh for x in s], dtype=np.float64),
        on_ground=np.array([x.on_ground for x in s], dtype=np.bool_),
        energy_budget_j=inst.energy_budget_j.copy(),
        tasks=inst.tasks,
        leg_s=inst.travel_s[:nv][:, tn],
        leg_j=inst.energy_j[:nv][:, tn],
        home_j=inst.energy_j[tn, inst.end_node],
        task_leg_s=inst.travel_s[tn][:, tn],
        window_open_s=inst.window_open_s[tn],
        window_close_s=inst.window_close_s[tn],
        service_s=inst.service_s[tn],
    )


# ---------------------------------------------------------------- the lean path


def lean_epoch(
    snap: FleetSnapshot,
    cfg: RoutingConfig,
    commitments: Mapping[str, Commitment] | None = None,
    task_legs: TaskLegs | None = None,
) -> Epoch:
    """`epoch_of(build_instance(snap, cfg, commitments))`, computed directly. With
    `task_legs` (a policy keeps one from epoch to epoch), the legs between tasks and their
    ways home come from its cache where the same tasks met before: the same numbers."""
    c = spec_costs(snap.spec)
    costs = kernel_costs(c)
    starts = lean_starts(snap, cfg, commitments or {})
    tasks = tuple(t for t in snap.tasks if t.assigned_to is None)
    nv, nt = len(starts.vehicle_ids), len(tasks)
    budget = np.maximum(0.0, starts.soc - cfg.reserve_soc) * starts.capacity_wh * J_PER_WH
    rows = task_legs.rows_of(tasks, c.landing_s) if task_legs is not None else task_rows(tasks, c.landing_s)
    service = rows[:, 2].copy()
    fast = cfg.speed is SpeedLevel.FAST
    airspeed, power_w = (c.max_airspeed_m_s, c.max_w) if fast else (c.cruise_airspeed_m_s, c.cruise_w)
    we, wn = snap.wind_east_m_s, snap.wind_north_m_s
    travel, energy, home = np.empty((nv + nt, nt)), np.empty((nv, nt)), np.empty(nt)
    start = np.stack([starts.east_m, starts.north_m, starts.alt_m], axis=1)
    stations = np.array([(s.east_m, s.north_m) for s in snap.stations], dtype=np.float64).reshape(-1, 2)
    slots = task_legs.slots(tasks, stations, airspeed, cfg, we, wn, c) if task_legs is not None else None
    if task_legs is None or slots is None:
        leg_blocks(start, rows, stations, airspeed, power_w, cfg.time_margin, cfg.energy_margin, we, wn,
                   costs, travel, energy, home)  # fmt: skip
    else:
        start_blocks(start, rows, airspeed, power_w, cfg.time_margin, cfg.energy_margin, we, wn, costs,
                     travel, energy)  # fmt: skip
        task_blocks_cached(rows, slots, stations, airspeed, cfg.time_margin, cfg.energy_margin, we, wn, costs,
                           task_legs.known, task_legs.pair_s, task_legs.home_j, travel, home)  # fmt: skip
    if nt and nv:
        # The landed tasks' arming floor, as `routing._assemble` puts it on their arcs out.
        floor_j = landed_floor_j(cfg, c.landing_j, float(starts.capacity_wh.max()))
        landed = rows[:, 3] > 0.5
        if floor_j > 0.0 and landed.any():
            home = np.where(landed, np.maximum(home, floor_j), home)
    return Epoch(
        time_s=snap.time_s,
        vehicle_ids=starts.vehicle_ids,
        free=starts.free,
        start_time_s=starts.time_s,
        start_east_m=starts.east_m,
        start_north_m=starts.north_m,
        soc=starts.soc,
        capacity_wh=starts.capacity_wh,
        on_ground=starts.alt_m <= 0.0,
        energy_budget_j=budget,
        tasks=tasks,
        leg_s=travel[:nv],
        leg_j=energy,
        home_j=home,
        task_leg_s=travel[nv:],
        window_open_s=rows[:, 4].copy(),
        window_close_s=rows[:, 5] - service,
        service_s=service,
    )


class TaskLegs:
    """What a policy carries from epoch to epoch for `lean_epoch`: the legs between tasks
    (`Epoch.task_leg_s`) and each task's way home (`home_j`) of every task met so far, and
    the last open tasks' rows (`rows_of`). The legs depend only on the two tasks, the
    costs, the airspeed, the wind, the margins and the stations (`slots` starts afresh when
    any of those changes), and recomputing them was half of each epoch's legs. A task keeps
    its row (`slots`); `kernels.task_blocks_cached` fills what is missing and recomputes a
    row whose task changed under the same id."""

    MAX_TASKS = 1024  # rows kept before the cache starts afresh (8 MiB of pairs)

    def __init__(self) -> None:
        self._setting: tuple[object, ...] | None = None
        self._rows: tuple[tuple[TaskView, ...], float, FloatArray] | None = None
        self._clear()

    def rows_of(self, tasks: tuple[TaskView, ...], landing_s: float) -> FloatArray:
        """`task_rows(tasks, landing_s)`, kept while the same task records come back (the
        simulators keep a task's record until its assignment changes). Read-only."""
        memo = self._rows
        if (memo is not None and memo[1] == landing_s and len(memo[0]) == len(tasks)
                and all(map(operator.is_, memo[0], tasks))):  # fmt: skip
            return memo[2]
        rows = task_rows(tasks, landing_s)
        self._rows = (tasks, landing_s, rows)
        return rows

    def _clear(self) -> None:
        self._slot_of: dict[str, int] = {}
        self.known: FloatArray = np.full((0, 4), math.nan)
        self.pair_s: FloatArray = np.full((0, 0), math.nan)
        self.home_j: FloatArray = np.full(0, math.nan)

    def slots(
        self, tasks: tuple[TaskView, ...], stations: FloatArray, airspeed: float, cfg: RoutingConfig,
        we: float, wn: float, c: SpecCosts,
    ) -> IntArray | None:  # fmt: skip
        """Each task's row, the cache grown to hold them (None: the ids repeat, no cache)."""
        setting = (c, airspeed, cfg.time_margin, cfg.energy_margin, we, wn, stations.tobytes())
        if setting != self._setting or len(self._slot_of) + len(tasks) > self.MAX_TASKS:
            self._clear()
            self._setting = setting
        slot_of = self._slot_of
        slots = [slot_of.setdefault(t.id, len(slot_of)) for t in tasks]
        if len(set(slots)) < len(slots):
            return None
        if len(slot_of) > len(self.home_j):
            self._grow(max(2 * len(self.home_j), len(slot_of), 64))
        return np.array(slots, dtype=np.int64)

    def _grow(self, size: int) -> None:
        n = len(self.home_j)
        known, pair_s = np.full((size, 4), math.nan), np.full((size, size), math.nan)
        home_j = np.full(size, math.nan)
        known[:n], pair_s[:n, :n], home_j[:n] = self.known, self.pair_s, self.home_j
        self.known, self.pair_s, self.home_j = known, pair_s, home_j


def task_rows(tasks: tuple[TaskView, ...], landing_s: float) -> FloatArray:
    """Per task (east, north, service with a landing if served landed, landed, release,
    deadline): what the leg kernels read of the open tasks."""
    rows = np.array(
        [(t.east_m, t.north_m, t.service_s, t.service_landed, t.release_s, t.deadline_s) for t in tasks],
        dtype=np.float64,
    ).reshape(len(tasks), 6)
    rows[:, 2] = rows[:, 2] + np.where(rows[:, 3] > 0.5, landing_s, 0.0)
    return rows


_COSTS: dict[int, tuple[SpecCosts, FloatArray]] = {}


def kernel_costs(c: SpecCosts) -> FloatArray:
    """The kernels' copy of a spec's costs, in `kernels.Costs` order as a float array (what
    crosses into compiled code fastest; memoised per `SpecCosts` object)."""
    hit = _COSTS.get(id(c))
    if hit is not None and hit[0] is c:
        return hit[1]
    costs = np.array(Costs(
        c.hover_w, c.climb_w, c.land_w, c.cruise_w, c.max_w, c.cruise_airspeed_m_s, c.max_airspeed_m_s,
        c.cruise_alt_m, c.climb_rate_m_s, c.descent_rate_m_s, c.landing_s, c.landing_j, c.takeoff_j,
        MIN_GROUND_SPEED_M_S, J_PER_WH,
    ), dtype=np.float64)  # fmt: skip
    _COSTS[id(c)] = (c, costs)
    return costs


@dataclass(frozen=True, eq=False)
class StartArrays:
    """`expected_start` of the vehicles not lost, fleet order, as arrays."""

    vehicle_ids: tuple[str, ...]
    free: BoolArray
    time_s: FloatArray
    east_m: FloatArray
    north_m: FloatArray
    alt_m: FloatArray
    soc: FloatArray
    capacity_wh: FloatArray


_FREE_ROW = (0, 0.0, 0.0, 0.0, 0.0, 0.0, math.nan, -1, math.nan, 0.0, 0.0)


class _Gathered:
    """Per vehicle not lost, one row of `table`: what its start depends on besides the fleet
    arrays — its kind (`kernels.FREE` …), whether our last command flies fast, its task's or
    its station's position, its task's service and whether it is landed, when a Serve of
    ours on that task expects the service to end (nan: none), the station it is bound for
    or on (−1), a Charge of ours' target (nan: none), whether it is landing, charging."""

    def __init__(self, keep: list[int], rows: list[tuple[float, ...]], others: list[int]) -> None:
        self.keep = keep
        self.table = np.array(rows, dtype=np.float64).reshape(len(rows), len(_FREE_ROW))
        self.others = others  # the rows of kind OTHER, in order


def lean_starts(snap: FleetSnapshot, cfg: RoutingConfig, hints: Mapping[str, Commitment]) -> StartArrays:
    """`expected_start` of every vehicle not lost: one pass in Python reads each vehicle's
    task, station and our last command (`_gather`); the arithmetic of
    `routing.expected_start` then runs compiled (`kernels.expected_starts`). A vehicle bound
    for a station it has not named (no `station_id`, no Charge of ours) calls
    `expected_start` itself: finding the station it heads for is the rare case."""
    g = _gather(snap, hints)
    f = snap.fleet
    everyone = len(g.keep) == len(f)  # none lost: the fleet arrays as they are
    kind = g.table[:, 0].astype(np.int64)
    columns = (f.east_m, f.north_m, f.alt_m, f.soc, f.usable_capacity_wh, f.vel_east_m_s, f.vel_north_m_s)
    fleet = np.stack(columns)  # (7, vehicles): each row contiguous
    if not everyone:
        fleet = fleet[:, np.array(g.keep, dtype=np.int64)]
    stations = np.array(
        [(st.east_m, st.north_m, pad_free_at_s(st), -1.0 if st.swap_time_s is None else st.swap_time_s,
          st.charge_power_w, st.cv_knee_soc) for st in snap.stations],
        dtype=np.float64,
    ).reshape(-1, 6)  # fmt: skip
    out = np.empty((5, len(g.keep)))
    costs = kernel_costs(spec_costs(snap.spec))
    expected_starts(snap.time_s, kind, g.table, fleet, stations, cfg.charge_target_soc,
                    snap.wind_east_m_s, snap.wind_north_m_s, costs, out)  # fmt: skip
    for r in g.others:
        found = expected_start(snap, g.keep[r], cfg, hints.get(f.ids[g.keep[r]]))
        if found is not None:  # not lost (those were left out)
            out[:, r] = (found.time_s, found.east_m, found.north_m, found.alt_m, found.soc)
    ids = f.ids if everyone else tuple(f.ids[i] for i in g.keep)
    return StartArrays(ids, kind == FREE, out[0], out[1], out[2], out[3], out[4], fleet[4])


_LOST, _SERVING, _LANDING, _CHARGING = (
    VehicleStatus.LOST, VehicleStatus.SERVING, VehicleStatus.LANDING, VehicleStatus.CHARGING,
)  # fmt: skip

_FAST = SpeedLevel.FAST


def _gather(snap: FleetSnapshot, hints: Mapping[str, Commitment]) -> _Gathered:
    """`_Gathered` of the snapshot (a plain loop: it runs at every decision, for every vehicle)."""
    f = snap.fleet
    tasks, stations = snap.tasks_by_id, snap.stations
    station_index = {st.id: k for k, st in enumerate(stations)}
    keep: list[int] = []
    rows: list[tuple[float, ...]] = []
    others: list[int] = []
    fleet = zip(f.ids, f.status, f.free.tolist(), f.task_id, f.station_id, strict=True)
    for i, (vid, status, free, tid, sid) in enumerate(fleet):
        if status is _LOST:
            continue
        keep.append(i)
        if free:
            rows.append(_FREE_ROW)
            continue
        hint = hints.get(vid)
        action = hint.action if hint is not None else None
        serve = action if type(action) is Serve else None
        charge = action if type(action) is Charge else None
        fast = (serve is not None and serve.speed is _FAST) or (charge is not None and charge.speed is _FAST)
        task = tasks.get(tid) if tid is not None else None
        if task is not None:
            rest = (
                hint.free_at_s
                if serve is not None and hint is not None and serve.task_id == task.id
                else math.nan
            )
            rows.append((SERVING if status is _SERVING else TO_TASK, fast, task.east_m, task.north_m,
                         task.service_s, task.service_landed, rest, -1, math.nan, False, False))  # fmt: skip
            continue
        name = sid if sid is not None else charge.station_id if charge is not None else None
        k = station_index[name] if name is not None else -1
        if k < 0:
            others.append(len(rows))
            rows.append((OTHER, fast, 0.0, 0.0, 0.0, False, math.nan, -1, math.nan, False, False))
            continue
        place = stations[k]
        rows.append((STATION, fast, place.east_m, place.north_m, 0.0, False, math.nan, k,
                     charge.target_soc if charge is not None else math.nan,
                     status is _LANDING, status is _CHARGING))  # fmt: skip
    return _Gathered(keep, rows, others)
