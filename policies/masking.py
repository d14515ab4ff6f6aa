"""State-aware action masking of the micro level (paper §3.5.2, Algorithm 1).

Three tiers, checked in order; the mask is never empty:
1. Safety shield: E_ratio ≤ E_critical, or E_ratio ≤ E_low while ω_e exceeds its
   threshold → recharge only (on a task leg: divert to charge; on a charge leg:
   fly on at the best-range speed).
2. Deadline avoidance: ρ_time > 0.9 → the slow actions (eco, cruise, hover) are
   masked: fast, or divert.
3. Otherwise every action is open.
Structurally (with or without masking): divert and hover only on task legs,
and at most `MAX_HOVERS_PER_LEG` hovers on one leg.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from policies.interface import BoolArray
from policies.micro import MAX_HOVERS_PER_LEG, N_MICRO_ACTIONS, MicroAction
from policies.reward import RewardConfig, omega_energy


class MaskingConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    enabled: bool = True  # False: the --no-masking ablation (only the structural mask stays)
    e_critical: float = Field(0.08, ge=0, le=1)
    e_low: float = Field(0.15, ge=0, le=1)
    omega_e_threshold: float = Field(5.0, ge=0)
    rho_urgent: float = Field(0.9, ge=0)


class Tier:
    SAFETY = 1
    DEADLINE = 2
    FREE = 3


def _shield_omega_e(e_ratio: float, reward_cfg: RewardConfig) -> float:
    """ω_e as the shield reads it: the adaptive curve even when the reward's weights are static
    (the H-SMDP ablation), so an ablation of the reward does not also switch off a safety
    clause."""
    if not reward_cfg.adaptive:
        reward_cfg = reward_cfg.model_copy(update={"adaptive": True})
    return omega_energy(e_ratio, reward_cfg)


def micro_tier(e_ratio: float, rho_time: float, mask_cfg: MaskingConfig, reward_cfg: RewardConfig) -> int:
    """Which tier of Algorithm 1 applies."""
    if e_ratio <= mask_cfg.e_critical:
        return Tier.SAFETY
    if e_ratio <= mask_cfg.e_low and _shield_omega_e(e_ratio, reward_cfg) > mask_cfg.omega_e_threshold:
        return Tier.SAFETY
    if rho_time > mask_cfg.rho_urgent:
        return Tier.DEADLINE
    return Tier.FREE


def micro_mask(
    e_ratio: float,
    rho_time: float,
    on_charge_leg: bool,
    mask_cfg: MaskingConfig,
    reward_cfg: RewardConfig,
    hovers_on_leg: int = 0,
) -> BoolArray:
    """The available micro actions (True = allowed), indexed by `MicroAction`."""
    mask = np.ones(N_MICRO_ACTIONS, dtype=np.bool_)
    if on_charge_leg:
        mask[MicroAction.DIVERT] = False  # already on the way to charge
        mask[MicroAction.HOVER] = False  # waiting for a pad is done landed, for free
    if hovers_on_leg >= MAX_HOVERS_PER_LEG:
        mask[MicroAction.HOVER] = False
    if not mask_cfg.enabled:
        return mask
    tier = micro_tier(e_ratio, 0.0 if on_charge_leg else rho_time, mask_cfg, reward_cfg)
    if tier == Tier.SAFETY:
        mask[:] = False
        mask[MicroAction.ECO if on_charge_leg else MicroAction.DIVERT] = True
    elif tier == Tier.DEADLINE:
        mask[[MicroAction.ECO, MicroAction.CRUISE, MicroAction.HOVER]] = False
    if not mask.any():  # cannot happen by construction; keep the guarantee explicit
        mask[MicroAction.CRUISE] = True
    return mask
