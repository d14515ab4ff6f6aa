"""The QMIX mixer: Q_tot from the agents' utilities, weights from a hypernetwork on S_K.

The mixing weights pass through abs(), so ∂Q_tot/∂Q_i ≥ 0 everywhere (the
monotonicity that makes each agent's greedy choice the joint greedy choice).
The mixer is used in training only; execution needs the agents alone.
"""

from __future__ import annotations

import torch
from torch import nn


class QMixer(nn.Module):
    def __init__(self, n_agents: int, state_dim: int, embed_dim: int = 32, hyper_dim: int = 64) -> None:
        super().__init__()
        self.n_agents = n_agents
        self.embed_dim = embed_dim
        self.hyper_w1 = nn.Sequential(
            nn.Linear(state_dim, hyper_dim), nn.ReLU(), nn.Linear(hyper_dim, n_agents * embed_dim)
        )
        self.hyper_b1 = nn.Linear(state_dim, embed_dim)
        self.hyper_w2 = nn.Sequential(
            nn.Linear(state_dim, hyper_dim), nn.ReLU(), nn.Linear(hyper_dim, embed_dim)
        )
        self.hyper_b2 = nn.Sequential(nn.Linear(state_dim, embed_dim), nn.ReLU(), nn.Linear(embed_dim, 1))

    def forward(self, agent_qs: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """agent_qs [B, N], states [B, S] -> Q_tot [B]."""
        b = agent_qs.shape[0]
        w1 = torch.abs(self.hyper_w1(states)).view(b, self.n_agents, self.embed_dim)
        b1 = self.hyper_b1(states).view(b, 1, self.embed_dim)
        hidden = torch.nn.functional.elu(torch.bmm(agent_qs.view(b, 1, self.n_agents), w1) + b1)
        w2 = torch.abs(self.hyper_w2(states)).view(b, self.embed_dim, 1)
        b2 = self.hyper_b2(states).view(b, 1, 1)
        q_tot: torch.Tensor = (torch.bmm(hidden, w2) + b2).view(b)
        return q_tot
