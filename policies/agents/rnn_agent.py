"""The macro agent network: one GRU network shared by every UAV (paper §3.3.1).

Input: the agent's observation (its own state, K candidate tasks, M stations,
an agent-id channel); output: a utility Q_i for each slot. Sharing the
parameters is what lets one checkpoint run any fleet size.
"""

from __future__ import annotations

import torch
from torch import nn


class RnnAgent(nn.Module):
    def __init__(self, obs_dim: int, n_actions: int, hidden_dim: int = 64) -> None:
        super().__init__()
        self.hidden_dim = hidden_dim
        self.fc1 = nn.Linear(obs_dim, hidden_dim)
        self.rnn = nn.GRUCell(hidden_dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, n_actions)

    def init_hidden(self, batch: int) -> torch.Tensor:
        return torch.zeros(batch, self.hidden_dim)

    def forward(self, obs: torch.Tensor, hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """obs [B, obs_dim], hidden [B, H] -> (q [B, n_actions], next hidden [B, H])."""
        x = torch.relu(self.fc1(obs))
        h = self.rnn(x, hidden)
        return self.fc2(h), h
