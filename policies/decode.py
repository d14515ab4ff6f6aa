"""From per-agent utilities to macro actions: masked greedy or ε-exploring choice,
and the conflict rule that keeps one task from going to two vehicles.

Conflict rule (documented in docs/training.md): agents are served in descending
order of their best available utility; each takes its best (or, exploring, a
uniformly random) available slot whose task nobody before it has taken. Hold
is always available to a free agent, so every agent ends with an action.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from policies.interface import Charge, Hold, MacroAction, Serve, SpeedLevel
from policies.observation import FeatureConfig, Observation

F32 = NDArray[np.float32]
IntArray = NDArray[np.int64]


def select_slots(
    q: F32,
    obs: Observation,
    cfg: FeatureConfig,
    epsilon: float = 0.0,
    rng: np.random.Generator | None = None,
) -> IntArray:
    """One slot per agent (busy agents: continue). `q` is [N, n_actions]."""
    n = q.shape[0]
    avail = obs.avail
    slots = np.full(n, cfg.continue_action, dtype=np.int64)
    explore: list[bool] | None = None
    if epsilon > 0.0:
        if rng is None:
            raise ValueError("exploration needs a random generator")
        explore = np.asarray(rng.random(n) < epsilon, dtype=np.bool_).tolist()
    free_idx = obs.free.nonzero()[0]
    if free_idx.size == 0:
        return slots
    # Only free agents choose; their order is the stable sort of their best utilities (the
    # same order as sorting every agent and skipping the busy ones).
    q_free = q[free_idx]
    avail_free = avail[free_idx]
    best = np.where(avail_free, q_free, -np.inf).max(axis=1)
    order = (-best).argsort(kind="stable").tolist()
    rows = free_idx.tolist()
    taken: set[str] = set()
    k = cfg.k_tasks
    cont, hold = cfg.continue_action, cfg.hold_action
    for r in order:
        i = rows[r]
        row_avail = avail_free[r].copy()
        if taken:
            for s, tid in enumerate(obs.task_slots[i]):
                if tid is not None and tid in taken:
                    row_avail[s] = False
        row_avail[cont] = False
        if not row_avail.any():
            row_avail[hold] = True
        if explore is not None and explore[i] and rng is not None:
            choice = int(rng.choice(np.flatnonzero(row_avail)))
        else:
            choice = int(np.where(row_avail, q_free[r], -np.inf).argmax())
        slots[i] = choice
        if choice < k:
            tid = obs.task_slots[i][choice]
            if tid is not None:
                taken.add(tid)
    return slots


def slots_to_actions(
    slots: IntArray,
    obs: Observation,
    vehicle_ids: tuple[str, ...],
    time_s: float,
    cfg: FeatureConfig,
    speeds: dict[int, SpeedLevel] | None = None,
) -> dict[str, MacroAction]:
    """The macro actions of the free agents (busy agents continue: no entry)."""
    out: dict[str, MacroAction] = {}
    k, m = cfg.k_tasks, cfg.m_stations
    speeds = speeds or {}
    acting = (obs.free & (slots != cfg.continue_action)).nonzero()[0].tolist()
    for i, a in zip(acting, slots[acting].tolist(), strict=True):
        speed = speeds.get(i, SpeedLevel.CRUISE)
        if a < k:
            tid = obs.task_slots[i][a]
            out[vehicle_ids[i]] = Serve(tid, speed) if tid is not None else Hold(time_s + cfg.hold_s)
        elif a < k + m:
            sid = obs.station_slots[i][a - k]
            out[vehicle_ids[i]] = (
                Charge(sid, cfg.charge_target_soc, speed) if sid is not None else Hold(time_s + cfg.hold_s)
            )
        else:
            out[vehicle_ids[i]] = Hold(time_s + cfg.hold_s)
    return out


def actions_to_slots(
    actions: dict[str, MacroAction], obs: Observation, vehicle_ids: tuple[str, ...], cfg: FeatureConfig
) -> IntArray:
    """The inverse of `slots_to_actions` for recording another policy's choices (hold when
    its task or station is not among the agent's slots)."""
    slots = np.full(len(vehicle_ids), cfg.continue_action, dtype=np.int64)
    for i, vid in enumerate(vehicle_ids):
        if not obs.free[i]:
            continue
        action = actions.get(vid)
        slot = cfg.hold_action
        if isinstance(action, Serve) and action.task_id in obs.task_slots[i]:
            s = obs.task_slots[i].index(action.task_id)
            slot = s if obs.avail[i, s] else cfg.hold_action
        elif isinstance(action, Charge) and action.station_id in obs.station_slots[i]:
            s = cfg.k_tasks + obs.station_slots[i].index(action.station_id)
            slot = s if obs.avail[i, s] else cfg.hold_action
        slots[i] = slot
    return slots
