"""The flat SMDP's action layout: every task and station slot once per speed level, then hold, continue.

    [task 0 eco, task 0 cruise, task 0 fast, …, station M−1 fast | hold | continue]

A flat action's availability is its slot's (the AH-SMDP masks, which already
ask for feasibility at full speed). Decoding keeps AH-SMDP's conflict rule on
slots: each slot's utility is the best over its speeds, `select_slots` picks
the slots (one task, one vehicle), and each chosen slot flies at its best
speed (exploring: a uniformly random one).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from policies.decode import select_slots
from policies.interface import SpeedLevel
from policies.observation import FeatureConfig, Observation

F32 = NDArray[np.float32]
IntArray = NDArray[np.int64]

SPEEDS = (SpeedLevel.ECO, SpeedLevel.CRUISE, SpeedLevel.FAST)
N_SPEEDS = len(SPEEDS)


def n_flat_actions(cfg: FeatureConfig) -> int:
    return (cfg.k_tasks + cfg.m_stations) * N_SPEEDS + 2


def flat_avail(avail: NDArray[np.bool_], cfg: FeatureConfig) -> NDArray[np.bool_]:
    """[.., K+M+2] slot availability -> [.., (K+M)·3+2] flat availability."""
    moving = cfg.k_tasks + cfg.m_stations
    per_speed = np.repeat(avail[..., :moving], N_SPEEDS, axis=-1)
    return np.concatenate([per_speed, avail[..., moving:]], axis=-1)


def slot_utilities(q_flat: F32, cfg: FeatureConfig) -> F32:
    """[N, flat] -> [N, K+M+2]: a slot's utility is its best speed's."""
    moving = cfg.k_tasks + cfg.m_stations
    n = q_flat.shape[0]
    per_slot = q_flat[:, : moving * N_SPEEDS].reshape(n, moving, N_SPEEDS).max(axis=-1)
    return np.concatenate([per_slot, q_flat[:, moving * N_SPEEDS :]], axis=-1).astype(np.float32)


def to_flat(slot: int, speed: int, cfg: FeatureConfig) -> int:
    moving = cfg.k_tasks + cfg.m_stations
    if slot < moving:
        return slot * N_SPEEDS + speed
    return moving * N_SPEEDS + (slot - moving)


def select_flat(
    q_flat: F32,
    obs: Observation,
    cfg: FeatureConfig,
    epsilon: float = 0.0,
    rng: np.random.Generator | None = None,
) -> tuple[IntArray, IntArray, dict[int, SpeedLevel]]:
    """(slots [N], flat actions [N], speed of each agent that moves)."""
    slots = select_slots(slot_utilities(q_flat, cfg), obs, cfg, epsilon, rng)
    moving = cfg.k_tasks + cfg.m_stations
    flat = np.empty_like(slots)
    speeds: dict[int, SpeedLevel] = {}
    for i, s in enumerate(slots.tolist()):
        speed = 0
        if s < moving:
            if epsilon > 0.0 and rng is not None and rng.random() < epsilon:
                speed = int(rng.integers(N_SPEEDS))
            else:
                speed = int(q_flat[i, s * N_SPEEDS : (s + 1) * N_SPEEDS].argmax())
            speeds[i] = SPEEDS[speed]
        flat[i] = to_flat(s, speed, cfg)
    return slots, flat, speeds
