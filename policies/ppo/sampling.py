"""Sampling slots from a masked softmax policy, with the conflict rule of `policies.decode`.

Free agents are served in descending order of their best open logit (the
order `select_slots` uses for greedy decoding); each samples from its softmax
over the slots still open to it (available, not a task an agent before it
took, never `continue`; only hold when nothing else is left). That reduced mask
is returned per agent: it is what the sample was drawn from, so the PPO loss
recomputes the same distribution.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from policies.observation import FeatureConfig, Observation

F32 = NDArray[np.float32]


@dataclass(frozen=True)
class SampledSlots:
    slots: NDArray[np.int64]  # [N] (busy agents: continue)
    masks: NDArray[np.bool_]  # [N, A] what each choice was drawn from (busy: continue only)
    logp: F32  # [N] log-probability of the choice (busy: 0)
    deciders: NDArray[np.bool_]  # [N] free with more than one slot open


def sample_slots(logits: F32, obs: Observation, cfg: FeatureConfig, rng: np.random.Generator) -> SampledSlots:
    n, a = logits.shape
    cont, hold, k = cfg.continue_action, cfg.hold_action, cfg.k_tasks
    slots = np.full(n, cont, dtype=np.int64)
    masks = np.zeros((n, a), dtype=np.bool_)
    masks[:, cont] = True
    logp = np.zeros(n, dtype=np.float32)
    deciders = np.zeros(n, dtype=np.bool_)
    free_idx = obs.free.nonzero()[0].tolist()
    best = {i: float(np.where(obs.avail[i], logits[i], -np.inf).max()) for i in free_idx}
    taken: set[str] = set()
    for i in sorted(free_idx, key=lambda j: -best[j]):
        row = obs.avail[i].copy()
        row[cont] = False
        for s, tid in enumerate(obs.task_slots[i]):
            if tid is not None and tid in taken:
                row[s] = False
        if not row.any():
            row[hold] = True
        z = np.where(row, logits[i].astype(np.float64), -np.inf)
        z -= z.max()
        p = np.exp(z)
        p /= p.sum()
        choice = int(rng.choice(a, p=p))
        slots[i], masks[i], logp[i] = choice, row, np.log(p[choice])
        deciders[i] = int(row.sum()) > 1
        if choice < k:
            tid = obs.task_slots[i][choice]
            if tid is not None:
                taken.add(tid)
    return SampledSlots(slots, masks, logp, deciders)
