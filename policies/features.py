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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from mock_vehicle.physics.leg import J_PER_WH
from policies.estimates import leg_durations_s, spec_costs
from policies.interface import FleetSnapshot, VehicleStatus

OBS_SPEC_VERSION = 1

DISTANCE_SCALE_M = 4000.0
TIME_SCALE_S = 600.0
CLOCK_SCALE_S = 3600.0
WIND_SCALE_M_S = 10.0
_BIG_WAIT_S = 1800.0

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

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
    slot_eta_s: F64  # [N, K] arrival times of the task slots (inf: empty), for conflict rules


def _expected_wait_s(pads: int, busy: int, queue: int, frees: tuple[float, ...], arrive: F64) -> F64:
    free_now = pads - busy
    if queue < free_now:
        return np.zeros_like(arrive)
    k = queue - free_now
    ordered = sorted(frees)
    if k < len(ordered):
        return np.maximum(0.0, ordered[k] - arrive)
    return np.full_like(arrive, _BIG_WAIT_S)


def featurize(snap: FleetSnapshot, cfg: FeatureConfig) -> Observation:
    c = spec_costs(snap.spec)
    fleet = snap.fleet
    n = len(fleet)
    k_slots, m_slots = cfg.k_tasks, cfg.m_stations
    now = snap.time_s
    we, wn = snap.wind_east_m_s, snap.wind_north_m_s
    obs = np.zeros((n, cfg.obs_dim), dtype=np.float32)
    avail = np.zeros((n, cfg.n_actions), dtype=np.bool_)
    free = fleet.free.copy()
    alive = np.array([s is not VehicleStatus.LOST for s in fleet.status], dtype=np.bool_)
    free &= alive
    open_tasks = [t for t in snap.tasks if t.assigned_to is None]
    n_free = int(free.sum())

    # ---- own state (every agent) ----
    airborne = fleet.alt_m > 0.0
    at_station = np.array([sid is not None for sid in fleet.station_id]) & ~airborne
    busy_kind = np.zeros((n, 4), dtype=np.float32)
    for i, st in enumerate(fleet.status):
        kind = _BUSY_KINDS.get(st)
        if kind is not None and not free[i]:
            busy_kind[i, kind] = 1.0
    own = obs[:, : OWN_DIM_BASE + cfg.id_width]
    own[:, 0] = fleet.soc
    own[:, 1] = fleet.state_of_health
    own[:, 2] = fleet.usable_capacity_wh / snap.spec.battery_capacity_wh
    own[:, 3] = airborne
    own[:, 4] = at_station
    own[:, 5] = free
    own[:, 6:10] = busy_kind
    own[:, 10] = fleet.east_m / DISTANCE_SCALE_M
    own[:, 11] = fleet.north_m / DISTANCE_SCALE_M
    own[:, 12] = we / WIND_SCALE_M_S
    own[:, 13] = wn / WIND_SCALE_M_S
    own[:, 14] = snap.gust_std_m_s / WIND_SCALE_M_S
    own[:, 15] = len(open_tasks) / max(n, 1)
    own[:, 16] = n_free / max(n, 1)
    if cfg.id_width:
        own[np.arange(n), OWN_DIM_BASE + np.arange(n) % cfg.id_width] = 1.0

    avail[~free, cfg.continue_action] = True
    avail[free, cfg.hold_action] = True
    task_slots: list[tuple[str | None, ...]] = [(None,) * k_slots] * n
    station_slots: list[tuple[str | None, ...]] = [(None,) * m_slots] * n
    slot_eta = np.full((n, k_slots), np.inf)
    free_idx = np.flatnonzero(free)

    if free_idx.size:
        fe = fleet.east_m[free_idx]
        fn = fleet.north_m[free_idx]
        soc = fleet.soc[free_idx]
        cap_j = fleet.usable_capacity_wh[free_idx] * J_PER_WH
        climb_s = np.maximum(0.0, c.cruise_alt_m - fleet.alt_m[free_idx]) / c.climb_rate_m_s
        climb_j = climb_s * c.climb_w
        st_e = np.array([s.east_m for s in snap.stations])
        st_n = np.array([s.north_m for s in snap.stations])
        base = OWN_DIM_BASE + cfg.id_width

        # ---- tasks ----
        if open_tasks:
            tk_e = np.array([t.east_m for t in open_tasks])
            tk_n = np.array([t.north_m for t in open_tasks])
            deadline = np.array([t.deadline_s for t in open_tasks])
            release = np.array([t.release_s for t in open_tasks])
            service = np.array([t.service_s for t in open_tasks])
            priority = np.array([t.priority for t in open_tasks], dtype=np.float64)
            home_s, _ = leg_durations_s(
                tk_e[:, None], tk_n[:, None], st_e[None, :], st_n[None, :], c.cruise_airspeed_m_s, we, wn
            )
            exit_j = home_s.min(axis=1) * c.cruise_w + c.landing_j
            leg_s, dist = leg_durations_s(
                fe[:, None], fn[:, None], tk_e[None, :], tk_n[None, :], c.cruise_airspeed_m_s, we, wn
            )
            fast_s, _ = leg_durations_s(
                fe[:, None], fn[:, None], tk_e[None, :], tk_n[None, :], c.max_airspeed_m_s, we, wn
            )
            arrival = now + climb_s[:, None] + leg_s
            slack = deadline[None, :] - arrival - service[None, :]
            on_time = now + climb_s[:, None] + fast_s + service[None, :] <= deadline[None, :]
            travel_j = (climb_j[:, None] + leg_s * c.cruise_w) * cfg.energy_margin
            need_j = travel_j + (service[None, :] * c.hover_w + exit_j[None, :]) * cfg.energy_margin
            avail_j = np.maximum(0.0, soc - cfg.reserve_soc) * cap_j
            reach = need_j <= avail_j[:, None]
            arrive_ok = soc[:, None] - travel_j / cap_j[:, None] >= cfg.arrival_soc_floor
            flyable = np.isfinite(leg_s) & np.isfinite(fast_s)
            feasible = on_time & reach & arrive_ok & flyable
            if not cfg.masking:
                feasible = flyable
            # Rank of this vehicle among the free ones by arrival at each task (0: first there).
            order = np.argsort(np.where(flyable, arrival, np.inf), axis=0, kind="stable")
            rank = np.empty_like(order)
            np.put_along_axis(rank, order, np.arange(order.shape[0])[:, None], axis=0)
            key = np.where(feasible, arrival, arrival + 1e7)
            key = np.where(flyable, key, np.inf)
            n_take = min(k_slots, len(open_tasks))
            top = np.argsort(key, axis=1, kind="stable")[:, :n_take]
            rows = np.arange(free_idx.size)[:, None]
            t_feat = np.zeros((free_idx.size, k_slots, TASK_DIM), dtype=np.float32)
            sel_ok = np.isfinite(key[rows, top])
            t_feat[:, :n_take, 0] = sel_ok
            t_feat[:, :n_take, 1] = (tk_e[top] - fe[:, None]) / DISTANCE_SCALE_M
            t_feat[:, :n_take, 2] = (tk_n[top] - fn[:, None]) / DISTANCE_SCALE_M
            t_feat[:, :n_take, 3] = dist[rows, top] / DISTANCE_SCALE_M
            eta = np.where(sel_ok, arrival[rows, top] - now, 0.0)
            t_feat[:, :n_take, 4] = np.minimum(eta, 3 * TIME_SCALE_S) / TIME_SCALE_S
            t_feat[:, :n_take, 5] = np.clip(np.where(sel_ok, slack[rows, top], 0.0) / TIME_SCALE_S, -3, 3)
            t_feat[:, :n_take, 6] = np.minimum(need_j[rows, top] / np.maximum(avail_j[:, None], 1.0), 3.0)
            t_feat[:, :n_take, 7] = priority[top] / 3.0
            window = np.maximum(deadline - release, 1e-6)
            t_feat[:, :n_take, 8] = np.clip((now - release[top]) / window[top], 0.0, 1.5)
            t_feat[:, :n_take, 9] = rank[rows, top] / max(n_free - 1, 1)
            t_feat[:, :n_take] *= sel_ok[:, :, None]
            obs[free_idx, base : base + k_slots * TASK_DIM] = t_feat.reshape(free_idx.size, -1)
            avail[free_idx[:, None], np.arange(n_take)[None, :]] = feasible[rows, top] & sel_ok
            ids = [t.id for t in open_tasks]
            for r, vi in enumerate(free_idx.tolist()):
                task_slots[vi] = tuple(ids[j] if sel_ok[r, s] else None for s, j in enumerate(top[r])) + (
                    None,
                ) * (k_slots - n_take)
                slot_eta[vi, :n_take] = np.where(sel_ok[r], arrival[r, top[r]], np.inf)

        # ---- stations ----
        if snap.stations:
            leg_st, _ = leg_durations_s(
                fe[:, None], fn[:, None], st_e[None, :], st_n[None, :], c.cruise_airspeed_m_s, we, wn
            )
            arrive_st = now + climb_s[:, None] + leg_st + c.landing_s
            need_st = (climb_j[:, None] + leg_st * c.cruise_w + c.landing_j) * cfg.energy_margin
            here = np.array(
                [[fleet.station_id[i] == s.id and not airborne[i] for s in snap.stations] for i in free_idx]
            )
            arrive_st = np.where(here, now, arrive_st)
            need_st = np.where(here, 0.0, need_st)
            reach_st = (need_st <= (soc * cap_j)[:, None]) & np.isfinite(leg_st)
            wait = np.stack(
                [
                    _expected_wait_s(s.pads, s.pads_busy, s.queue_length, s.pad_free_at_s, arrive_st[:, k])
                    for k, s in enumerate(snap.stations)
                ],
                axis=1,
            )
            # Algorithm 1's safety shield lifted to the macro level: an airborne vehicle that
            # could not hover through one more hold and still reach a station above the
            # reserve may not hold or take a task; it must go to charge.
            hold_j = cfg.hold_s * c.hover_w * cfg.energy_margin
            spare_j = (soc - cfg.reserve_soc) * cap_j - need_st.min(axis=1) - hold_j
            must_charge = airborne[free_idx] & (spare_j < 0.0)
            if cfg.masking and must_charge.any():
                shielded = free_idx[must_charge]
                avail[shielded, : cfg.k_tasks] = False
                avail[shielded, cfg.hold_action] = False
            full = here & (soc[:, None] >= cfg.charge_target_soc - 0.01)
            usable = reach_st & ~full
            if not cfg.masking:
                usable = np.isfinite(leg_st) & ~full
            # Nothing reachable and airborne: the nearest station stays open, a last resort.
            stranded = ~usable.any(axis=1) & airborne[free_idx]
            nearest = np.argmin(np.where(np.isfinite(arrive_st), arrive_st, np.inf), axis=1)
            usable[stranded, nearest[stranded]] = True
            key_st = np.where(usable, arrive_st + wait, 1e9 + arrive_st)
            m_take = min(m_slots, len(snap.stations))
            top_st = np.argsort(key_st, axis=1, kind="stable")[:, :m_take]
            rows = np.arange(free_idx.size)[:, None]
            pads = np.array([s.pads for s in snap.stations], dtype=np.float64)
            busy = np.array([s.pads_busy for s in snap.stations], dtype=np.float64)
            queue = np.array([s.queue_length for s in snap.stations], dtype=np.float64)
            s_feat = np.zeros((free_idx.size, m_slots, STATION_DIM), dtype=np.float32)
            s_feat[:, :m_take, 0] = 1.0
            s_feat[:, :m_take, 1] = (st_e[top_st] - fe[:, None]) / DISTANCE_SCALE_M
            s_feat[:, :m_take, 2] = (st_n[top_st] - fn[:, None]) / DISTANCE_SCALE_M
            s_feat[:, :m_take, 3] = np.minimum(arrive_st[rows, top_st] - now, 3 * TIME_SCALE_S) / TIME_SCALE_S
            s_feat[:, :m_take, 4] = np.minimum(wait[rows, top_st], 3 * TIME_SCALE_S) / TIME_SCALE_S
            s_feat[:, :m_take, 5] = queue[top_st] / pads[top_st]
            s_feat[:, :m_take, 6] = (pads[top_st] - busy[top_st]) / pads[top_st]
            s_feat[:, :m_take, 7] = usable[rows, top_st]
            off = base + k_slots * TASK_DIM
            obs[free_idx, off : off + m_slots * STATION_DIM] = s_feat.reshape(free_idx.size, -1)
            avail[free_idx[:, None], k_slots + np.arange(m_take)[None, :]] = usable[rows, top_st]
            # Never an empty mask: a shielded vehicle with no usable station slot holds.
            empty = ~avail[free_idx].any(axis=1)
            avail[free_idx[empty], cfg.hold_action] = True
            st_ids = [s.id for s in snap.stations]
            for r, vi in enumerate(free_idx.tolist()):
                station_slots[vi] = tuple(st_ids[j] for j in top_st[r]) + (None,) * (m_slots - m_take)

    return Observation(
        obs=obs,
        avail=avail,
        state=global_state(snap, free, airborne, busy_kind),
        free=free,
        task_slots=tuple(task_slots),
        station_slots=tuple(station_slots),
        slot_eta_s=slot_eta,
    )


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


def slot_distance_order(eta_s: F64) -> F64:
    """Helper for conflict rules: arrival times with empty slots last (a copy)."""
    return np.where(np.isfinite(eta_s), eta_s, math.inf)
