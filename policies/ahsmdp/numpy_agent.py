"""Execution of a trained agent network in numpy: the same arithmetic as `RnnAgent`
(PyTorch's GRUCell equations), without torch's per-call overhead at decision time."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

F32 = NDArray[np.float32]


def _sigmoid(x: F32) -> F32:
    out: F32 = (1.0 / (1.0 + np.exp(-x))).astype(np.float32)
    return out


class NumpyRnnAgent:
    def __init__(self, weights: dict[str, F32]) -> None:
        self.w1 = weights["fc1.weight"].T.copy()
        self.b1 = weights["fc1.bias"]
        self.w_ih = weights["rnn.weight_ih"].T.copy()
        self.w_hh = weights["rnn.weight_hh"].T.copy()
        self.b_ih = weights["rnn.bias_ih"]
        self.b_hh = weights["rnn.bias_hh"]
        self.w2 = weights["fc2.weight"].T.copy()
        self.b2 = weights["fc2.bias"]
        self.hidden_dim = int(self.w_hh.shape[0])

    def forward(self, obs: F32, hidden: F32) -> tuple[F32, F32]:
        x = np.maximum(obs @ self.w1 + self.b1, 0.0)
        gi = x @ self.w_ih + self.b_ih
        gh = hidden @ self.w_hh + self.b_hh
        h = self.hidden_dim
        r = _sigmoid(gi[:, :h] + gh[:, :h])
        z = _sigmoid(gi[:, h : 2 * h] + gh[:, h : 2 * h])
        n = np.tanh(gi[:, 2 * h :] + r * gh[:, 2 * h :])
        new_h = ((1.0 - z) * n + z * hidden).astype(np.float32)
        q = (new_h @ self.w2 + self.b2).astype(np.float32)
        return q, new_h


class NumpyMlp:
    """The micro Q network (Linear-ReLU-Linear-ReLU-Linear) in numpy."""

    def __init__(self, weights: dict[str, F32]) -> None:
        self.layers = [(weights[f"net.{i}.weight"].T.copy(), weights[f"net.{i}.bias"]) for i in (0, 2, 4)]

    def forward(self, obs: F32) -> F32:
        x = obs
        for k, (w, b) in enumerate(self.layers):
            x = x @ w + b
            if k < len(self.layers) - 1:
                x = np.maximum(x, 0.0)
        return x.astype(np.float32)
