"""The typed training configurations, validated before anything runs.

`EpisodicConfig` holds what every learner's episode loop needs (environment,
seed, budget, checkpoints, validation); `ExplorationConfig` adds the ε
schedule of the value-based learners; `TrainConfig` is AH-SMDP's. The learned
baselines' configurations (`policies.ppo.config`, `policies.smdp_flat.config`)
build on the same bases, and a checkpoint's manifest holds whichever one made it.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from policies.envs.smdp import EnvConfig

# Scenario seeds used in training are 1e6·(seed + 1) + episode, far from the held-out
# evaluation seeds (100–104 by convention), so no training episode is ever evaluated on.
TRAIN_SEED_BASE = 1_000_000


def training_scenario_seed(seed: int, episode: int) -> int:
    return TRAIN_SEED_BASE * (seed + 1) + episode


class EpisodicConfig(BaseModel):
    """What the episode loop of every learner reads (`policies.train_loop`)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    env: EnvConfig = EnvConfig()
    seed: int = Field(0, ge=0)
    episodes: int = Field(1500, ge=1)
    checkpoint_every: int = Field(50, ge=1)
    # Greedy-decoded validation every this many episodes (0: off) on seeds that are neither
    # training nor the held-out evaluation seeds; the best one is kept in OUT/best.
    validate_every: int = Field(50, ge=0)
    validation_seeds: tuple[int, ...] = tuple(range(900, 910))
    torch_threads: int = Field(1, ge=1)


class ExplorationConfig(EpisodicConfig):
    """ε-greedy exploration, decayed linearly over the first episodes."""

    epsilon_start: float = Field(1.0, ge=0, le=1)
    epsilon_end: float = Field(0.05, ge=0, le=1)
    epsilon_decay_episodes: int = Field(600, ge=1)

    def epsilon(self, episode: int) -> float:
        frac = min(1.0, episode / self.epsilon_decay_episodes)
        return self.epsilon_start + frac * (self.epsilon_end - self.epsilon_start)


class TrainConfig(ExplorationConfig):
    algo: Literal["ahsmdp"] = "ahsmdp"
    hierarchy: bool = True  # False: the A-SMDP ablation (independent SMDP Q-learning, no mixer)
    batch_episodes: int = Field(16, ge=1)
    # Two gradient steps per episode: held-out validation completion 0.83–0.85 with one,
    # 0.89–0.91 with two, at the same episode budget (docs/training.md).
    updates_per_episode: int = Field(2, ge=0)
    buffer_episodes: int = Field(800, ge=1)
    lr: float = Field(5e-4, gt=0)
    hidden_dim: int = Field(64, ge=4)
    mixer_embed_dim: int = Field(32, ge=2)
    target_update_every: int = Field(100, ge=1)  # macro gradient updates between target syncs
    # Episodes at the start whose behaviour is the greedy dispatcher (its actions are
    # recorded as slots and learned from off-policy): a warm start, 0 to switch off.
    demo_episodes: int = Field(0, ge=0)
    micro_hidden_dim: int = Field(64, ge=4)
    micro_batch: int = Field(128, ge=1)
    micro_updates_per_episode: int = Field(4, ge=0)
    micro_buffer: int = Field(50_000, ge=1)
    micro_lr: float = Field(5e-4, gt=0)
