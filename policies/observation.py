"""Featurization: a `FleetSnapshot` becomes the macro level's tensors.

One module for training and serving: the SMDP environment and the daemon's
policy both call `featurize`, so what a policy sees in training is what it
sees beside a real fleet. Bump `OBS_SPEC_VERSION` whenever a feature, its
order or its scale changes: checkpoints record it and refuse to load across it.

Per agent (one per vehicle, in fleet order):
- own state: charge, health, capacity, airborne / at a station / free, what it
  is busy with, position, wind, time, how much work is open, an agent-id channel;
- K candidate tasks, the open unassigned tasks most relevant to it: feasible
  ones first, earliest arrival first (each: offset, distance, arrival, slack,
  energy fraction needed, priority, used window, how many free vehicles would
  get there sooner);
- M candidate stations, cheapest arrival-plus-wait first (offset, arrival,
  expected wait, queue, free pads, reachable);
- the action layout: [serve slot 0..K-1 | charge slot 0..M-1 | hold | continue].

Availability: a task slot is open when the task can be reached and served
before its deadline at full speed, the charge left after it still reaches a
station above the reserve, and the vehicle arrives above the micro level's
E_low (so the micro shield does not turn it back); a station slot when the
vehicle can reach it and land. Free vehicles can always hold; busy or lost
vehicles can only continue (their macro action runs on).

Implementation: `featurize` runs once per decision, so it is written for the cost of
numpy's calls rather than their size: one table of destinations (tasks, then stations),
one leg computation from every free vehicle to all of them at both airspeeds, the slots
of a few free vehicles in plain floats (`_task_slots_small`, `_station_slots_small`),
and each task's exit energy memoised (`_exit_j`). Every value is the same IEEE
operation on the same operands as in the straightforward version it replaced, which
tests/test_features_equivalence.py keeps as a reference and compares bit for bit.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from mock_vehicle.physics.leg import J_PER_WH, MIN_GROUND_SPEED_M_S
from policies.estimates import SpecCosts, spec_costs
from policies.interface import BoolArray, FleetSnapshot, FloatArray, StationView, TaskView, VehicleStatus

OBS_SPEC_VERSION = 1

DISTANCE_SCALE_M = 4000.0
TIME_SCALE_S = 600.0
CLOCK_SCALE_S = 3600.0
WIND_SCALE_M_S = 10.0
_BIG_WAIT_S = 1800.0

F32 = NDArray[np.float32]
IntpArray = NDArray[np.intp]

_BUSY_KINDS = {
    VehicleStatus.TAKING_OFF: 0,
    VehicleStatus.CRUISING: 0,
    VehicleStatus.LANDING: 0,
    VehicleStatus.SERVING: 1,
    VehicleStatus.CHARGING: 2,
    VehicleStatus.QUEUED: 3,
}
OWN_DIM_BASE = 17
TASK_DIM = 10
STATION_DIM = 8


class FeatureConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    k_tasks: int = Field(8, ge=1, le=64)
    m_stations: int = Field(2, ge=1, le=16)
    id_width: int = Field(16, ge=0, le=128)  # agent id one-hot, i mod id_width
    reserve_soc: float = Field(0.08, ge=0, lt=1)
    arrival_soc_floor: float = Field(0.15, ge=0, lt=1)
    energy_margin: float = Field(1.2, ge=1)
    charge_target_soc: float = Field(0.85, gt=0, le=1)
    hold_s: float = Field(60.0, gt=0)
    masking: bool = True  # False: only structural availability (a slot holds something)

    @property
    def n_actions(self) -> int:
        return self.k_tasks + self.m_stations + 2

    @property
    def hold_action(self) -> int:
        return self.k_tasks + self.m_stations

    @property
    def continue_action(self) -> int:
        return self.k_tasks + self.m_stations + 1

    @property
    def obs_dim(self) -> int:
        return OWN_DIM_BASE + self.id_width + self.k_tasks * TASK_DIM + self.m_stations * STATION_DIM


def state_dim(n_vehicles: int, n_stations: int) -> int:
    return n_vehicles * 9 + n_stations * 3 + 4


@dataclass(frozen=True, eq=False)
class Observation:
    """The macro level's view of one snapshot. Rows are vehicles in fleet order."""

    obs: F32  # [N, obs_dim]
    avail: BoolArray  # [N, n_actions]
    state: F32  # [state_dim] global state for the mixer
    free: BoolArray  # [N]
    task_slots: tuple[tuple[str | None, ...], ...]  # per vehicle, K task ids (None: empty)
    station_slots: tuple[tuple[str | None, ...], ...]  # per vehicle, M station ids
    slot_eta_s: FloatArray  # [N, K] arrival times of the task slots (inf: empty), for conflict rules


# Where `featurize` writes each status's busy kind: own-state columns 6..9; statuses with none
# (and free vehicles) write column 12, which the wind overwrites right after.
_LOST = VehicleStatus.LOST
_KIND_COLUMN = {status: 6 + kind for status, kind in _BUSY_KINDS.items()}
_NO_KIND_COLUMN = 12
# The own-state columns that the global state repeats per vehicle: soc, east, north,
# airborne, free, busy kind 0..3 (what `global_state` computes, value for value).
_STATE_COLUMNS = np.array([0, 10, 11, 3, 5, 6, 7, 8, 9], dtype=np.intp)
# Task-slot features are built as numerators [TASK_DIM, F, K'], then divided and clipped
# column by column (a division by 1 and a clip to ±inf leave a value as it is).
_TASK_DIV = np.array(
    [
        1.0,
        DISTANCE_SCALE_M,
        DISTANCE_SCALE_M,
        DISTANCE_SCALE_M,
        TIME_SCALE_S,
        TIME_SCALE_S,
        1.0,
        3.0,
        1.0,
        1.0,
    ]
)[:, None, None]
_TASK_LO = np.array([-np.inf] * 5 + [-3.0, -np.inf, -np.inf, 0.0, -np.inf])[:, None, None]
_TASK_HI = np.array([np.inf] * 5 + [3.0, 3.0, np.inf, 1.5, np.inf])[:, None, None]
# Station-slot columns 1..7 likewise (column 0 is 1).
_STATION_DIV = np.array([DISTANCE_SCALE_M, DISTANCE_SCALE_M, TIME_SCALE_S, TIME_SCALE_S, 1.0, 1.0, 1.0])[
    :, None, None
]

# Per vehicle type, wind and station layout: each task position's exit energy (cruise to the
# station nearest in time, then land). It never changes within an episode, so it is memoised.
_EXIT_MEMO: dict[tuple[object, ...], dict[tuple[float, ...], float]] = {}
_EXIT_MEMO_CONTEXTS = 8
_EXIT_MEMO_SIZE = 4096
# Up to this many (free vehicle, station) pairs, the station slots are built in plain floats.
_SMALL_PAIRS = 32


@functools.lru_cache(maxsize=64)
def _obs_template(n: int, obs_dim: int, id_width: int) -> F32:
    """Zeros with the agent-id one-hot set (read-only: `featurize` copies it)."""
    obs = np.zeros((n, obs_dim), dtype=np.float32)
    if id_width:
        obs[np.arange(n), OWN_DIM_BASE + np.arange(n) % id_width] = 1.0
    obs.setflags(write=False)
    return obs


@functools.lru_cache(maxsize=64)
def _inf_template(n: int, k: int) -> FloatArray:
    out = np.full((n, k), np.inf)
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=64)
def _zeros(n: int) -> FloatArray:
    out = np.zeros(n)
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=256)
def _row_offsets(rows: int, width: int) -> IntpArray:
    """[rows, 1]: the flat index of each row's first element in a [rows, width] array."""
    out = (np.arange(rows, dtype=np.intp) * width)[:, None]
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=64)
def _arange(n: int) -> IntpArray:
    out = np.arange(n, dtype=np.intp)
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=16)
def _squared_airspeeds(airspeeds: tuple[float, ...]) -> FloatArray:
    out: FloatArray = np.asarray(airspeeds, dtype=np.float64).reshape(-1, 1, 1) ** 2
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=16)
def _wind_products(we: float, wn: float) -> FloatArray:
    """[[we, wn], [wn, we]] shaped to multiply unit tracks [2, A, B] into [2, 2, A, B]."""
    out = np.array([[we, wn], [wn, we]], dtype=np.float64).reshape(2, 2, 1, 1)
    out.setflags(write=False)
    return out


def _leg_times(
    origins: FloatArray, dests: FloatArray, airspeeds: tuple[float, ...], we: float, wn: float
) -> tuple[FloatArray, FloatArray]:
    """`estimates.leg_durations_s` from origins [2, A, 1] to destinations [2, 1, B] (east, north)
    at several airspeeds at once: the same arithmetic, element by element (so the same values),
    with the geometry shared. Returns (durations [len(airspeeds), A, B], inf where unflyable;
    distances [A, B])."""
    d = dests - origins  # de, dn
    dist = np.hypot(d[0], d[1])
    safe = np.where(dist > 0.0, dist, 1.0)
    prod = (d / safe) * _wind_products(we, wn)  # [[ue·we, un·wn], [ue·wn, un·we]]
    along = prod[0, 0] + prod[0, 1]
    cross = prod[1, 0] - prod[1, 1]
    disc = _squared_airspeeds(airspeeds) - cross**2
    vg = along + np.sqrt(np.maximum(disc, 0.0))
    ok = (disc > 0.0) & (vg > MIN_GROUND_SPEED_M_S)
    # dist == 0: 0 / (vg or 1) = 0, as leg_durations_s gives.
    dur: FloatArray = np.where(ok | (dist == 0.0), dist / np.where(ok, vg, 1.0), np.inf)
    return dur, dist


def _exit_j(
    keys: list[tuple[float, ...]],
    st_xy: tuple[tuple[float, float], ...],
    c: SpecCosts,
    we: float,
    wn: float,
) -> FloatArray:
    """Per task (keys: tuples starting with its east and north), the energy (J) to cruise
    to the station nearest in time and land."""
    ctx = (c.cruise_airspeed_m_s, c.cruise_w, c.landing_j, we, wn, st_xy)
    memo = _EXIT_MEMO.get(ctx)
    if memo is None:
        if len(_EXIT_MEMO) >= _EXIT_MEMO_CONTEXTS:
            _EXIT_MEMO.clear()
        memo = _EXIT_MEMO[ctx] = {}
    vals: list[float | None] = list(map(memo.get, keys))
    if None in vals:
        miss = [i for i, v in enumerate(vals) if v is None]
        pts = np.array([keys[i][:2] for i in miss], dtype=np.float64)
        st = np.array(st_xy, dtype=np.float64).reshape(len(st_xy), 2)
        home_s, _ = _leg_times(pts.T[:, :, None], st.T[:, None, :], (c.cruise_airspeed_m_s,), we, wn)
        exit_new = (home_s[0].min(axis=1) * c.cruise_w + c.landing_j).tolist()
        if len(memo) + len(miss) > _EXIT_MEMO_SIZE:
            memo.clear()
        for i, x in zip(miss, exit_new, strict=True):
            vals[i] = x
            memo[keys[i]] = x
    return np.array(vals, dtype=np.float64)


def _np_min(a: float, b: float) -> float:
    """`np.minimum(a, b)` of two floats (NaN propagates)."""
    return a if (a <= b or a != a) else b


def _np_max0(x: float) -> float:
    """`np.maximum(0.0, x)` of a float."""
    return 0.0 if x <= 0.0 else x


def _np_max(a: float, b: float) -> float:
    """`np.maximum(a, b)` of two floats (NaN propagates)."""
    return a if (a >= b or a != a) else b


def _np_clip(x: float, lo: float, hi: float) -> float:
    """`np.clip(x, lo, hi)` of a float (NaN propagates)."""
    m = x if (x != x or x > lo) else lo
    return m if (m != m or m < hi) else hi


def _task_slots_small(
    cfg: FeatureConfig,
    now: float,
    obs: F32,
    avail: BoolArray,
    slot_eta: FloatArray,
    task_slots: list[tuple[str | None, ...]],
    free_list: list[int],
    ids: list[str | None],
    base: int,
    sel_key: list[list[float]],
    sel_arr: list[list[float]],
    sel_dist: list[list[float]],
    sel_need: list[list[float]],
    sel_feasible: list[list[bool]],
    sel_task: list[list[list[float]]],
    sel_top: list[list[int]],
    sel_rank: list[list[int]] | None,
    fleet_cols: list[list[float]],
    avail_j: list[float],
) -> None:
    """The task slots of a few free vehicles from their selected (vehicle, task) pairs, in plain
    floats: the numpy path of `featurize` operation for operation, without numpy's per-call cost."""
    n_free = len(free_list)
    n_take = len(sel_top[0])
    fe_l, fn_l = fleet_cols[0], fleet_cols[1]
    pad = (None,) * (cfg.k_tasks - n_take)
    feats: list[list[float]] = []
    picks: list[list[bool]] = []
    etas: list[list[float]] = []
    for r, vi in enumerate(free_list):
        fe, fn = fe_l[r], fn_l[r]
        have = _np_max(avail_j[r], 1.0)
        row: list[float] = []
        pick: list[bool] = []
        eta: list[float] = []
        names: list[str | None] = []
        for s in range(n_take):
            ok = math.isfinite(sel_key[r][s])
            a = sel_arr[r][s]
            e, n, dl, rel, sv, pr = sel_task[r][s]
            vals = (
                1.0 if ok else 0.0,
                (e - fe) / DISTANCE_SCALE_M,
                (n - fn) / DISTANCE_SCALE_M,
                sel_dist[r][s] / DISTANCE_SCALE_M,
                _np_min(a - now if ok else 0.0, 3 * TIME_SCALE_S) / TIME_SCALE_S,
                _np_clip((dl - a - sv if ok else 0.0) / TIME_SCALE_S, -3.0, 3.0),
                _np_min(sel_need[r][s] / have, 3.0),
                pr / 3.0,
                _np_clip((now - rel) / _np_max(dl - rel, 1e-6), 0.0, 1.5),
                sel_rank[r][s] / (n_free - 1) if sel_rank is not None else 0.0,
            )
            # An empty slot: every feature times 0, as the numpy path multiplies by the mask.
            row += vals if ok else [v * 0.0 for v in vals]
            pick.append(sel_feasible[r][s] and ok)
            eta.append(a if ok else math.inf)
            names.append(ids[sel_top[r][s]] if ok else None)
        feats.append(row)
        picks.append(pick)
        etas.append(eta)
        task_slots[vi] = (*names, *pad)
    obs[free_list, base : base + n_take * TASK_DIM] = np.array(feats, dtype=np.float32)
    avail[free_list, :n_take] = np.array(picks, dtype=np.bool_)
    slot_eta[free_list, :n_take] = etas


def _station_slots_small(
    cfg: FeatureConfig,
    c: SpecCosts,
    now: float,
    obs: F32,
    avail: BoolArray,
    station_slots: list[tuple[str | None, ...]],
    free_list: list[int],
    sids: list[str | None],
    st_ids: list[str],
    st_tab: list[list[float]],
    st_wait: list[float],
    st_big: list[int],
    arrive: list[list[float]],
    energy: list[list[float]],
    finite: list[list[bool]],
    fleet_cols: list[list[float]],
    cap_j: list[float],
    off: int,
) -> bool:
    """The station slots of a few free vehicles, in plain floats: the numpy path of `featurize`
    operation for operation (the same IEEE arithmetic, the same stable order), without the
    per-call cost of numpy on arrays of a few elements. Returns False when the shield took
    some vehicle's hold action away."""
    n_st = len(st_ids)
    m_take = min(cfg.m_stations, n_st)
    fe_l, fn_l, soc_l, _, alt_l = fleet_cols
    big = set(st_big)
    hold_j = cfg.hold_s * c.hover_w * cfg.energy_margin
    full_soc = cfg.charge_target_soc - 0.01
    pad = (None,) * (cfg.m_stations - m_take)
    keep_hold = True
    feats: list[list[float]] = []
    picks: list[list[bool]] = []
    for r, vi in enumerate(free_list):
        soc, cap, airborne = soc_l[r], cap_j[r], alt_l[r] > 0.0
        arr = [a + c.landing_s for a in arrive[r]]
        need = [(e + c.landing_j) * cfg.energy_margin for e in energy[r]]
        sid = sids[r]
        here = [False] * n_st
        if sid is not None and not airborne:
            here = [sid == x for x in st_ids]
            for k in range(n_st):
                if here[k]:
                    arr[k], need[k] = now, 0.0
        wait = [_BIG_WAIT_S if k in big else _np_max0(st_wait[k] - arr[k]) for k in range(n_st)]
        if cfg.masking and airborne and (soc - cfg.reserve_soc) * cap - min(need) - hold_j < 0.0:
            avail[vi, : cfg.k_tasks] = False
            avail[vi, cfg.hold_action] = False
            keep_hold = False
        have = soc * cap
        usable = [need[k] <= have and finite[r][k] for k in range(n_st)] if cfg.masking else list(finite[r])
        for k in range(n_st):
            if here[k] and soc >= full_soc:
                usable[k] = False
        if airborne and not any(usable):
            usable[min(range(n_st), key=lambda k: arr[k] if math.isfinite(arr[k]) else math.inf)] = True
        key = [arr[k] + wait[k] if usable[k] else 1e9 + arr[k] for k in range(n_st)]
        order = sorted(range(n_st), key=key.__getitem__)[:m_take]
        row: list[float] = []
        for k in order:
            e, n, q, f = st_tab[k][:4]
            row += (
                1.0,
                (e - fe_l[r]) / DISTANCE_SCALE_M,
                (n - fn_l[r]) / DISTANCE_SCALE_M,
                _np_min(arr[k] - now, 3 * TIME_SCALE_S) / TIME_SCALE_S,
                _np_min(wait[k], 3 * TIME_SCALE_S) / TIME_SCALE_S,
                q,
                f,
                1.0 if usable[k] else 0.0,
            )
        feats.append(row)
        picks.append([usable[k] for k in order])
        station_slots[vi] = (*(st_ids[k] for k in order), *pad)
    obs[free_list, off : off + m_take * STATION_DIM] = np.array(feats, dtype=np.float32)
    avail[free_list, cfg.k_tasks : cfg.k_tasks + m_take] = np.array(picks, dtype=np.bool_)
    return keep_hold


@dataclass(frozen=True, slots=True)
class _Destinations:
    """One table of the destinations, open tasks then stations (`tab`, one row each:
    east, north, deadline, release, service, priority for a task; east, north, queue / pads,
    free pads / pads, 0, 0 for a station), with what the station slots and the mixer's state
    read of the stations."""

    rows: list[tuple[float, ...]]  # `tab` as tuples (the exit-energy memo's keys)
    tab: FloatArray
    st_tail: list[float]  # the global state's per-station part
    st_ids: list[str]
    st_xy: tuple[tuple[float, float], ...]
    st_wait: FloatArray  # expected wait at a station = max(0, st_wait - arrival) ...
    st_big: list[int]  # ... or, at these, _BIG_WAIT_S


def _destinations(open_tasks: list[TaskView], stations: tuple[StationView, ...]) -> _Destinations:
    rows: list[tuple[float, ...]] = [
        (t.east_m, t.north_m, t.deadline_s, t.release_s, t.service_s, t.priority) for t in open_tasks
    ]
    st_tail: list[float] = []
    st_ids: list[str] = []
    st_xy: list[tuple[float, float]] = []
    st_wait = np.zeros(len(stations))
    st_big: list[int] = []
    for k, s in enumerate(stations):
        pads, busy, queue = s.pads, s.pads_busy, s.queue_length
        rows.append((s.east_m, s.north_m, queue / pads, (pads - busy) / pads, 0.0, 0.0))
        st_tail += (busy / pads, queue / pads, pads / 4.0)
        st_ids.append(s.id)
        st_xy.append((s.east_m, s.north_m))
        free_now = pads - busy
        if queue < free_now:
            st_wait[k] = -math.inf
        elif queue - free_now < len(s.pad_free_at_s):
            st_wait[k] = sorted(s.pad_free_at_s)[queue - free_now]
        else:
            st_big.append(k)
    tab = np.array(rows, dtype=np.float64).reshape(len(rows), 6)
    return _Destinations(rows, tab, st_tail, st_ids, tuple(st_xy), st_wait, st_big)


@dataclass(frozen=True, slots=True)
class _Slots:
    """What `featurize` fills in: observations, availability, each task slot's arrival and
    the ids behind the slots (the arrays and lists are written in place)."""

    obs: F32
    avail: BoolArray
    slot_eta: FloatArray
    task_slots: list[tuple[str | None, ...]]
    station_slots: list[tuple[str | None, ...]]


def _own_state(obs: F32, snap: FleetSnapshot, free: BoolArray, n_open: int, n_free: int) -> None:
    """Columns 0..16 of every agent: its own state, what it is busy with, the wind, the load."""
    fleet = snap.fleet
    n = len(fleet)
    airborne = fleet.alt_m > 0.0
    zeros = _zeros(n)
    obs[:, :12] = np.array(
        (
            fleet.soc,
            fleet.state_of_health,
            fleet.usable_capacity_wh / snap.spec.battery_capacity_wh,
            airborne,
            np.array([sid is not None for sid in fleet.station_id], dtype=np.bool_)
            > airborne,  # at a station
            free,
            zeros,  # 6..9: what it is busy with, just below
            zeros,
            zeros,
            zeros,
            fleet.east_m / DISTANCE_SCALE_M,
            fleet.north_m / DISTANCE_SCALE_M,
        )
    ).T
    kind_col = np.array([_KIND_COLUMN.get(st, _NO_KIND_COLUMN) for st in fleet.status], dtype=np.intp)
    kind_col[free] = _NO_KIND_COLUMN
    obs[_arange(n), kind_col] = 1.0
    obs[:, 12:17] = (
        snap.wind_east_m_s / WIND_SCALE_M_S,
        snap.wind_north_m_s / WIND_SCALE_M_S,
        snap.gust_std_m_s / WIND_SCALE_M_S,
        n_open / max(n, 1),
        n_free / max(n, 1),
    )


@dataclass(frozen=True, slots=True)
class _FreeLegs:
    """The free vehicles (`idx` in the fleet) and their legs to every destination of the
    table, at cruise (`legs[0]`) and at maximum airspeed (`legs[1]`)."""

    idx: IntpArray
    rows: list[int]  # `idx` as ints
    east_m: FloatArray
    north_m: FloatArray
    soc: FloatArray
    cap_j: FloatArray
    airborne: BoolArray
    columns: list[list[float]]  # east, north, soc, capacity (Wh), altitude: as floats
    start_s: FloatArray  # [F, 1]: when each reaches cruise altitude
    legs: FloatArray  # [2, F, D]
    dist_m: FloatArray  # [F, D]
    arrive_s: FloatArray  # [F, D] at cruise
    energy_j: FloatArray  # [F, D]: climb and cruise there
    finite: BoolArray  # [2, F, D]
    avail_j: FloatArray  # [F]: above the reserve
    base: int  # the first task-slot column


def _free_legs(
    snap: FleetSnapshot, c: SpecCosts, cfg: FeatureConfig, free_idx: IntpArray, tab: FloatArray
) -> _FreeLegs:
    fleet = snap.fleet
    fl = np.array((fleet.east_m, fleet.north_m, fleet.soc, fleet.usable_capacity_wh, fleet.alt_m))[
        :, free_idx
    ]
    fe, fn, soc, cap_wh, alt = fl
    cap_j = cap_wh * J_PER_WH
    climb_s = np.maximum(0.0, c.cruise_alt_m - alt) / c.climb_rate_m_s
    climb_j = climb_s * c.climb_w
    # Every free vehicle to every task and station, at cruise and at maximum airspeed.
    legs, dist_all = _leg_times(
        fl[:2, :, None],
        tab[:, :2].T[:, None, :],
        (c.cruise_airspeed_m_s, c.max_airspeed_m_s),
        snap.wind_east_m_s,
        snap.wind_north_m_s,
    )
    start_s = (snap.time_s + climb_s)[:, None]
    return _FreeLegs(
        idx=free_idx,
        rows=free_idx.tolist(),
        east_m=fe,
        north_m=fn,
        soc=soc,
        cap_j=cap_j,
        airborne=alt > 0.0,
        columns=fl.tolist(),
        start_s=start_s,
        legs=legs,
        dist_m=dist_all,
        arrive_s=start_s + legs[0],
        energy_j=climb_j[:, None] + legs[0] * c.cruise_w,
        finite=np.isfinite(legs),
        avail_j=np.maximum(0.0, soc - cfg.reserve_soc) * cap_j,
        base=OWN_DIM_BASE + cfg.id_width,
    )


def featurize(snap: FleetSnapshot, cfg: FeatureConfig) -> Observation:
    """The observation of every agent, the availability masks and the mixer's state
    (module docstring): the destinations' table, each agent's own state, then, for the free
    vehicles, the task slots and the station slots (with the safety shield)."""
    c = spec_costs(snap.spec)
    fleet = snap.fleet
    n = len(fleet)
    status = fleet.status
    if _LOST in status:
        alive = np.array([s is not _LOST for s in status], dtype=np.bool_)
        free = fleet.free & alive
    else:
        free = fleet.free.copy()
    free_idx = free.nonzero()[0]
    open_tasks = [t for t in snap.tasks if t.assigned_to is None]
    n_open = len(open_tasks)
    dest = _destinations(open_tasks, snap.stations)
    out = _Slots(
        obs=_obs_template(n, cfg.obs_dim, cfg.id_width).copy(),
        avail=np.zeros((n, cfg.n_actions), dtype=np.bool_),
        slot_eta=_inf_template(n, cfg.k_tasks).copy(),
        task_slots=[(None,) * cfg.k_tasks] * n,
        station_slots=[(None,) * cfg.m_stations] * n,
    )
    _own_state(out.obs, snap, free, n_open, free_idx.size)
    out.avail[:, cfg.continue_action] = ~free
    out.avail[:, cfg.hold_action] = free
    if free_idx.size:
        fl = _free_legs(snap, c, cfg, free_idx, dest.tab)
        if n_open:
            _task_slots(snap, c, cfg, open_tasks, dest, fl, out)
        if dest.st_ids and not _station_slots(snap, c, cfg, n_open, dest, fl, out):
            # Never an empty mask: a shielded vehicle with no usable station slot holds.
            empty = ~out.avail[free_idx].any(axis=1)
            out.avail[free_idx[empty], cfg.hold_action] = True
    return Observation(
        obs=out.obs,
        avail=out.avail,
        state=_mixer_state(snap, out.obs, dest, n_open),
        free=free,
        task_slots=tuple(out.task_slots),
        station_slots=tuple(out.station_slots),
        slot_eta_s=out.slot_eta,
    )


def _task_slots(
    snap: FleetSnapshot,
    c: SpecCosts,
    cfg: FeatureConfig,
    open_tasks: list[TaskView],
    dest: _Destinations,
    fl: _FreeLegs,
    out: _Slots,
) -> None:
    """The K task slots of every free vehicle: its K soonest-arriving open tasks (feasible
    ones first, under masking), their features and availability."""
    n_open = len(open_tasks)
    n_free = fl.idx.size
    now = snap.time_s
    tk = dest.tab[:n_open]
    exit_j = _exit_j(dest.rows[:n_open], dest.st_xy, c, snap.wind_east_m_s, snap.wind_north_m_s)
    deadline, service = tk[:, 2], tk[:, 4]
    fast_s = fl.legs[1, :, :n_open]
    arrival = fl.arrive_s[:, :n_open]
    flyable = fl.finite[0, :, :n_open] & fl.finite[1, :, :n_open]
    travel_j = fl.energy_j[:, :n_open] * cfg.energy_margin
    stay_s, stay_j = c.service_costs(
        service, np.fromiter((t.service_landed for t in open_tasks), np.bool_, n_open)
    )
    need_j = travel_j + (stay_j + exit_j) * cfg.energy_margin
    if cfg.masking:
        on_time = fl.start_s + fast_s + stay_s <= deadline
        reach = need_j <= fl.avail_j[:, None]
        arrive_ok = fl.soc[:, None] - travel_j / fl.cap_j[:, None] >= cfg.arrival_soc_floor
        feasible = on_time & reach & arrive_ok & flyable
    else:
        feasible = flyable
    key = np.where(flyable, np.where(feasible, arrival, arrival + 1e7), np.inf)
    n_take = min(cfg.k_tasks, n_open)
    top = key.argsort(axis=1, kind="stable")[:, :n_take]
    flat = top + _row_offsets(n_free, n_open)
    ids: list[str | None] = [t.id for t in open_tasks]
    if n_free * n_take <= _SMALL_PAIRS:
        sel_rank: list[list[int]] | None = None
        if n_free > 1:
            # Rank of this vehicle among the free ones by arrival at each task (0: first there).
            order = np.where(flyable, arrival, np.inf).argsort(axis=0, kind="stable")
            sel_rank = order.argsort(axis=0).take(flat).tolist()  # the inverse permutation
        _task_slots_small(
            cfg,
            now,
            out.obs,
            out.avail,
            out.slot_eta,
            out.task_slots,
            fl.rows,
            ids,
            fl.base,
            key.take(flat).tolist(),
            arrival.take(flat).tolist(),
            fl.dist_m[:, :n_open].take(flat).tolist(),
            need_j.take(flat).tolist(),
            feasible.take(flat).tolist(),
            tk[top].tolist(),
            top.tolist(),
            sel_rank,
            fl.columns,
            fl.avail_j.tolist(),
        )
        return
    _write_task_slots(cfg, now, tk, top, flat, key, arrival, flyable, feasible, need_j, ids, fl, out)


def _write_task_slots(
    cfg: FeatureConfig,
    now: float,
    tk: FloatArray,
    top: IntpArray,
    flat: IntpArray,
    key: FloatArray,
    arrival: FloatArray,
    flyable: BoolArray,
    feasible: BoolArray,
    need_j: FloatArray,
    ids: list[str | None],
    fl: _FreeLegs,
    out: _Slots,
) -> None:
    """Each free vehicle's K' = `top.shape[1]` soonest tasks into its slots, in numpy (the
    many-pairs path; `_task_slots_small` is the same in plain floats)."""
    n_free, n_open, n_take = fl.idx.size, len(ids), top.shape[1]
    sel_ok = np.isfinite(key.take(flat))
    sel_arr = arrival.take(flat)
    g_e, g_n, g_dl, g_rel, g_sv, g_pr = tk[top].transpose(2, 0, 1)  # [F, K'] each
    columns: list[NDArray[Any]] = [
        sel_ok,
        g_e - fl.east_m[:, None],
        g_n - fl.north_m[:, None],
        fl.dist_m[:, :n_open].take(flat),
        np.minimum(np.where(sel_ok, sel_arr - now, 0.0), 3 * TIME_SCALE_S),
        np.where(sel_ok, g_dl - sel_arr - g_sv, 0.0),
        need_j.take(flat) / np.maximum(fl.avail_j[:, None], 1.0),
        g_pr,
        (now - g_rel) / np.maximum(g_dl - g_rel, 1e-6),
    ]
    if n_free > 1:
        # Rank of this vehicle among the free ones by arrival at each task (0: first there).
        order = np.where(flyable, arrival, np.inf).argsort(axis=0, kind="stable")
        rank = order.argsort(axis=0)  # the inverse permutation, column by column
        columns.append(rank.take(flat) / (n_free - 1))
    n_col = len(columns)  # alone, a vehicle's rank is 0: the column stays zero
    t_feat = np.zeros((n_free, cfg.k_tasks, TASK_DIM), dtype=np.float32)
    tf = t_feat[:, :n_take]
    tf[:, :, :n_col] = np.clip(
        np.array(columns) / _TASK_DIV[:n_col], _TASK_LO[:n_col], _TASK_HI[:n_col]
    ).transpose(1, 2, 0)
    tf *= sel_ok[:, :, None]
    out.obs[fl.idx, fl.base : fl.base + cfg.k_tasks * TASK_DIM] = t_feat.reshape(n_free, -1)
    out.avail[fl.idx, :n_take] = feasible.take(flat) & sel_ok
    out.slot_eta[fl.idx, :n_take] = np.where(sel_ok, sel_arr, np.inf)
    ids.append(None)
    pad = (None,) * (cfg.k_tasks - n_take)
    pick = ids.__getitem__
    for vi, row in zip(fl.rows, np.where(sel_ok, top, n_open).tolist(), strict=True):
        out.task_slots[vi] = (*map(pick, row), *pad)


def _station_slots(
    snap: FleetSnapshot,
    c: SpecCosts,
    cfg: FeatureConfig,
    n_open: int,
    dest: _Destinations,
    fl: _FreeLegs,
    out: _Slots,
) -> bool:
    """The M station slots of every free vehicle (soonest arrival plus pad wait, usable ones
    first) and the safety shield. Returns False when the shield took some vehicle's hold
    action away."""
    fleet = snap.fleet
    sids = [fleet.station_id[i] for i in fl.rows]
    n_free, n_st = fl.idx.size, len(dest.st_ids)
    if n_free * n_st <= _SMALL_PAIRS:
        return _station_slots_small(
            cfg,
            c,
            snap.time_s,
            out.obs,
            out.avail,
            out.station_slots,
            fl.rows,
            sids,
            dest.st_ids,
            dest.tab[n_open:].tolist(),
            dest.st_wait.tolist(),
            dest.st_big,
            fl.arrive_s[:, n_open:].tolist(),
            fl.energy_j[:, n_open:].tolist(),
            fl.finite[0, :, n_open:].tolist(),
            fl.columns,
            fl.cap_j.tolist(),
            fl.base + cfg.k_tasks * TASK_DIM,
        )
    now = snap.time_s
    keep_hold = True
    arrive_st = fl.arrive_s[:, n_open:] + c.landing_s
    need_st = (fl.energy_j[:, n_open:] + c.landing_j) * cfg.energy_margin
    here: BoolArray | None = None  # landed at that station (None: nobody is)
    if any(sid is not None for sid in sids):
        at = (
            np.array([[sid == x for x in dest.st_ids] for sid in sids], dtype=np.bool_) > fl.airborne[:, None]
        )
        if at.any():
            here = at
            arrive_st = np.where(at, now, arrive_st)
            need_st = np.where(at, 0.0, need_st)
    wait = np.maximum(0.0, dest.st_wait - arrive_st)
    if dest.st_big:
        wait[:, dest.st_big] = _BIG_WAIT_S
    any_air = bool(fl.airborne.any())
    # Algorithm 1's safety shield lifted to the macro level: an airborne vehicle that
    # could not hover through one more hold and still reach a station above the
    # reserve may not hold or take a task; it must go to charge.
    if cfg.masking and any_air:
        hold_j = cfg.hold_s * c.hover_w * cfg.energy_margin
        spare_j = (fl.soc - cfg.reserve_soc) * fl.cap_j - np.minimum.reduce(need_st, axis=1) - hold_j
        must_charge = fl.airborne & (spare_j < 0.0)
        if must_charge.any():
            shielded = fl.idx[must_charge]
            out.avail[shielded, : cfg.k_tasks] = False
            out.avail[shielded, cfg.hold_action] = False
            keep_hold = False
    if cfg.masking:
        usable = (need_st <= (fl.soc * fl.cap_j)[:, None]) & fl.finite[0, :, n_open:]
    else:
        usable = fl.finite[0, :, n_open:].copy()
    if here is not None:
        usable &= ~(here & (fl.soc[:, None] >= cfg.charge_target_soc - 0.01))
    # Nothing reachable and airborne: the nearest station stays open, a last resort.
    if any_air:
        stranded = fl.airborne > usable.any(axis=1)
        if stranded.any():
            nearest = np.where(np.isfinite(arrive_st), arrive_st, np.inf).argmin(axis=1)
            usable[stranded, nearest[stranded]] = True
    _write_station_slots(cfg, now, n_open, dest, fl, out, arrive_st, wait, usable)
    return keep_hold


def _write_station_slots(
    cfg: FeatureConfig,
    now: float,
    n_open: int,
    dest: _Destinations,
    fl: _FreeLegs,
    out: _Slots,
    arrive_st: FloatArray,
    wait: FloatArray,
    usable: BoolArray,
) -> None:
    """Each free vehicle's M best stations (arrival plus wait, usable first) into its slots."""
    n_free, n_st, m_slots = fl.idx.size, len(dest.st_ids), cfg.m_stations
    key_st = np.where(usable, arrive_st + wait, 1e9 + arrive_st)
    m_take = min(m_slots, n_st)
    top_st = key_st.argsort(axis=1, kind="stable")[:, :m_take]
    flat_st = top_st + _row_offsets(n_free, n_st)
    sel_usable = usable.take(flat_st)
    gs_e, gs_n, gs_q, gs_f = dest.tab[n_open + top_st, :4].transpose(2, 0, 1)  # [F, M'] each
    numer_st = np.array(
        (
            gs_e - fl.east_m[:, None],
            gs_n - fl.north_m[:, None],
            np.minimum(arrive_st.take(flat_st) - now, 3 * TIME_SCALE_S),
            np.minimum(wait.take(flat_st), 3 * TIME_SCALE_S),
            gs_q,
            gs_f,
            sel_usable,
        )
    )
    s_feat = np.zeros((n_free, m_slots, STATION_DIM), dtype=np.float32)
    s_feat[:, :m_take, 0] = 1.0
    s_feat[:, :m_take, 1:] = (numer_st / _STATION_DIV).transpose(1, 2, 0)
    off = fl.base + cfg.k_tasks * TASK_DIM
    out.obs[fl.idx, off : off + m_slots * STATION_DIM] = s_feat.reshape(n_free, -1)
    out.avail[fl.idx, cfg.k_tasks : cfg.k_tasks + m_take] = sel_usable
    pad_st = (None,) * (m_slots - m_take)
    pick_st = dest.st_ids.__getitem__
    for vi, row in zip(fl.rows, top_st.tolist(), strict=True):
        out.station_slots[vi] = (*map(pick_st, row), *pad_st)


def _mixer_state(snap: FleetSnapshot, obs: F32, dest: _Destinations, n_open: int) -> F32:
    """The mixer's state, as `global_state` computes it, from the columns already written."""
    n = len(snap.fleet)
    now = snap.time_s
    tail = (
        *dest.st_tail,
        now / CLOCK_SCALE_S,
        n_open / max(n, 1),
        (len(snap.tasks) - n_open) / max(n, 1),
        ((float(dest.tab[:n_open, 2].min()) - now) / TIME_SCALE_S) if n_open else 3.0,
    )
    return np.concatenate((obs[:, _STATE_COLUMNS].reshape(-1), np.array(tail, dtype=np.float32)))


def global_state(snap: FleetSnapshot, free: BoolArray, airborne: BoolArray, busy_kind: F32) -> F32:
    """The mixer's state S_K: every vehicle, every station, the open work (size fixed by N and stations)."""
    fleet = snap.fleet
    n = len(fleet)
    per_vehicle = np.zeros((n, 9), dtype=np.float32)
    per_vehicle[:, 0] = fleet.soc
    per_vehicle[:, 1] = fleet.east_m / DISTANCE_SCALE_M
    per_vehicle[:, 2] = fleet.north_m / DISTANCE_SCALE_M
    per_vehicle[:, 3] = airborne
    per_vehicle[:, 4] = free
    per_vehicle[:, 5:9] = busy_kind
    per_station = np.array(
        [[s.pads_busy / s.pads, s.queue_length / s.pads, s.pads / 4.0] for s in snap.stations],
        dtype=np.float32,
    ).reshape(-1)
    open_tasks = [t for t in snap.tasks if t.assigned_to is None]
    slack = [t.deadline_s - snap.time_s for t in open_tasks]
    summary = np.array(
        [
            snap.time_s / CLOCK_SCALE_S,
            len(open_tasks) / max(n, 1),
            (len(snap.tasks) - len(open_tasks)) / max(n, 1),
            (min(slack) / TIME_SCALE_S) if slack else 3.0,
        ],
        dtype=np.float32,
    )
    return np.concatenate([per_vehicle.reshape(-1), per_station, summary]).astype(np.float32)
