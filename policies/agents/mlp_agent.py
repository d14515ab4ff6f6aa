"""A two-hidden-layer MLP (Linear-ReLU-Linear-ReLU-Linear): the PPO actor and critics, the micro Q
network. Its parameter names (`net.0`, `net.2`, `net.4`) are what `NumpyMlp` executes."""

from __future__ import annotations

import torch
from torch import nn


class MlpNet(nn.Module):
    def __init__(self, in_dim: int, out_dim: int, hidden_dim: int = 64) -> None:
        super().__init__()
        self.in_dim = in_dim
        self.net = nn.Sequential(
            nn.Linear(in_dim, hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, out_dim),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.net(x)
        return out
