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

import csv
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from policies.agents.rnn_agent import RnnAgent
from policies.ahsmdp.checkpoint import (
    TRAIN_STATE,
    WEIGHTS,
    is_checkpoint,
    load_manifest,
    load_tensors,
    save_checkpoint,
)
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
from policies.sim.evaluate import evaluate

log = logging.getLogger(__name__)

CSV_FIELDS = (
    "episode",
    "scenario_seed",
    "epsilon",
    "return",
    "completion_rate",
    "failure_rate",
    "energy_wh",
    "vehicles_lost",
    "macro_steps",
    "macro_loss",
    "micro_loss",
    "wall_s",
)


VALIDATION_FIELDS = ("episode", "completion_rate", "energy_wh", "vehicles_lost", "wall_s")
BEST_DIR = "best"
# Options that may differ between a run and its resumption (more episodes, other bookkeeping).
RESUMABLE_CHANGES = {"episodes", "torch_threads", "checkpoint_every", "validate_every"}
_TB_KEYS = ("ret", "completion_rate", "energy_wh", "vehicles_lost", "macro_loss", "epsilon")


class TrainingError(RuntimeError):
    """Training cannot start or resume (with the reason)."""


@dataclass
class EpisodeLog:
    episode: int
    scenario_seed: int
    epsilon: float
    ret: float
    completion_rate: float
    failure_rate: float
    energy_wh: float
    vehicles_lost: int
    macro_steps: int
    macro_loss: float
    micro_loss: float
    wall_s: float

    def row(self) -> list[Any]:
        return [
            self.episode,
            self.scenario_seed,
            round(self.epsilon, 4),
            round(self.ret, 4),
            round(self.completion_rate, 4),
            round(self.failure_rate, 4),
            round(self.energy_wh, 2),
            self.vehicles_lost,
            self.macro_steps,
            round(self.macro_loss, 6),
            round(self.micro_loss, 6),
            round(self.wall_s, 2),
        ]


class Trainer:
    def __init__(self, config: TrainConfig, out_dir: Path, command: str = "") -> None:
        self.config = config
        self.out_dir = out_dir
        self.command = command
        torch.set_num_threads(config.torch_threads)
        torch.manual_seed(config.seed)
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
        self.episode = 0
        self.wall_s = 0.0
        self.greedy = GreedyPolicy()
        self.last_logs: list[EpisodeLog] = []
        self.best_validation: tuple[float, float] | None = None  # (completion, -energy)

    # ---- resume ----

    def resume_if_possible(self) -> bool:
        if not is_checkpoint(self.out_dir):
            return False
        manifest = load_manifest(self.out_dir)
        if manifest.config.model_dump(exclude=RESUMABLE_CHANGES) != self.config.model_dump(
            exclude=RESUMABLE_CHANGES
        ):
            raise TrainingError(
                f"{self.out_dir} holds a checkpoint trained with another configuration; "
                "use another --out or the same options"
            )
        weights = load_tensors(self.out_dir, WEIGHTS, manifest)
        state = load_tensors(self.out_dir, TRAIN_STATE, manifest)

        def restore(module: torch.nn.Module, prefix: str, tensors: dict[str, Any]) -> None:
            n = len(prefix) + 1
            sub = {k[n:]: torch.from_numpy(v) for k, v in tensors.items() if k.startswith(prefix + ".")}
            module.load_state_dict(sub)

        restore(self.agent, "agent", weights)
        restore(self.micro_net, "micro", weights)
        restore(self.macro.target_agent, "target_agent", state)
        restore(self.micro.target, "micro_target", state)
        if self.mixer is not None and self.macro.target_mixer is not None:
            restore(self.mixer, "mixer", state)
            restore(self.macro.target_mixer, "target_mixer", state)
        self.episode = manifest.episodes_trained
        self.wall_s = manifest.wall_s
        # Rows written after the last checkpoint (a run killed between two) are played again.
        for name in ("metrics.csv", "validation.csv"):
            _truncate_csv(self.out_dir / name, self.episode, inclusive=name == "validation.csv")
        if is_checkpoint(self.out_dir / BEST_DIR):
            best = load_manifest(self.out_dir / BEST_DIR).metrics
            if "validation_completion" in best:
                self.best_validation = (best["validation_completion"], -best["validation_energy_wh"])
        log.info("resumed from %s at episode %d", self.out_dir, self.episode)
        return True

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

    def validate(self) -> dict[str, float]:
        cfg = self.config
        policy = self.current_policy()
        runs = evaluate(lambda: policy, cfg.env.scenario, cfg.env.n, cfg.validation_seeds)
        return {
            "validation_completion": float(np.mean([r.completion_rate for r in runs])),
            "validation_energy_wh": float(np.mean([r.energy_wh for r in runs])),
            "validation_vehicles_lost": float(np.mean([r.vehicles_lost for r in runs])),
        }

    def save_best(self, metrics: dict[str, float]) -> None:
        save_checkpoint(
            self.out_dir / BEST_DIR,
            self.config,
            {"agent": self.agent, "micro": self.micro_net},
            {},
            self.episode,
            self.wall_s,
            metrics,
            self.command,
        )

    def save(self, metrics: dict[str, float]) -> None:
        train_state: dict[str, torch.nn.Module] = {
            "target_agent": self.macro.target_agent,
            "micro_target": self.micro.target,
        }
        if self.mixer is not None and self.macro.target_mixer is not None:
            train_state["mixer"] = self.mixer
            train_state["target_mixer"] = self.macro.target_mixer
        save_checkpoint(
            self.out_dir,
            self.config,
            {"agent": self.agent, "micro": self.micro_net},
            train_state,
            self.episode,
            self.wall_s,
            metrics,
            self.command,
        )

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
                slots = actions_to_slots(acts, obs, env.world._vehicle_ids, fcfg)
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

    # ---- the loop ----

    def _validation_round(self, writer: Any, logs: list[EpisodeLog]) -> None:
        val = self.validate()
        writer.writerow(
            [
                self.episode,
                round(val["validation_completion"], 4),
                round(val["validation_energy_wh"], 2),
                round(val["validation_vehicles_lost"], 2),
                round(self.wall_s, 2),
            ]
        )
        score = _validation_score(val)
        # A policy that loses vehicles is never "best", whatever it completes.
        if val["validation_vehicles_lost"] == 0 and (
            self.best_validation is None or score > self.best_validation
        ):
            self.best_validation = score
            self.save_best({**_recent_metrics(logs), **val})
            log.info("episode %d: new best validation completion %.3f", self.episode, score[0])

    def train(self, on_episode: Callable[[EpisodeLog], None] | None = None) -> list[EpisodeLog]:
        cfg = self.config
        self.out_dir.mkdir(parents=True, exist_ok=True)
        csv_path = self.out_dir / "metrics.csv"
        new_file = not csv_path.exists() or self.episode == 0
        writer_file = csv_path.open("w" if new_file else "a", newline="")
        writer = csv.writer(writer_file)
        if new_file:
            writer.writerow(CSV_FIELDS)
        tb = _tensorboard(self.out_dir)
        logs: list[EpisodeLog] = []
        val_path = self.out_dir / "validation.csv"
        val_new = not val_path.exists() or self.episode == 0
        val_file = val_path.open("w" if val_new else "a", newline="")
        val_writer = csv.writer(val_file)
        if val_new:
            val_writer.writerow(VALIDATION_FIELDS)
        try:
            while self.episode < cfg.episodes:
                started = time.perf_counter()
                data, entry = self.run_episode(self.episode)
                self.replay.add(data)
                entry.macro_loss, entry.micro_loss = self.learn(self.episode)
                self.wall_s += time.perf_counter() - started
                entry.wall_s = self.wall_s
                self.episode += 1
                writer.writerow(entry.row())
                if tb is not None:
                    for key in (
                        "ret",
                        "completion_rate",
                        "energy_wh",
                        "vehicles_lost",
                        "macro_loss",
                        "epsilon",
                    ):
                        tb.add_scalar(key, getattr(entry, key), entry.episode)
                logs.append(entry)
                if on_episode is not None:
                    on_episode(entry)
                if cfg.validate_every and (
                    self.episode % cfg.validate_every == 0 or self.episode == cfg.episodes
                ):
                    self._validation_round(val_writer, logs)
                    val_file.flush()
                if self.episode % cfg.checkpoint_every == 0 or self.episode == cfg.episodes:
                    writer_file.flush()
                    self.save(_recent_metrics(logs))
        finally:
            writer_file.close()
            val_file.close()
            if tb is not None:
                tb.close()
        self.last_logs = logs
        return logs


def _truncate_csv(path: Path, episodes_done: int, inclusive: bool) -> None:
    """Keep the header and the rows of episodes already in the checkpoint."""
    if not path.exists():
        return
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return
    limit = episodes_done + 1 if inclusive else episodes_done
    kept = [rows[0]] + [r for r in rows[1:] if r and int(r[0]) < limit]
    with path.open("w", newline="") as f:
        csv.writer(f).writerows(kept)


def _validation_score(metrics: dict[str, float]) -> tuple[float, float]:
    return (round(metrics["validation_completion"], 6), -metrics["validation_energy_wh"])


def _recent_metrics(logs: list[EpisodeLog], window: int = 50) -> dict[str, float]:
    recent = logs[-window:]
    if not recent:
        return {}
    return {
        "train_return_mean_last50": float(np.mean([e.ret for e in recent])),
        "train_completion_mean_last50": float(np.mean([e.completion_rate for e in recent])),
        "train_vehicles_lost_mean_last50": float(np.mean([e.vehicles_lost for e in recent])),
    }


def _tensorboard(out_dir: Path) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter  # needs the tensorboard package
    except ImportError:
        return None
    return SummaryWriter(str(out_dir / "tensorboard"))
