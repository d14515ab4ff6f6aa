"""The SMDP targets, as pure tensor functions (tested against hand-made batches)."""

from __future__ import annotations

import torch


def smdp_macro_target(
    rewards_sum: torch.Tensor, discount: torch.Tensor, terminal: torch.Tensor, next_q_tot: torch.Tensor
) -> torch.Tensor:
    """y_K = Σ_i R_i,K + γ^ΔT_K · Q_tot(S_K+1, argmax) (no bootstrap past a terminal step)."""
    return rewards_sum + discount * (~terminal).to(rewards_sum.dtype) * next_q_tot


def smdp_micro_target(
    reward: torch.Tensor, discount: torch.Tensor, done: torch.Tensor, next_q_max: torch.Tensor
) -> torch.Tensor:
    """y = Σ_{k<τ} γ^k r + γ^τ · max_u Q(s', u); `reward` already holds the discounted sum."""
    return reward + discount * (~done).to(reward.dtype) * next_q_max


def masked_argmax(q: torch.Tensor, avail: torch.Tensor) -> torch.Tensor:
    """argmax over the last axis among available actions (never an unavailable one)."""
    return torch.where(avail, q, torch.full_like(q, -torch.inf)).argmax(dim=-1)
