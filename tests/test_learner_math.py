"""The learner's arithmetic: QMIX monotonicity, the SMDP targets, masked argmax, one
learner on a hand-made batch, and numpy execution against the torch networks."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from policies.agents.rnn_agent import RnnAgent
from policies.ahsmdp.numpy_agent import NumpyMlp, NumpyRnnAgent
from policies.learners import qmix as qmix_learner
from policies.learners.buffer import Episode, EpisodeBatch
from policies.learners.micro import MicroQNet
from policies.learners.qmix import MacroLearner, unroll
from policies.learners.targets import masked_argmax, smdp_macro_target, smdp_micro_target
from policies.micro import MICRO_OBS_DIM, N_MICRO_ACTIONS
from policies.mixers.qmix import QMixer

# ---------------------------------------------------------------- mixer monotonicity


@pytest.mark.parametrize("n_agents", [1, 2, 3, 5, 10])
def test_mixer_is_monotone_in_every_agent_utility(n_agents: int) -> None:
    state_dim = 7
    for draw in range(12):
        torch.manual_seed(1000 * n_agents + draw)
        mixer = QMixer(n_agents, state_dim, embed_dim=8, hyper_dim=16)
        if draw % 2:  # wider weights than the default init, to reach negative hypernet outputs
            with torch.no_grad():
                for p in mixer.parameters():
                    p.normal_(0.0, 2.0)
        qs = (torch.randn(64, n_agents) * (1 + 10 * draw)).requires_grad_(True)
        states = torch.randn(64, state_dim) * 3
        q_tot = mixer(qs, states)
        assert q_tot.shape == (64,)
        # Samples do not interact in the mixer, so the gradient of the sum is the per-sample one.
        (grad,) = torch.autograd.grad(q_tot.sum(), qs)
        assert torch.all(grad >= 0.0), f"∂Q_tot/∂Q_i < 0 for n={n_agents}, draw {draw}: {grad.min()}"
        # Finite check too: raising one agent's utility never lowers Q_tot.
        with torch.no_grad():
            bumped = qs.detach().clone()
            i = draw % n_agents
            bumped[:, i] += 1.0
            before = mixer(qs.detach(), states)
            assert torch.all(mixer(bumped, states) >= before - 1e-5 * (1.0 + before.abs()))


def test_mixer_sample_independence() -> None:
    # The gradient-of-sum trick above needs samples that do not mix: check the full Jacobian once.
    torch.manual_seed(3)
    mixer = QMixer(3, 5, embed_dim=4, hyper_dim=8)
    qs = torch.randn(4, 3)
    states = torch.randn(4, 5)
    jac = torch.autograd.functional.jacobian(lambda q: mixer(q, states), qs)  # type: ignore[no-untyped-call]
    for b in range(4):
        for c in range(4):
            if b != c:
                assert torch.all(jac[b, c] == 0.0)
            else:
                assert torch.all(jac[b, c] >= 0.0)


# ---------------------------------------------------------------- SMDP targets


def test_macro_target_on_a_hand_made_batch() -> None:
    gamma_per_s = 0.99
    durations = [10.0, 25.5, 0.0, 3.0]
    discount = torch.tensor([gamma_per_s**d for d in durations])
    # γ^ΔT by hand: 0.99^10, 0.99^25.5, 1, 0.99^3.
    assert discount.tolist() == pytest.approx([0.9043820750088044, 0.7739225030, 1.0, 0.970299], rel=1e-6)
    rewards = torch.tensor([[1.0, 2.0], [0.5, -0.5], [-1.0, -2.0], [0.25, 0.25]])
    terminal = torch.tensor([False, True, False, False])
    next_q_tot = torch.tensor([4.0, 100.0, 2.0, -8.0])
    y = smdp_macro_target(rewards.sum(dim=-1), discount, terminal, next_q_tot)
    expected = [
        3.0 + 0.9043820750088044 * 4.0,
        0.0,  # terminal: Σ_i R_i only, the 100 is never bootstrapped
        -3.0 + 1.0 * 2.0,
        0.5 + 0.970299 * -8.0,
    ]
    assert y.tolist() == pytest.approx(expected, rel=1e-6)


def test_micro_target_on_a_hand_made_batch() -> None:
    # reward already holds Σ_{k<τ} γ^k r; discount is γ^τ.
    reward = torch.tensor([-0.1, 0.3, -0.2])
    discount = torch.tensor([0.5**2, 0.999**60, 0.9])
    done = torch.tensor([False, False, True])
    next_q_max = torch.tensor([2.0, -1.0, 50.0])
    y = smdp_micro_target(reward, discount, done, next_q_max)
    assert y.tolist() == pytest.approx([-0.1 + 0.25 * 2.0, 0.3 - 0.9417362622, -0.2], rel=1e-6)


@given(
    data=st.data(),
    rows=st.integers(1, 6),
    cols=st.integers(1, 12),
)
@settings(max_examples=300, deadline=None)
def test_masked_argmax_never_picks_an_unavailable_action(data: st.DataObject, rows: int, cols: int) -> None:
    q = np.array(
        data.draw(
            st.lists(
                st.lists(st.floats(-1e6, 1e6, width=32), min_size=cols, max_size=cols),
                min_size=rows,
                max_size=rows,
            )
        ),
        dtype=np.float32,
    )
    avail = np.array(
        data.draw(
            st.lists(st.lists(st.booleans(), min_size=cols, max_size=cols), min_size=rows, max_size=rows)
        )
    )
    fill = data.draw(st.lists(st.integers(0, cols - 1), min_size=rows, max_size=rows))
    avail[np.arange(rows), fill] = True  # never an empty mask (the callers' guarantee)
    best = masked_argmax(torch.from_numpy(q), torch.from_numpy(avail)).numpy()
    assert best.shape == (rows,)
    for r in range(rows):
        assert avail[r, best[r]]
        assert q[r, best[r]] == q[r][avail[r]].max()


def test_masked_argmax_batched_shape() -> None:
    q = torch.tensor([[[5.0, 1.0, 3.0], [0.0, 9.0, -1.0]]])
    avail = torch.tensor([[[False, True, True], [True, False, True]]])
    assert masked_argmax(q, avail).tolist() == [[2, 0]]


def test_masked_argmax_with_utilities_below_the_sentinel() -> None:
    # "never an unavailable one", whatever the utilities: an available action whose value is
    # below the fill value (−1e9) must still beat every unavailable one.
    q = torch.tensor([[0.0, -2e9, -3e9], [-1e9, -1e9, 5.0]])
    avail = torch.tensor([[False, True, True], [False, True, False]])
    assert masked_argmax(q, avail).tolist() == [1, 1]


# ---------------------------------------------------------------- the macro learner

N, OBS, ACTS, STATE = 2, 4, 3, 5


def _episode(rng: np.random.Generator, t: int, reward: float, discount: float) -> Episode:
    avail = np.ones((t + 1, N, ACTS), dtype=np.bool_)
    avail[:, :, 0] = rng.random((t + 1, N)) < 0.7
    avail[:, :, 1] = True
    terminal = np.zeros(t, dtype=np.bool_)
    terminal[-1] = True
    return Episode(
        obs=rng.standard_normal((t + 1, N, OBS)).astype(np.float32),
        avail=avail,
        state=rng.standard_normal((t + 1, STATE)).astype(np.float32),
        actions=rng.integers(1, ACTS, size=(t, N)),
        rewards=np.full((t, N), reward, dtype=np.float32),
        discount=np.full(t, discount, dtype=np.float32),
        terminal=terminal,
    )


def _learner(seed: int, mixer: bool = True, lr: float = 5e-4, target_update_every: int = 100) -> MacroLearner:
    torch.manual_seed(seed)
    agent = RnnAgent(OBS, ACTS, hidden_dim=16)
    mix = QMixer(N, STATE, embed_dim=8, hyper_dim=16) if mixer else None
    return MacroLearner(agent, mix, lr=lr, target_update_every=target_update_every)


@pytest.mark.parametrize("mixer", [True, False], ids=["qmix", "independent"])
def test_macro_learner_learns_a_constant_reward(mixer: bool) -> None:
    torch.set_num_threads(1)
    rng = np.random.default_rng(7)
    # Episodes of different lengths (padding and the valid mask are exercised).
    batch = EpisodeBatch([_episode(rng, t, reward=0.5, discount=0.8) for t in (1, 2, 3, 4)])
    learner = _learner(0, mixer, lr=1e-2, target_update_every=25)
    losses = [learner.train(batch) for _ in range(200)]
    first, last = np.mean(losses[:10]), np.mean(losses[-10:])
    assert last < 0.05 * first, (first, last)
    assert learner.updates == 200
    # The learned values: the terminal step is worth R, i.e. Σ_i R_i = 1 for the team.
    with torch.no_grad():
        q_all = unroll(learner.agent, batch.obs)
    chosen = q_all[:, :-1].gather(-1, batch.actions.unsqueeze(-1)).squeeze(-1)
    if mixer:
        assert learner.mixer is not None
        last_step = [(b, int(batch.valid[b].sum()) - 1) for b in range(4)]
        with torch.no_grad():
            values = [
                float(learner.mixer(chosen[b, k].view(1, N), batch.state[b, k].view(1, -1)))
                for b, k in last_step
            ]
        assert values == pytest.approx([1.0] * 4, abs=0.15)
    else:
        b, k = 0, 0  # a one-step episode: each agent's terminal value is its own R = 0.5
        assert chosen[b, k].tolist() == pytest.approx([0.5, 0.5], abs=0.15)


@pytest.mark.parametrize("mixer", [True, False], ids=["qmix", "independent"])
def test_macro_learner_target_uses_the_discount_field(mixer: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(11)
    episodes = [_episode(rng, 3, reward=0.2, discount=0.9)]
    other = copy.deepcopy(episodes)
    other[0].discount[:] = 0.3
    batch_a, batch_b = EpisodeBatch(episodes), EpisodeBatch(other)
    assert torch.equal(batch_a.obs, batch_b.obs)
    assert not torch.equal(batch_a.discount, batch_b.discount)

    seen: list[torch.Tensor] = []

    def spy(
        rewards_sum: torch.Tensor, discount: torch.Tensor, terminal: torch.Tensor, next_q: torch.Tensor
    ) -> torch.Tensor:
        seen.append(discount.detach().clone())
        return smdp_macro_target(rewards_sum, discount, terminal, next_q)

    monkeypatch.setattr(qmix_learner, "smdp_macro_target", spy)
    loss_a = _learner(5, mixer).train(batch_a)
    loss_b = _learner(5, mixer).train(batch_b)
    assert loss_a != pytest.approx(loss_b, rel=1e-4)
    assert len(seen) == 2
    assert torch.allclose(seen[0].reshape(-1)[:3], torch.full((3,), 0.9))
    assert torch.allclose(seen[1].reshape(-1)[:3], torch.full((3,), 0.3))


def test_macro_learner_loss_matches_a_hand_computed_target() -> None:
    # One non-terminal step and one terminal step; recompute y with the learner's own networks.
    rng = np.random.default_rng(2)
    ep = _episode(rng, 2, reward=0.7, discount=0.6)
    batch = EpisodeBatch([ep])
    learner = _learner(9, True)
    assert learner.mixer is not None
    assert learner.target_mixer is not None
    with torch.no_grad():
        q = unroll(learner.agent, batch.obs)
        tq = unroll(learner.target_agent, batch.obs)
        best = torch.where(batch.avail[:, 1:], q[:, 1:], torch.tensor(-1e30)).argmax(-1)
        tq_next = tq[:, 1:].gather(-1, best.unsqueeze(-1)).squeeze(-1)
        next_tot = learner.target_mixer(tq_next[0], batch.state[0, 1:])
        chosen = q[:, :-1].gather(-1, batch.actions.unsqueeze(-1)).squeeze(-1)
        q_tot = learner.mixer(chosen[0], batch.state[0, :-1])
        y = torch.tensor([1.4 + 0.6 * float(next_tot[0]), 1.4])  # Σ_i R_i = 2 × 0.7
        expected = float(((q_tot - y) ** 2).mean())
    assert learner.train(batch) == pytest.approx(expected, rel=1e-5)


# ---------------------------------------------------------------- numpy execution == torch


def _weights(prefix: str, module: torch.nn.Module) -> dict[str, np.ndarray]:
    """As the checkpoint stores them (prefixed) and `load_policy` reads them (prefix stripped)."""
    stored = {f"{prefix}.{k}": v.detach().numpy().copy() for k, v in module.state_dict().items()}
    n = len(prefix) + 1
    return {k[n:]: v.astype(np.float32) for k, v in stored.items() if k.startswith(prefix + ".")}


@pytest.mark.parametrize(("obs_dim", "n_actions", "hidden"), [(4, 3, 8), (133, 12, 64), (57, 6, 32)])
def test_numpy_rnn_agent_matches_torch(obs_dim: int, n_actions: int, hidden: int) -> None:
    torch.manual_seed(obs_dim)
    agent = RnnAgent(obs_dim, n_actions, hidden)
    np_agent = NumpyRnnAgent(_weights("agent", agent))
    assert np_agent.hidden_dim == hidden
    rng = np.random.default_rng(obs_dim)
    batch = 7
    h_t = agent.init_hidden(batch)
    h_np = np.zeros((batch, hidden), dtype=np.float32)
    for _ in range(6):  # several recurrent steps: the hidden state must track too
        obs = rng.standard_normal((batch, obs_dim)).astype(np.float32)
        with torch.no_grad():
            q_t, h_t = agent(torch.from_numpy(obs), h_t)
        q_np, h_np = np_agent.forward(obs, h_np)
        assert q_np.dtype == np.float32
        assert h_np.dtype == np.float32
        np.testing.assert_allclose(q_np, q_t.numpy(), rtol=0, atol=1e-5)
        np.testing.assert_allclose(h_np, h_t.numpy(), rtol=0, atol=1e-5)


@pytest.mark.parametrize("hidden", [8, 64])
def test_numpy_mlp_matches_micro_qnet(hidden: int) -> None:
    torch.manual_seed(hidden)
    net = MicroQNet(MICRO_OBS_DIM, N_MICRO_ACTIONS, hidden)
    np_net = NumpyMlp(_weights("micro", net))
    x = np.random.default_rng(hidden).standard_normal((50, MICRO_OBS_DIM)).astype(np.float32) * 2
    with torch.no_grad():
        expected = net(torch.from_numpy(x)).numpy()
    got = np_net.forward(x)
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-5)


def test_gamma_field_is_the_per_step_discount() -> None:
    # The buffer keeps γ^ΔT per step as given (no re-exponentiation on the way to the learner).
    rng = np.random.default_rng(0)
    ep = _episode(rng, 3, 0.0, 0.5)
    ep.discount[:] = [math.exp(-1.0), 0.25, 1.0]
    batch = EpisodeBatch([ep, _episode(rng, 1, 0.0, 0.5)])
    assert batch.discount[0].tolist() == pytest.approx([math.exp(-1.0), 0.25, 1.0])
    assert batch.valid.tolist() == [[True, True, True], [True, False, False]]
    assert batch.terminal[1].tolist() == [True, True, True]  # padding never bootstraps
