"""Replay: whole episodes for the macro level (the GRU is unrolled over them),
single transitions for the micro level."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray

F32 = NDArray[np.float32]


@dataclass
class Episode:
    """One macro episode of T decisions: arrays with T + 1 rows where a next state is needed."""

    obs: F32  # [T+1, N, obs_dim]
    avail: NDArray[np.bool_]  # [T+1, N, A]
    state: F32  # [T+1, S]
    actions: NDArray[np.int64]  # [T, N]
    rewards: F32  # [T, N]  R_i,K
    discount: F32  # [T]      γ^ΔT_K
    terminal: NDArray[np.bool_]  # [T]

    def __len__(self) -> int:
        return int(self.actions.shape[0])


class EpisodeBatch:
    """Padded tensors of several episodes; `valid` [B, T] marks real steps."""

    def __init__(self, episodes: list[Episode]) -> None:
        b = len(episodes)
        t = max(len(e) for e in episodes)
        n, d = episodes[0].obs.shape[1:]
        a = episodes[0].avail.shape[2]
        s = episodes[0].state.shape[1]
        obs = np.zeros((b, t + 1, n, d), dtype=np.float32)
        avail = np.zeros((b, t + 1, n, a), dtype=np.bool_)
        avail[..., -1] = True  # padding: only "continue", so masked maxima stay finite
        state = np.zeros((b, t + 1, s), dtype=np.float32)
        actions = np.zeros((b, t, n), dtype=np.int64)
        rewards = np.zeros((b, t, n), dtype=np.float32)
        discount = np.zeros((b, t), dtype=np.float32)
        terminal = np.ones((b, t), dtype=np.bool_)
        valid = np.zeros((b, t), dtype=np.bool_)
        for i, e in enumerate(episodes):
            k = len(e)
            obs[i, : k + 1] = e.obs
            avail[i, : k + 1] = e.avail
            state[i, : k + 1] = e.state
            actions[i, :k] = e.actions
            rewards[i, :k] = e.rewards
            discount[i, :k] = e.discount
            terminal[i, :k] = e.terminal
            valid[i, :k] = True
        self.obs = torch.from_numpy(obs)
        self.avail = torch.from_numpy(avail)
        self.state = torch.from_numpy(state)
        self.actions = torch.from_numpy(actions)
        self.rewards = torch.from_numpy(rewards)
        self.discount = torch.from_numpy(discount)
        self.terminal = torch.from_numpy(terminal)
        self.valid = torch.from_numpy(valid)


class EpisodeReplay:
    def __init__(self, capacity_episodes: int) -> None:
        self._episodes: deque[Episode] = deque(maxlen=capacity_episodes)

    def add(self, episode: Episode) -> None:
        if len(episode) > 0:
            self._episodes.append(episode)

    def __len__(self) -> int:
        return len(self._episodes)

    def sample(self, batch: int, rng: np.random.Generator) -> EpisodeBatch:
        idx = rng.choice(len(self._episodes), size=min(batch, len(self._episodes)), replace=False)
        return EpisodeBatch([self._episodes[int(i)] for i in idx])


class TransitionReplay:
    """A ring buffer of micro transitions (s, u, R, γ^τ, s', mask', done)."""

    def __init__(self, capacity: int, obs_dim: int, n_actions: int) -> None:
        self.capacity = capacity
        self.obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.actions = np.zeros(capacity, dtype=np.int64)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.discount = np.zeros(capacity, dtype=np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.next_mask = np.ones((capacity, n_actions), dtype=np.bool_)
        self.done = np.zeros(capacity, dtype=np.bool_)
        self._size = 0
        self._head = 0

    def __len__(self) -> int:
        return self._size

    def add(
        self,
        obs: F32,
        action: int,
        reward: float,
        discount: float,
        next_obs: F32,
        next_mask: NDArray[np.bool_],
        done: bool,
    ) -> None:
        i = self._head
        self.obs[i], self.actions[i], self.rewards[i], self.discount[i] = obs, action, reward, discount
        self.next_obs[i], self.next_mask[i], self.done[i] = next_obs, next_mask, done
        self._head = (i + 1) % self.capacity
        self._size = min(self._size + 1, self.capacity)

    def sample(self, batch: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        idx = rng.integers(0, self._size, size=batch)
        return {
            "obs": torch.from_numpy(self.obs[idx]),
            "actions": torch.from_numpy(self.actions[idx]),
            "rewards": torch.from_numpy(self.rewards[idx]),
            "discount": torch.from_numpy(self.discount[idx]),
            "next_obs": torch.from_numpy(self.next_obs[idx]),
            "next_mask": torch.from_numpy(self.next_mask[idx]),
            "done": torch.from_numpy(self.done[idx]),
        }
