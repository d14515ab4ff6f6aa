"""The typed configuration of the flat SMDP baseline (`smdp`), validated before anything runs.

Single-level SMDP Q-learning: one action picks the task, station or hold *and*
the speed level; no micro level (the world flies each leg in one piece at that
speed); variable durations with γ^ΔT; independent agents with shared parameters.
"""

from __future__ import annotations

from typing import Literal, Self

from pydantic import Field, model_validator

from policies.ahsmdp.config import ExplorationConfig
from policies.envs.smdp import EnvConfig


class FlatSmdpConfig(ExplorationConfig):
    algo: Literal["smdp"] = "smdp"
    env: EnvConfig = EnvConfig(micro=False)
    # The macro learner's settings of the shipped AH-SMDP policy, so the two differ in structure only.
    batch_episodes: int = Field(16, ge=1)
    updates_per_episode: int = Field(2, ge=0)
    buffer_episodes: int = Field(800, ge=1)
    lr: float = Field(5e-4, gt=0)
    hidden_dim: int = Field(64, ge=4)
    target_update_every: int = Field(100, ge=1)

    @model_validator(mode="after")
    def _no_micro(self) -> Self:
        if self.env.micro:
            raise ValueError("smdp has no micro level (the action names the speed): env.micro must be false")
        return self
