"""The typed configuration of the PPO baselines, MAPPO and IPPO, validated before anything runs.

Both decide at a fixed step (the env's `fixed` alignment, Δt = 30 s by
default), with the AH-SMDP featurizer and action masks and no micro level (legs
are flown at the speed the macro action names: cruise). They differ only in
the critic's input: the global state (`mappo`) or the agent's own observation (`ippo`).
"""

from __future__ import annotations

from typing import Literal, Self

from pydantic import Field, model_validator

from policies.ahsmdp.config import EpisodicConfig
from policies.envs.smdp import Alignment, EnvConfig

PPO_ALGOS = ("mappo", "ippo")


class PpoConfig(EpisodicConfig):
    algo: Literal["mappo", "ippo"] = "mappo"
    env: EnvConfig = EnvConfig(alignment=Alignment.FIXED, micro=False)
    rollout_episodes: int = Field(4, ge=1)  # episodes collected per PPO update
    ppo_epochs: int = Field(6, ge=1)  # passes over each rollout
    minibatches: int = Field(4, ge=1)  # per pass, split over decision steps
    lr: float = Field(3e-4, gt=0)
    hidden_dim: int = Field(64, ge=4)
    clip: float = Field(0.2, gt=0, lt=1)
    gae_lambda: float = Field(0.95, ge=0, le=1)
    entropy_coef: float = Field(0.01, ge=0)
    value_coef: float = Field(0.5, gt=0)
    max_grad_norm: float = Field(1.0, gt=0)

    @model_validator(mode="after")
    def _no_micro(self) -> Self:
        if self.env.micro:
            raise ValueError(f"{self.algo} has no micro level: env.micro must be false")
        return self

    @property
    def centralized_critic(self) -> bool:
        return self.algo == "mappo"
