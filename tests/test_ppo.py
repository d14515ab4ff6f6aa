"""The PPO baselines (MAPPO, IPPO): GAE on hand-made sequences, the value normaliser, masked
sampling with the conflict rule, masks in the loss, what each critic sees, a bandit the update
must learn, and training / resuming / loading through the shared episode loop."""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from mock_vehicle.scenarios import generate
from policies import registry
from policies.agents.mlp_agent import MlpNet
from policies.ahsmdp.checkpoint import load_manifest
from policies.envs.smdp import Alignment, EnvConfig, SmdpEnv
from policies.errors import PolicyLoadError
from policies.learners.ppo import (
    PpoHyper,
    PpoLearner,
    Rollout,
    ValueNormalizer,
    gae,
    masked_log_probs,
)
from policies.observation import FeatureConfig, Observation
from policies.ppo.config import PpoConfig
from policies.ppo.policy import PpoPolicy
from policies.ppo.sampling import sample_slots
from policies.ppo.train import PpoTrainer
from policies.sim.event_sim import EventSimulator

FEATURES = FeatureConfig(k_tasks=4, m_stations=2, id_width=4)
TINY_ENV = EnvConfig(scenario="baseline", n=3, alignment=Alignment.FIXED, micro=False, features=FEATURES)


def _tiny(algo: str, episodes: int = 3) -> PpoConfig:
    return PpoConfig(
        algo=algo,
        env=TINY_ENV,
        episodes=episodes,
        rollout_episodes=2,
        ppo_epochs=2,
        minibatches=2,
        hidden_dim=8,
        validate_every=0,
    )


# ---------------------------------------------------------------- GAE


def test_gae_on_a_hand_made_sequence() -> None:
    rewards = np.array([1.0, 0.0, 2.0])
    values = np.array([0.5, 0.2, 0.1])
    next_values = np.array([0.2, 0.1, 7.0])  # 7: past the terminal step, never used
    discounts = np.full(3, 0.9)
    terminal = np.array([False, False, True])
    adv, ret = gae(rewards, values, next_values, discounts, terminal, lam=0.5)
    # δ = (0.68, −0.11, 1.9); A2 = 1.9, A1 = −0.11 + 0.45·1.9, A0 = 0.68 + 0.45·A1
    np.testing.assert_allclose(adv, [1.01525, 0.745, 1.9], atol=1e-12)
    np.testing.assert_allclose(ret, adv + values)
    # λ = 1: the returns are the discounted sums of the rewards (Monte Carlo).
    _, mc = gae(rewards, values, next_values, discounts, terminal, lam=1.0)
    np.testing.assert_allclose(mc, [1 + 0.81 * 2, 0.9 * 2, 2.0], atol=1e-12)
    # λ = 0: one-step TD errors.
    td, _ = gae(rewards, values, next_values, discounts, terminal, lam=0.0)
    np.testing.assert_allclose(td, [0.68, -0.11, 1.9], atol=1e-12)


def test_gae_uses_each_steps_discount_and_stops_at_a_terminal() -> None:
    rewards = np.array([0.0, 1.0, 1.0])
    values = np.zeros(3)
    next_values = np.zeros(3)
    terminal = np.array([False, True, False])
    # A variable discount per step (γ^ΔT): the return of step 0 is γ_0 · r_1, and the terminal
    # at step 1 keeps step 2's reward out of steps 0 and 1.
    _, ret = gae(rewards, values, next_values, np.array([0.5, 0.9, 0.9]), terminal, lam=1.0)
    np.testing.assert_allclose(ret, [0.5, 1.0, 1.0])


def test_gae_per_agent_columns_share_the_team_reward() -> None:
    rewards = np.array([1.0, 1.0])
    values = np.array([[0.0, 1.0], [0.0, 1.0]])
    adv, _ = gae(
        rewards, values, np.array([[0.0, 1.0], [0.0, 0.0]]), np.ones(2), np.array([False, True]), 1.0
    )
    # Column 0 values nothing: A = 2, 1. Column 1 values 1 everywhere: A = 1, 0.
    np.testing.assert_allclose(adv, [[2.0, 1.0], [1.0, 0.0]])


def test_value_normalizer_tracks_mean_and_variance() -> None:
    norm = ValueNormalizer()
    rng = np.random.default_rng(0)
    a, b = rng.normal(5.0, 2.0, 100), rng.normal(-1.0, 0.5, 37)
    norm.update(torch.from_numpy(a))
    norm.update(torch.from_numpy(b))
    both = np.concatenate([a, b])
    assert float(norm.mean) == pytest.approx(both.mean())
    assert float(norm.var) == pytest.approx(both.var())
    x = torch.tensor([3.0, -2.0])
    torch.testing.assert_close(norm.denormalize(norm.normalize(x)), x)
    assert set(norm.state_dict()) == {"mean", "var", "count"}


# ---------------------------------------------------------------- masks


@functools.cache
def _observations() -> tuple[Observation, ...]:
    env = SmdpEnv(EnvConfig(scenario="multi_constraint", n=6, alignment=Alignment.FIXED, micro=False))
    rng = np.random.default_rng(3)
    seen: list[Observation] = []
    obs = env.reset(5)
    while not env.done and len(seen) < 60:
        seen.append(obs)
        logits = rng.standard_normal(obs.avail.shape).astype(np.float32)
        obs = env.step(sample_slots(logits, obs, env.config.features, rng).slots).obs
    return tuple(seen)


@pytest.mark.parametrize("scale", [1.0, 1e3])
def test_sampling_never_picks_a_masked_action(scale: float) -> None:
    cfg = FeatureConfig()
    rng = np.random.default_rng(11)
    masked_seen = 0
    for obs in _observations():
        # Masked actions get the largest logits: a sampler that ignored the mask would pick them.
        logits = np.where(obs.avail, 0.0, scale).astype(np.float32) + rng.standard_normal(obs.avail.shape)
        out = sample_slots(logits.astype(np.float32), obs, cfg, rng)
        taken = []
        for i, slot in enumerate(out.slots.tolist()):
            assert out.masks[i, slot], (i, slot)
            if not obs.free[i]:
                assert slot == cfg.continue_action
                continue
            masked_seen += int((~obs.avail[i, : cfg.hold_action]).sum())
            # The mask drawn from is availability, less continue and the tasks taken before.
            assert not (out.masks[i] & ~obs.avail[i]).any() or out.masks[i].sum() == 1
            assert obs.avail[i, slot] or slot == cfg.hold_action
            if slot < cfg.k_tasks:
                taken.append(obs.task_slots[i][slot])
            assert out.deciders[i] == (out.masks[i].sum() > 1)
            p = np.exp(np.where(out.masks[i], logits[i], -np.inf) - logits[i][out.masks[i]].max())
            assert out.logp[i] == pytest.approx(np.log(p[slot] / p.sum()), abs=1e-5)
        assert len(taken) == len(set(taken)), "one task sampled by two vehicles"
    assert masked_seen > 0


def test_the_loss_gives_masked_actions_no_probability_and_no_gradient() -> None:
    logits = torch.randn(5, 6, requires_grad=True)
    masks = torch.tensor([[True, False, True, False, False, True]] * 5)
    logp = masked_log_probs(logits, masks)
    assert torch.all(logp.exp()[~masks] == 0)
    torch.testing.assert_close(logp.exp().sum(-1), torch.ones(5))
    logp.gather(-1, torch.zeros(5, 1, dtype=torch.long)).sum().backward()  # type: ignore[no-untyped-call]
    assert logits.grad is not None
    assert torch.all(logits.grad[~masks] == 0)


# ---------------------------------------------------------------- critics


@pytest.mark.parametrize("algo", ["mappo", "ippo"])
def test_mappo_critic_sees_the_global_state_and_ippo_the_local_observation(algo: str, tmp_path: Path) -> None:
    trainer = PpoTrainer(_tiny(algo), tmp_path / algo)
    info = trainer.env.info()
    learner = trainer.learner
    expected_in = info["state_dim"] if algo == "mappo" else info["obs_dim"]
    assert trainer.critic.in_dim == expected_in
    rng = np.random.default_rng(0)
    obs = torch.from_numpy(rng.standard_normal((7, 3, info["obs_dim"])).astype(np.float32))
    state = torch.from_numpy(rng.standard_normal((7, info["state_dim"])).astype(np.float32))
    with torch.no_grad():
        v = learner.values(obs, state)
        v_other_obs = learner.values(obs + 1.0, state)
        v_other_state = learner.values(obs, state + 1.0)
    assert v.shape == (7, 3)
    if algo == "mappo":
        torch.testing.assert_close(v_other_obs, v)  # the local observations do not enter
        assert not torch.allclose(v_other_state, v)
        torch.testing.assert_close(v[:, 0:1].expand(7, 3), v)  # one value per state
    else:
        torch.testing.assert_close(v_other_state, v)  # the global state does not enter
        assert not torch.allclose(v_other_obs, v)


def test_the_update_learns_a_masked_bandit() -> None:
    # One decision per episode, action 2 pays 1, action 0 pays 0, action 1 is masked (and would
    # pay 5): the policy must move to action 2 and never give action 1 probability.
    torch.manual_seed(0)
    actor, critic = MlpNet(3, 3, 16), MlpNet(3, 1, 16)
    learner = PpoLearner(actor, critic, centralized=True, hyper=PpoHyper(epochs=4, minibatches=1, lr=1e-2))
    rng = np.random.default_rng(0)
    obs = np.ones((1, 1, 3), dtype=np.float32)
    mask = np.array([[[True, False, True]]])

    def prob() -> np.ndarray[Any, Any]:
        with torch.no_grad():
            p = masked_log_probs(actor(torch.from_numpy(obs)), torch.from_numpy(mask)).exp()
        out: np.ndarray[Any, Any] = p.numpy()[0, 0]
        return out

    start = prob()
    for _ in range(30):
        rollouts = []
        for _ in range(8):
            p = prob()
            a = int(rng.choice(3, p=p / p.sum()))
            rollouts.append(
                Rollout(
                    obs=obs, state=obs[:, 0], masks=mask, actions=np.array([[a]]),
                    logp=np.log(p[[a]])[None].astype(np.float32), deciders=np.array([[True]]),
                    rewards=np.array([1.0 if a == 2 else 0.0], dtype=np.float32),
                    discount=np.ones(1, dtype=np.float32), terminal=np.array([True]),
                )
            )  # fmt: skip
        learner.update(rollouts, rng)
    end = prob()
    assert end[1] == 0.0
    assert end[2] > max(0.9, start[2])


# ---------------------------------------------------------------- training, checkpoints


@pytest.mark.parametrize("algo", ["mappo", "ippo"])
def test_training_writes_a_checkpoint_that_loads_and_plays(algo: str, tmp_path: Path) -> None:
    out = tmp_path / algo
    trainer = PpoTrainer(_tiny(algo, episodes=4), out)
    logs = trainer.train()
    assert [e.episode for e in logs] == [0, 1, 2, 3]
    assert logs[1].macro_loss != 0.0  # an update after every second episode
    manifest = load_manifest(out)
    assert manifest.algorithm == algo
    assert manifest.config == _tiny(algo, episodes=4)
    policy = registry.load(out)
    assert isinstance(policy, PpoPolicy)
    assert policy.name == f"{algo}:{out.name}"
    assert policy.micro is None
    # Greedy decoding of the loaded numpy actor is the trained torch actor's.
    env = SmdpEnv(TINY_ENV)
    obs = env.reset(100)
    with torch.no_grad():
        np.testing.assert_allclose(
            policy.actor.forward(obs.obs), trainer.actor(torch.from_numpy(obs.obs)).numpy(), atol=1e-5
        )
    for n in (3, 5):  # any fleet size: the critic, which depends on N, is not needed to act
        m = EventSimulator(generate("baseline", n, 101), registry.load(out), 101).run()
        assert m.decision_epochs > 0
        assert m.tasks_total == 4 * n


def test_resume_restores_the_critic_and_the_value_normaliser(tmp_path: Path) -> None:
    out = tmp_path / "run"
    first = PpoTrainer(_tiny("mappo", episodes=2), out)
    first.train()
    mean = float(first.learner.normalizer.mean)
    assert mean != 0.0
    second = PpoTrainer(_tiny("mappo", episodes=4), out)
    assert second.resume_if_possible() is True
    assert second.episode == 2
    assert float(second.learner.normalizer.mean) == mean
    for k, v in first.critic.state_dict().items():
        assert torch.equal(second.critic.state_dict()[k], v), k
    second.train()
    assert load_manifest(out).episodes_trained == 4


def test_config_refuses_a_micro_level() -> None:
    with pytest.raises(ValueError, match="no micro level"):
        PpoConfig(env=EnvConfig(micro=True))


@pytest.mark.parametrize(
    ("algorithm", "reason"),
    [("qmix-v9", "is not one this uavsched runs"), ("smdp", "algorithm 'smdp' but a 'mappo' configuration")],
)
def test_the_loader_refuses_an_unknown_or_inconsistent_algorithm(
    algorithm: str, reason: str, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    PpoTrainer(_tiny("mappo", episodes=1), out).train()
    assert isinstance(registry.load(out), PpoPolicy)  # dispatched on "mappo"
    manifest = out / "manifest.json"
    raw = json.loads(manifest.read_text())
    raw["algorithm"] = algorithm
    manifest.write_text(json.dumps(raw))
    with pytest.raises(PolicyLoadError, match=reason):
        registry.load(out)
