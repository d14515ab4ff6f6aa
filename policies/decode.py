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

from policies.features import FeatureConfig, Observation
from policies.interface import Charge, Hold, MacroAction, Serve, SpeedLevel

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
    masked = np.where(avail, q, -np.inf)
    best = masked.max(axis=1)
    explore = np.zeros(n, dtype=np.bool_)
    if epsilon > 0.0:
        if rng is None:
            raise ValueError("exploration needs a random generator")
        explore = np.asarray(rng.random(n) < epsilon, dtype=np.bool_)
    taken: set[str] = set()
    k = cfg.k_tasks
    for i in np.argsort(-best, kind="stable").tolist():
        if not obs.free[i]:
            continue
        row_avail = avail[i].copy()
        for s, tid in enumerate(obs.task_slots[i]):
            if tid is not None and tid in taken:
                row_avail[s] = False
        row_avail[cfg.continue_action] = False
        if not row_avail.any():
            row_avail[cfg.hold_action] = True
        if explore[i] and rng is not None:
            choice = int(rng.choice(np.flatnonzero(row_avail)))
        else:
            choice = int(np.argmax(np.where(row_avail, q[i], -np.inf)))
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
    for i, a in enumerate(slots.tolist()):
        if not obs.free[i] or a == cfg.continue_action:
            continue
        speed = (speeds or {}).get(i, SpeedLevel.CRUISE)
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
