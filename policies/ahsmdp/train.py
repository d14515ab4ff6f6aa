"""Training AH-SMDP: episodes of the SMDP env, QMIX on the macro level, SMDP DQN on the micro.

One episode: reset the env on a fresh training scenario seed, let the agents
choose ε-greedily among available slots (conflict rule applied), let the
micro level choose ε-greedily at each checkpoint within its mask, record the
episode and the micro transitions, then train both levels from replay.
Every `checkpoint_every` episodes (and at the end) a checkpoint is written
into the output directory and one row per episode is appended to `metrics.csv`
(also to TensorBoard when it is installed). Every `validate_every` episodes the
current networks are decoded greedily on the validation seeds (`validation.csv`)
and the best so far (completion, then energy; never one that lost a vehicle)
is kept as a checkpoint in `OUT/best`. Running again with the same
output directory resumes from the last checkpoint: weights, target networks
and the episode counter are restored; replay and optimiser moments start afresh.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch

from policies.agents.rnn_agent import RnnAgent
from policies.ahsmdp.config import TrainConfig, training_scenario_seed
from policies.ahsmdp.numpy_agent import NumpyMlp, NumpyRnnAgent
from policies.ahsmdp.policy import AhSmdpPolicy, GreedyMicro
from policies.decode import actions_to_slots, select_slots
from policies.envs.smdp import SmdpEnv
from policies.greedy import GreedyPolicy
from policies.learners.buffer import Episode, EpisodeReplay, TransitionReplay
from policies.learners.micro import MicroLearner, MicroQNet
from policies.learners.qmix import MacroLearner
from policies.micro import MICRO_OBS_DIM, N_MICRO_ACTIONS
from policies.mixers.qmix import QMixer
from policies.train_loop import (
    BEST_DIR,
    CSV_FIELDS,
    RESUMABLE_CHANGES,
    VALIDATION_FIELDS,
    EpisodeLog,
    EpisodicTrainer,
    TrainingError,
)

__all__ = [
    "BEST_DIR",
    "CSV_FIELDS",
    "RESUMABLE_CHANGES",
    "VALIDATION_FIELDS",
    "EpisodeLog",
    "Trainer",
    "TrainingError",
]

log = logging.getLogger(__name__)


class Trainer(EpisodicTrainer):
    config: TrainConfig

    def __init__(self, config: TrainConfig, out_dir: Path, command: str = "") -> None:
        super().__init__(config, out_dir, command)
        self.env = SmdpEnv(config.env)
        info = self.env.info()
        self.n_agents = info["n_agents"]
        self.agent = RnnAgent(info["obs_dim"], info["n_actions"], config.hidden_dim)
        self.mixer = (
            QMixer(info["n_agents"], info["state_dim"], config.mixer_embed_dim) if config.hierarchy else None
        )
        self.macro = MacroLearner(
            self.agent, self.mixer, config.lr, target_update_every=config.target_update_every
        )
        self.micro_net = MicroQNet(MICRO_OBS_DIM, N_MICRO_ACTIONS, config.micro_hidden_dim)
        self.micro = MicroLearner(self.micro_net, config.micro_lr)
        self.replay = EpisodeReplay(config.buffer_episodes)
        self.micro_replay = TransitionReplay(config.micro_buffer, MICRO_OBS_DIM, N_MICRO_ACTIONS)
        self.greedy = GreedyPolicy()

    # ---- what the episode loop saves and restores ----

    def execution_modules(self) -> dict[str, torch.nn.Module]:
        return {"agent": self.agent, "micro": self.micro_net}

    def train_state_modules(self) -> dict[str, torch.nn.Module]:
        state: dict[str, torch.nn.Module] = {
            "target_agent": self.macro.target_agent,
            "micro_target": self.micro.target,
        }
        if self.mixer is not None and self.macro.target_mixer is not None:
            state["mixer"] = self.mixer
            state["target_mixer"] = self.macro.target_mixer
        return state

    def current_policy(self) -> AhSmdpPolicy:
        """The networks as they are now, as an executable policy (numpy, greedy decoding)."""
        env_cfg = self.config.env

        def arrays(module: torch.nn.Module) -> dict[str, Any]:
            return {k: v.detach().numpy().copy() for k, v in module.state_dict().items()}

        micro = (
            GreedyMicro(NumpyMlp(arrays(self.micro_net)), env_cfg.masking, env_cfg.reward)
            if env_cfg.micro
            else None
        )
        return AhSmdpPolicy(NumpyRnnAgent(arrays(self.agent)), env_cfg.features, micro)

    # ---- one episode ----

    def run_episode(self, episode: int) -> tuple[Episode, EpisodeLog]:
        cfg = self.config
        seed = training_scenario_seed(cfg.seed, episode)
        rng = np.random.default_rng([cfg.seed, episode])
        eps = cfg.epsilon(episode)
        demo = episode < cfg.demo_episodes
        env = self.env
        micro_net = self.micro_net

        def micro_choose(feats: np.ndarray[Any, Any], mask: np.ndarray[Any, Any]) -> int:
            if rng.random() < eps:
                return int(rng.choice(np.flatnonzero(mask)))
            with torch.no_grad():
                q = micro_net(torch.from_numpy(feats)).numpy()
            return int(np.argmax(np.where(mask, q, -np.inf)))

        env.micro_chooser = micro_choose
        obs = env.reset(seed)
        fcfg = cfg.env.features
        h = self.agent.init_hidden(env.n_agents)
        rec_obs, rec_avail, rec_state = [obs.obs], [obs.avail], [obs.state]
        rec_act, rec_rew, rec_disc, rec_term = [], [], [], []
        ret = 0.0
        while not env.done:
            with torch.no_grad():
                q, h = self.agent(torch.from_numpy(obs.obs), h)
            if demo:
                acts = dict(self.greedy.decide(env.snapshot))
                slots = actions_to_slots(acts, obs, env.world.vehicle_ids, fcfg)
            else:
                slots = select_slots(q.numpy(), obs, fcfg, eps, rng)
            res = env.step(slots)
            rec_act.append(slots)
            rec_rew.append(res.rewards)
            rec_disc.append(res.discount)
            rec_term.append(res.done)
            ret += float(res.rewards.sum())
            obs = res.obs
            rec_obs.append(obs.obs)
            rec_avail.append(obs.avail)
            rec_state.append(obs.state)
        for tr in env.micro_transitions:
            self.micro_replay.add(
                tr.obs, tr.action, tr.reward, tr.discount, tr.next_obs, tr.next_mask, tr.done
            )
        episode_data = Episode(
            obs=np.stack(rec_obs),
            avail=np.stack(rec_avail),
            state=np.stack(rec_state),
            actions=np.stack(rec_act) if rec_act else np.zeros((0, env.n_agents), dtype=np.int64),
            rewards=np.stack(rec_rew) if rec_rew else np.zeros((0, env.n_agents), dtype=np.float32),
            discount=np.array(rec_disc, dtype=np.float32),
            terminal=np.array(rec_term, dtype=np.bool_),
        )
        m = env.metrics()
        return episode_data, EpisodeLog(
            episode, seed, eps, ret, m.completion_rate, m.failure_rate, m.energy_wh, m.vehicles_lost,
            len(rec_act), 0.0, 0.0, 0.0,
        )  # fmt: skip

    def learn(self, episode: int) -> tuple[float, float]:
        cfg = self.config
        rng = np.random.default_rng([cfg.seed, episode, 1])
        macro_loss = micro_loss = 0.0
        if len(self.replay) >= min(cfg.batch_episodes, 4):
            for _ in range(cfg.updates_per_episode):
                macro_loss = self.macro.train(self.replay.sample(cfg.batch_episodes, rng))
        if cfg.env.micro and len(self.micro_replay) >= cfg.micro_batch:
            for _ in range(cfg.micro_updates_per_episode):
                micro_loss = self.micro.train(self.micro_replay, cfg.micro_batch, rng)
        return macro_loss, micro_loss

    def collect(self, episode: int) -> EpisodeLog:
        data, entry = self.run_episode(episode)
        self.replay.add(data)
        return entry
