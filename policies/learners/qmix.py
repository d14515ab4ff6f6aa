"""The macro learner: QMIX with double-Q SMDP targets (or independent SMDP Q-learning).

With a mixer (AH-SMDP): y_K = Σ_i R_i,K + γ^ΔT_K · Q̂_tot(S_K+1, argmax_a Q(S_K+1)),
the argmax taken by the online agents over available slots, the value by the
target agents and target mixer. Without one (the A-SMDP ablation) each agent
learns y_i = R_i + γ^ΔT · Q̂_i(s'_i, argmax) on its own.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from policies.agents.rnn_agent import RnnAgent
from policies.learners.buffer import EpisodeBatch
from policies.learners.targets import masked_argmax, smdp_macro_target
from policies.mixers.qmix import QMixer


def unroll(agent: RnnAgent, obs: torch.Tensor) -> torch.Tensor:
    """Q for every step of padded episodes: obs [B, T, N, D] -> q [B, T, N, A]."""
    b, t, n, d = obs.shape
    h = agent.init_hidden(b * n)
    out = []
    for k in range(t):
        q, h = agent(obs[:, k].reshape(b * n, d), h)
        out.append(q.view(b, n, -1))
    return torch.stack(out, dim=1)


class MacroLearner:
    def __init__(
        self,
        agent: RnnAgent,
        mixer: QMixer | None,
        lr: float = 5e-4,
        grad_clip: float = 10.0,
        target_update_every: int = 100,
    ) -> None:
        self.agent = agent
        self.mixer = mixer
        self.target_agent = copy.deepcopy(agent)
        self.target_mixer = copy.deepcopy(mixer) if mixer is not None else None
        params = list(agent.parameters()) + (list(mixer.parameters()) if mixer is not None else [])
        self.params = params
        self.optimizer = torch.optim.Adam(params, lr=lr)
        self.grad_clip = grad_clip
        self.target_update_every = target_update_every
        self.updates = 0

    def sync_targets(self) -> None:
        self.target_agent.load_state_dict(self.agent.state_dict())
        if self.mixer is not None and self.target_mixer is not None:
            self.target_mixer.load_state_dict(self.mixer.state_dict())

    def train(self, batch: EpisodeBatch) -> float:
        q_all = unroll(self.agent, batch.obs)  # [B, T+1, N, A]
        with torch.no_grad():
            tq_all = unroll(self.target_agent, batch.obs)
            best_next = masked_argmax(q_all[:, 1:].detach(), batch.avail[:, 1:])
            tq_next = tq_all[:, 1:].gather(-1, best_next.unsqueeze(-1)).squeeze(-1)  # [B, T, N]
        chosen = q_all[:, :-1].gather(-1, batch.actions.unsqueeze(-1)).squeeze(-1)  # [B, T, N]
        valid = batch.valid.to(chosen.dtype)
        b, t, n = chosen.shape
        if self.mixer is not None and self.target_mixer is not None:
            q_tot = self.mixer(chosen.reshape(b * t, n), batch.state[:, :-1].reshape(b * t, -1)).view(b, t)
            with torch.no_grad():
                next_tot = self.target_mixer(tq_next.reshape(b * t, n), batch.state[:, 1:].reshape(b * t, -1))
                y = smdp_macro_target(
                    batch.rewards.sum(dim=-1), batch.discount, batch.terminal, next_tot.view(b, t)
                )
            td = (q_tot - y) * valid
            loss = (td**2).sum() / valid.sum().clamp(min=1.0)
        else:
            with torch.no_grad():
                y = smdp_macro_target(
                    batch.rewards, batch.discount.unsqueeze(-1), batch.terminal.unsqueeze(-1), tq_next
                )
            # Busy agents (only "continue" available) are trained too: their value is part of the state's.
            td = (chosen - y) * valid.unsqueeze(-1)
            loss = (td**2).sum() / (valid.sum() * n).clamp(min=1.0)
        self.optimizer.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(self.params, self.grad_clip)
        self.optimizer.step()
        self.updates += 1
        if self.updates % self.target_update_every == 0:
            self.sync_targets()
        return float(loss.item())
