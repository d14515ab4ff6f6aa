"""The micro learner: SMDP Q-learning (double DQN) over the local state, parameters
shared by every UAV: Q(s,u) ← Σ_{k<τ} γ^k r + γ^τ max_u' Q(s',u') within the mask."""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

from policies.agents.mlp_agent import MlpNet
from policies.learners.buffer import TransitionReplay
from policies.learners.targets import masked_argmax, smdp_micro_target


class MicroQNet(MlpNet):
    """Q(s, ·) over the micro level's local state."""

    def __init__(self, obs_dim: int, n_actions: int, hidden_dim: int = 64) -> None:
        super().__init__(obs_dim, n_actions, hidden_dim)


class MicroLearner:
    def __init__(self, net: MicroQNet, lr: float = 5e-4, target_update_every: int = 200) -> None:
        self.net = net
        self.target = copy.deepcopy(net)
        self.optimizer = torch.optim.Adam(net.parameters(), lr=lr)
        self.target_update_every = target_update_every
        self.updates = 0

    def sync_targets(self) -> None:
        self.target.load_state_dict(self.net.state_dict())

    def train(self, replay: TransitionReplay, batch: int, rng: np.random.Generator) -> float:
        b = replay.sample(batch, rng)
        q = self.net(b["obs"]).gather(-1, b["actions"].unsqueeze(-1)).squeeze(-1)
        with torch.no_grad():
            best = masked_argmax(self.net(b["next_obs"]), b["next_mask"])
            next_q = self.target(b["next_obs"]).gather(-1, best.unsqueeze(-1)).squeeze(-1)
            y = smdp_micro_target(b["rewards"], b["discount"], b["done"], next_q)
        loss = nn.functional.smooth_l1_loss(q, y)
        self.optimizer.zero_grad()
        loss.backward()  # type: ignore[no-untyped-call]
        nn.utils.clip_grad_norm_(self.net.parameters(), 10.0)
        self.optimizer.step()
        self.updates += 1
        if self.updates % self.target_update_every == 0:
            self.sync_targets()
        return float(loss.item())
