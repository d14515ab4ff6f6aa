"""Training MAPPO / IPPO: episodes of the SMDP env at the fixed decision step, a PPO update
every `rollout_episodes` episodes (`policies.learners.ppo`); the episode loop, metrics,
validation and checkpoints are `policies.train_loop`'s, the same as AH-SMDP's."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from policies.agents.mlp_agent import MlpNet
from policies.ahsmdp.config import training_scenario_seed
from policies.ahsmdp.numpy_agent import NumpyMlp
from policies.envs.smdp import SmdpEnv
from policies.learners.ppo import PpoHyper, PpoLearner, Rollout
from policies.ppo.config import PpoConfig
from policies.ppo.policy import PpoPolicy
from policies.ppo.sampling import sample_slots
from policies.train_loop import EpisodeLog, EpisodicTrainer


class PpoTrainer(EpisodicTrainer):
    config: PpoConfig

    def __init__(self, config: PpoConfig, out_dir: Path, command: str = "") -> None:
        super().__init__(config, out_dir, command)
        self.env = SmdpEnv(config.env)
        info = self.env.info()
        self.n_agents = info["n_agents"]
        self.actor = MlpNet(info["obs_dim"], info["n_actions"], config.hidden_dim)
        critic_in = info["state_dim"] if config.centralized_critic else info["obs_dim"]
        self.critic = MlpNet(critic_in, 1, config.hidden_dim)
        hyper = PpoHyper(
            epochs=config.ppo_epochs,
            minibatches=config.minibatches,
            clip=config.clip,
            gae_lambda=config.gae_lambda,
            entropy_coef=config.entropy_coef,
            value_coef=config.value_coef,
            max_grad_norm=config.max_grad_norm,
            lr=config.lr,
        )
        self.learner = PpoLearner(self.actor, self.critic, config.centralized_critic, hyper)
        self.rollouts: list[Rollout] = []

    def execution_modules(self) -> dict[str, torch.nn.Module]:
        return {"actor": self.actor}

    def train_state_modules(self) -> dict[str, torch.nn.Module]:
        return {"critic": self.critic, "value_norm": self.learner.normalizer}

    def current_policy(self) -> PpoPolicy:
        arrays = {k: v.detach().numpy().copy() for k, v in self.actor.state_dict().items()}
        return PpoPolicy(NumpyMlp(arrays), self.config.env.features, name=self.config.algo)

    def collect(self, episode: int) -> EpisodeLog:
        cfg = self.config
        seed = training_scenario_seed(cfg.seed, episode)
        rng = np.random.default_rng([cfg.seed, episode])
        env = self.env
        obs = env.reset(seed)
        rec: dict[str, list[Any]] = {k: [] for k in Rollout.__dataclass_fields__}
        ret = 0.0
        while not env.done:
            with torch.no_grad():
                logits = self.actor(torch.from_numpy(obs.obs)).numpy()
            sampled = sample_slots(logits, obs, cfg.env.features, rng)
            res = env.step(sampled.slots)
            team = float(res.rewards.sum())
            for key, value in (
                ("obs", obs.obs), ("state", obs.state), ("masks", sampled.masks),
                ("actions", sampled.slots), ("logp", sampled.logp), ("deciders", sampled.deciders),
                ("rewards", team), ("discount", res.discount), ("terminal", res.done),
            ):  # fmt: skip
                rec[key].append(value)
            ret += team
            obs = res.obs
        if rec["actions"]:
            self.rollouts.append(
                Rollout(
                    obs=np.stack(rec["obs"]),
                    state=np.stack(rec["state"]),
                    masks=np.stack(rec["masks"]),
                    actions=np.stack(rec["actions"]),
                    logp=np.stack(rec["logp"]),
                    deciders=np.stack(rec["deciders"]),
                    rewards=np.array(rec["rewards"], dtype=np.float32),
                    discount=np.array(rec["discount"], dtype=np.float32),
                    terminal=np.array(rec["terminal"], dtype=np.bool_),
                )
            )
        m = env.metrics()
        return EpisodeLog(
            episode, seed, 0.0, ret, m.completion_rate, m.failure_rate, m.energy_wh, m.vehicles_lost,
            len(rec["actions"]), 0.0, 0.0, 0.0,
        )  # fmt: skip

    def learn(self, episode: int) -> tuple[float, float]:
        if len(self.rollouts) < self.config.rollout_episodes:
            return 0.0, 0.0
        rng = np.random.default_rng([self.config.seed, episode, 1])
        loss = self.learner.update(self.rollouts, rng)
        self.rollouts = []
        return loss, 0.0
