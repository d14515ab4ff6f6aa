"""Training the flat SMDP baseline: independent SMDP Q-learning (double DQN, γ^ΔT targets) of one
shared GRU agent over (slot, speed) actions, from an episode replay, with AH-SMDP's macro
learner without a mixer (`policies.learners.qmix.MacroLearner`); no micro level. The episode
loop, metrics, validation and checkpoints are `policies.train_loop`'s."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from policies.agents.rnn_agent import RnnAgent
from policies.ahsmdp.config import training_scenario_seed
from policies.ahsmdp.numpy_agent import NumpyRnnAgent
from policies.envs.smdp import SmdpEnv
from policies.learners.buffer import Episode, EpisodeReplay
from policies.learners.qmix import MacroLearner
from policies.smdp_flat.actions import flat_avail, n_flat_actions, select_flat
from policies.smdp_flat.config import FlatSmdpConfig
from policies.smdp_flat.policy import FlatSmdpPolicy
from policies.train_loop import EpisodeLog, EpisodicTrainer


class FlatSmdpTrainer(EpisodicTrainer):
    config: FlatSmdpConfig

    def __init__(self, config: FlatSmdpConfig, out_dir: Path, command: str = "") -> None:
        super().__init__(config, out_dir, command)
        self.env = SmdpEnv(config.env)
        info = self.env.info()
        self.n_agents = info["n_agents"]
        self.agent = RnnAgent(info["obs_dim"], n_flat_actions(config.env.features), config.hidden_dim)
        self.macro = MacroLearner(self.agent, None, config.lr, target_update_every=config.target_update_every)
        self.replay = EpisodeReplay(config.buffer_episodes)

    def execution_modules(self) -> dict[str, torch.nn.Module]:
        return {"agent": self.agent}

    def train_state_modules(self) -> dict[str, torch.nn.Module]:
        return {"target_agent": self.macro.target_agent}

    def current_policy(self) -> FlatSmdpPolicy:
        arrays = {k: v.detach().numpy().copy() for k, v in self.agent.state_dict().items()}
        return FlatSmdpPolicy(NumpyRnnAgent(arrays), self.config.env.features)

    def collect(self, episode: int) -> EpisodeLog:
        cfg = self.config
        fcfg = cfg.env.features
        seed = training_scenario_seed(cfg.seed, episode)
        rng = np.random.default_rng([cfg.seed, episode])
        eps = cfg.epsilon(episode)
        env = self.env
        obs = env.reset(seed)
        h = self.agent.init_hidden(env.n_agents)
        rec: dict[str, list[Any]] = {k: [] for k in ("actions", "rewards", "discount", "terminal")}
        rec.update(obs=[obs.obs], avail=[flat_avail(obs.avail, fcfg)], state=[obs.state])
        ret = 0.0
        while not env.done:
            with torch.no_grad():
                q, h = self.agent(torch.from_numpy(obs.obs), h)
            slots, flat, speeds = select_flat(q.numpy(), obs, fcfg, eps, rng)
            res = env.step(slots, speeds)
            obs = res.obs
            for key, value in (
                ("actions", flat), ("rewards", res.rewards), ("discount", res.discount),
                ("terminal", res.done), ("obs", obs.obs), ("avail", flat_avail(obs.avail, fcfg)),
                ("state", obs.state),
            ):  # fmt: skip
                rec[key].append(value)
            ret += float(res.rewards.sum())
        n = env.n_agents
        self.replay.add(
            Episode(
                obs=np.stack(rec["obs"]),
                avail=np.stack(rec["avail"]),
                state=np.stack(rec["state"]),
                actions=np.stack(rec["actions"]) if rec["actions"] else np.zeros((0, n), dtype=np.int64),
                rewards=np.stack(rec["rewards"]) if rec["rewards"] else np.zeros((0, n), dtype=np.float32),
                discount=np.array(rec["discount"], dtype=np.float32),
                terminal=np.array(rec["terminal"], dtype=np.bool_),
            )
        )
        m = env.metrics()
        return EpisodeLog(
            episode, seed, eps, ret, m.completion_rate, m.failure_rate, m.energy_wh, m.vehicles_lost,
            len(rec["actions"]), 0.0, 0.0, 0.0,
        )  # fmt: skip

    def learn(self, episode: int) -> tuple[float, float]:
        cfg = self.config
        rng = np.random.default_rng([cfg.seed, episode, 1])
        loss = 0.0
        if len(self.replay) >= min(cfg.batch_episodes, 4):
            for _ in range(cfg.updates_per_episode):
                loss = self.macro.train(self.replay.sample(cfg.batch_episodes, rng))
        return loss, 0.0
