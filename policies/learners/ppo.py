"""The PPO learning rule of the MAPPO and IPPO baselines (one module: they differ by the critic's input).

- **Advantages**: GAE over each episode's decision steps, with the step's own
  discount (γ^ΔT; at the fixed alignment γ^30 s every step) and no bootstrap
  past a terminal step: δ_t = r_t + γ_t V(s_t+1) − V(s_t), A_t = δ_t + γ_t λ A_t+1.
- **Reward**: the team's, Σ_i R_i,K (the same R_i as AH-SMDP's macro level),
  shared by every agent, as MAPPO and IPPO are usually run on cooperative tasks.
- **Critic**: `centralized` (MAPPO) V(S_K) on the global state, one value per
  step for every agent; otherwise (IPPO) V(o_i) on each agent's own observation.
- **Value normalisation**: the critic predicts returns standardised by a running
  mean and variance (`ValueNormalizer`); GAE works on the de-normalised values.
- **Policy loss**: clipped PPO surrogate over the agents that actually chose
  (free, more than one slot open), with their advantages standardised per
  update, plus an entropy bonus. The action masks are the ones sampling used
  (availability minus the slots the conflict rule closed), applied to the
  logits in the loss as at sampling, so a masked slot never gets probability.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from policies.agents.mlp_agent import MlpNet
from policies.interface import FloatArray

F32 = NDArray[np.float32]

# Logit of a masked action: finite, so softmax gives exactly 0 and no NaN appears anywhere.
MASKED_LOGIT = -1e9


def gae(
    rewards: FloatArray,
    values: FloatArray,
    next_values: FloatArray,
    discounts: FloatArray,
    terminal: NDArray[np.bool_],
    lam: float,
) -> tuple[FloatArray, FloatArray]:
    """Advantages and returns over one episode. rewards, discounts, terminal: [T];
    values, next_values: [T] or [T, N] (a column per agent). Returns (A, A + V)."""
    t_len = rewards.shape[0]
    shape = values.shape
    r = rewards.reshape((t_len,) + (1,) * (len(shape) - 1))
    cont = (discounts * (~terminal)).reshape(r.shape)
    delta = r + cont * next_values - values
    adv = np.zeros(shape, dtype=np.float64)
    running = np.zeros(shape[1:], dtype=np.float64)
    for t in range(t_len - 1, -1, -1):
        running = delta[t] + cont[t] * lam * running
        adv[t] = running
    return adv, adv + values


class ValueNormalizer(nn.Module):
    """Running mean and variance of the value targets (kept as buffers, so checkpoints hold them)."""

    mean: torch.Tensor
    var: torch.Tensor
    count: torch.Tensor

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros((), dtype=torch.float64))
        self.register_buffer("var", torch.ones((), dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))

    def update(self, x: torch.Tensor) -> None:
        x = x.detach().to(torch.float64).flatten()
        n = float(x.numel())
        if n == 0:
            return
        b_mean, b_var = x.mean(), x.var(unbiased=False)
        total = self.count + n
        delta = b_mean - self.mean
        self.mean += delta * n / total
        self.var = (self.var * self.count + b_var * n + delta**2 * self.count * n / total) / total
        self.count = total

    @property
    def std(self) -> torch.Tensor:
        return self.var.clamp(min=1e-8).sqrt()

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return ((x - self.mean) / self.std).to(x.dtype)

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x * self.std + self.mean).to(x.dtype)


@dataclass
class Rollout:
    """One episode of T decision steps as the actor saw and sampled them."""

    obs: F32  # [T, N, obs_dim]
    state: F32  # [T, S]
    masks: NDArray[np.bool_]  # [T, N, A]: what the sampled choice was drawn from
    actions: NDArray[np.int64]  # [T, N]
    logp: F32  # [T, N] log-probability of the action under the sampling policy
    deciders: NDArray[np.bool_]  # [T, N]: free with more than one slot open
    rewards: F32  # [T] team reward Σ_i R_i,K
    discount: F32  # [T] γ^ΔT_K
    terminal: NDArray[np.bool_]  # [T]

    def __len__(self) -> int:
        return int(self.actions.shape[0])


def masked_log_probs(logits: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    """log π(·) over the open actions (masked ones: probability 0)."""
    return torch.log_softmax(torch.where(masks, logits, torch.full_like(logits, MASKED_LOGIT)), dim=-1)


@dataclass(frozen=True)
class PpoHyper:
    epochs: int = 6
    minibatches: int = 4
    clip: float = 0.2
    gae_lambda: float = 0.95
    entropy_coef: float = 0.01
    value_coef: float = 0.5
    max_grad_norm: float = 1.0
    lr: float = 3e-4


class PpoLearner:
    def __init__(self, actor: MlpNet, critic: MlpNet, centralized: bool, hyper: PpoHyper) -> None:
        self.actor = actor
        self.critic = critic
        self.centralized = centralized
        self.hyper = hyper
        self.normalizer = ValueNormalizer()
        self.params = list(actor.parameters()) + list(critic.parameters())
        self.optimizer = torch.optim.Adam(self.params, lr=hyper.lr)

    def critic_input(self, obs: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """What the critic sees: the global state [.., S] (MAPPO) or each agent's obs [.., N, D] (IPPO)."""
        return state if self.centralized else obs

    def values(self, obs: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Normalised V for every agent: [.., N] (MAPPO: the state's value, repeated per agent)."""
        v: torch.Tensor = self.critic(self.critic_input(obs, state)).squeeze(-1)
        if self.centralized:
            v = v.unsqueeze(-1).expand(obs.shape[:-1])
        return v

    def _targets(self, rollouts: list[Rollout]) -> tuple[FloatArray, FloatArray]:
        advs, rets = [], []
        with torch.no_grad():
            for ro in rollouts:
                v = self.normalizer.denormalize(
                    self.values(torch.from_numpy(ro.obs), torch.from_numpy(ro.state)).to(torch.float64)
                ).numpy()
                nxt = np.concatenate([v[1:], np.zeros_like(v[:1])])
                a, r = gae(
                    ro.rewards.astype(np.float64),
                    v,
                    nxt,
                    ro.discount.astype(np.float64),
                    ro.terminal,
                    self.hyper.gae_lambda,
                )
                advs.append(a)
                rets.append(r)
        return np.concatenate(advs), np.concatenate(rets)

    def update(self, rollouts: list[Rollout], rng: np.random.Generator) -> float:
        """PPO epochs over the rollouts; returns the mean loss of the last epoch."""
        h = self.hyper
        adv_np, ret_np = self._targets(rollouts)
        obs = torch.from_numpy(np.concatenate([r.obs for r in rollouts]))
        state = torch.from_numpy(np.concatenate([r.state for r in rollouts]))
        masks = torch.from_numpy(np.concatenate([r.masks for r in rollouts]))
        actions = torch.from_numpy(np.concatenate([r.actions for r in rollouts]))
        old_logp = torch.from_numpy(np.concatenate([r.logp for r in rollouts]))
        deciders = torch.from_numpy(np.concatenate([r.deciders for r in rollouts]))
        returns = torch.from_numpy(ret_np)
        self.normalizer.update(returns[:, 0] if self.centralized else returns)
        target = self.normalizer.normalize(returns).to(torch.float32)
        adv = torch.from_numpy(adv_np).to(torch.float32)
        chosen = adv[deciders]
        if chosen.numel() > 1:
            adv = (adv - chosen.mean()) / (chosen.std() + 1e-8)
        steps = obs.shape[0]
        losses: list[float] = []
        for _ in range(h.epochs):
            losses = []
            order = torch.from_numpy(rng.permutation(steps))
            for idx in torch.tensor_split(order, min(h.minibatches, steps)):
                loss = self._loss(
                    obs[idx], state[idx], masks[idx], actions[idx], old_logp[idx], deciders[idx],
                    adv[idx], target[idx],
                )  # fmt: skip
                self.optimizer.zero_grad()
                loss.backward()  # type: ignore[no-untyped-call]
                nn.utils.clip_grad_norm_(self.params, h.max_grad_norm)
                self.optimizer.step()
                losses.append(float(loss.item()))
        return float(np.mean(losses)) if losses else 0.0

    def _loss(
        self,
        obs: torch.Tensor,
        state: torch.Tensor,
        masks: torch.Tensor,
        actions: torch.Tensor,
        old_logp: torch.Tensor,
        deciders: torch.Tensor,
        adv: torch.Tensor,
        target: torch.Tensor,
    ) -> torch.Tensor:
        h = self.hyper
        value_loss = ((self.values(obs, state) - target) ** 2).mean()
        if not bool(deciders.any()):
            return h.value_coef * value_loss
        logp_all = masked_log_probs(self.actor(obs), masks)
        logp = logp_all.gather(-1, actions.unsqueeze(-1)).squeeze(-1)[deciders]
        ratio = torch.exp(logp - old_logp[deciders])
        a = adv[deciders]
        surrogate = torch.min(ratio * a, torch.clamp(ratio, 1 - h.clip, 1 + h.clip) * a)
        probs = logp_all.exp()
        entropy = -(probs * torch.where(masks, logp_all, torch.zeros_like(logp_all))).sum(-1)[deciders]
        return -surrogate.mean() + h.value_coef * value_loss - h.entropy_coef * entropy.mean()
