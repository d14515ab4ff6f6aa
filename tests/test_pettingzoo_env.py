"""The PettingZoo wrapper of the macro level: API, rollouts, the unavailable-action rule, seeding."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

# pettingzoo is a dev dependency: imported plainly, so a missing package fails the run
# instead of skipping these tests unseen.
from pettingzoo.test import parallel_api_test  # type: ignore[import-untyped]

from policies.envs.pettingzoo_env import UavFleetParallelEnv
from policies.envs.smdp import EnvConfig, SmdpEnv
from policies.masking import MaskingConfig
from policies.observation import FeatureConfig

SMALL = EnvConfig(scenario="baseline", n=3)
# No masks at either level: random actions strand and lose vehicles.
RECKLESS = EnvConfig(
    scenario="multi_constraint",
    n=3,
    features=FeatureConfig(masking=False),
    masking=MaskingConfig(enabled=False),
)

Obs = dict[str, dict[str, np.ndarray[Any, Any]]]


def masked_random(env: UavFleetParallelEnv, obs: Obs) -> dict[str, int]:
    return {a: int(env.action_space(a).sample(mask=obs[a]["action_mask"])) for a in env.agents}


def hold_or_continue(env: UavFleetParallelEnv, obs: Obs) -> dict[str, int]:
    f = env.config.features
    return {
        a: f.hold_action if obs[a]["action_mask"][f.hold_action] else f.continue_action for a in env.agents
    }


@pytest.mark.parametrize("config", [SMALL, RECKLESS], ids=["baseline", "reckless"])
def test_parallel_api(config: EnvConfig) -> None:
    parallel_api_test(UavFleetParallelEnv(config, seed=0), num_cycles=400)


def test_spaces_metadata_and_state() -> None:
    env = UavFleetParallelEnv(SMALL, seed=0)
    assert env.metadata["name"] == "uavsched_macro_v0"
    assert env.possible_agents == ["uav0", "uav1", "uav2"]
    f = SMALL.features
    for a in env.possible_agents:
        assert env.observation_space(a) is env.observation_space(a)
        assert env.action_space(a) is env.action_space(a)
        assert env.action_space(a).n == f.n_actions
        assert env.observation_space(a)["observation"].shape == (f.obs_dim,)
        assert env.observation_space(a)["action_mask"].dtype == np.int8
    obs, infos = env.reset(seed=1)
    assert env.agents == env.possible_agents
    state = env.state()
    assert state.shape == env.state_space.shape
    assert state.dtype == np.float32
    for a in env.agents:
        assert env.observation_space(a).contains(obs[a])
        assert obs[a]["observation"].dtype == np.float32
        assert infos[a]["state"].tobytes() == state.tobytes()
        assert (infos[a]["duration_s"], infos[a]["discount"]) == (0.0, 1.0)


def test_random_masked_rollout_reaches_termination() -> None:
    env = UavFleetParallelEnv(SMALL, seed=0)
    obs, _ = env.reset(seed=2)
    gamma = SMALL.gamma_per_s
    steps = 0
    busy_seen = False
    while env.agents:
        actions = masked_random(env, obs)
        obs, rewards, terminated, truncated, infos = env.step(actions)
        steps += 1
        assert set(rewards) == set(terminated) == set(truncated) == set(infos) == set(actions)
        for a, info in infos.items():
            assert math.isfinite(rewards[a])
            assert info["discount"] == pytest.approx(gamma ** info["duration_s"])
            assert info["state"].shape == env.state_space.shape
            assert not info["invalid_action"]
            assert not truncated[a]
            mask = obs[a]["action_mask"]
            if not info["free"]:
                busy_seen = True
                assert mask.tolist() == [0] * (len(mask) - 1) + [1], "a busy agent may only continue"
        assert steps < 5000
    assert all(terminated.values())
    assert env.agents == []
    assert busy_seen
    assert env.smdp.done
    assert 0.0 <= env.smdp.metrics().completion_rate <= 1.0
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_a_lost_vehicle_terminates_alone() -> None:
    env = UavFleetParallelEnv(RECKLESS, seed=0)
    obs, _ = env.reset(seed=0)
    # The random actions are seeded (gymnasium's spaces draw from their own generator): with
    # these, a vehicle is lost while the others fly on (some seeds lose none alone).
    for i, agent in enumerate(env.possible_agents):
        env.action_space(agent).seed(100 + i)
    lost_alone = False
    while env.agents:
        obs, rewards, terminated, _, _ = env.step(masked_random(env, obs))
        gone = [a for a, t in terminated.items() if t]
        if gone and env.agents:
            lost_alone = True
            assert all(rewards[a] < -5.0 for a in gone)  # the loss penalty
            assert not set(gone) & set(env.agents)
    assert lost_alone


def _twin_steps(
    seed: int,
    actions_a: dict[str, Any],
    actions_b: dict[str, Any],
    prefix: list[dict[str, Any]] | None = None,
) -> tuple[Any, Any]:
    """Two envs reset with `seed`, stepped through `prefix`, then one step each with its actions."""
    a, b = UavFleetParallelEnv(SMALL), UavFleetParallelEnv(SMALL)
    a.reset(seed=seed)
    b.reset(seed=seed)
    for actions in prefix or []:
        a.step(actions)
        b.step(actions)
    return a.step(actions_a), b.step(actions_b)


def _same_step(x: Any, y: Any) -> None:
    for agent in x[0]:
        assert x[0][agent]["observation"].tobytes() == y[0][agent]["observation"].tobytes()
        assert x[1][agent] == y[1][agent]


def test_an_unavailable_action_is_replaced_and_counted() -> None:
    env = UavFleetParallelEnv(SMALL)
    f = SMALL.features
    obs, infos = env.reset(seed=3)
    free = [a for a in env.agents if infos[a]["free"]]
    assert free
    agent = free[0]
    masked = int(np.flatnonzero(obs[agent]["action_mask"] == 0)[0])
    base = hold_or_continue(env, obs)
    for bad in (masked, f.continue_action, 999, -1, 2.5, "serve", None):
        actions: dict[str, Any] = {**base, agent: bad}
        if bad is None:
            del actions[agent]  # a missing action counts the same
        replaced, held = _twin_steps(3, actions, base)
        _same_step(replaced, held)  # the free agent held instead
        info = replaced[4][agent]
        assert info["invalid_action"]
        assert info["invalid_actions"] == 1
        assert not any(replaced[4][a]["invalid_action"] for a in replaced[4] if a != agent)
    # A busy agent sent anything but continue continues (and is counted).
    env.reset(seed=3)
    obs, *_, infos = env.step(hold_or_continue(env, obs))
    for _ in range(200):
        busy = [a for a in env.agents if not infos[a]["free"]]
        if busy:
            break
        obs, *_, infos = env.step(masked_random(env, obs))
    assert busy
    actions = masked_random(env, obs)
    actions[busy[0]] = 0
    *_, infos = env.step(actions)
    assert infos[busy[0]]["invalid_action"]
    with pytest.raises(ValueError, match="unknown agents"):
        env.step({"uav9": 0})


def _shared_task(env: UavFleetParallelEnv, obs: Obs) -> tuple[str, int, str, int] | None:
    """Two free agents (in agent order) with one task open in both their masks."""
    slots = env.macro_observation.task_slots
    index = {a: i for i, a in enumerate(env.possible_agents)}
    free = [a for a in env.agents if env.macro_observation.free[index[a]]]
    for i, a in enumerate(free):
        for b in free[i + 1 :]:
            for sa, tid in enumerate(slots[index[a]]):
                if tid is not None and obs[a]["action_mask"][sa] and tid in slots[index[b]]:
                    sb = slots[index[b]].index(tid)
                    if obs[b]["action_mask"][sb]:
                        return a, sa, b, sb
    return None


def test_two_agents_on_one_task_first_one_wins() -> None:
    env = UavFleetParallelEnv(SMALL)
    obs, _ = env.reset(seed=4)
    prefix: list[dict[str, Any]] = []
    while (shared := _shared_task(env, obs)) is None:
        assert env.agents, "no epoch with two free agents sharing a task"
        prefix.append(hold_or_continue(env, obs))
        obs, *_ = env.step(prefix[-1])
    a, sa, b, sb = shared
    base = hold_or_continue(env, obs)
    both, first_only = _twin_steps(4, {**base, a: sa, b: sb}, {**base, a: sa}, prefix)
    _same_step(both, first_only)  # the later agent held
    info_a, info_b = both[4][a], both[4][b]
    assert info_b["conflict"]
    assert info_b["conflicts"] == 1
    assert not info_b["invalid_action"]
    assert not info_a["conflict"]


def test_seeding() -> None:
    env = UavFleetParallelEnv(SMALL)
    first, _ = env.reset(seed=7)
    env.step(hold_or_continue(env, first))
    again, _ = env.reset(seed=7)
    other, _ = env.reset(seed=8)
    for a in env.possible_agents:
        assert first[a]["observation"].tobytes() == again[a]["observation"].tobytes()
    assert any(first[a]["observation"].tobytes() != other[a]["observation"].tobytes() for a in first)
    # reset(seed=s) is SmdpEnv.reset(s).
    direct = SmdpEnv(SMALL).reset(7)
    assert np.stack([first[a]["observation"] for a in env.possible_agents]).tobytes() == direct.obs.tobytes()
    # Without a seed: drawn from the constructor's generator, reproducibly.
    x, y = UavFleetParallelEnv(SMALL, seed=5), UavFleetParallelEnv(SMALL, seed=5)
    ox, oy = x.reset()[0], y.reset()[0]
    assert x.episode_seed == y.episode_seed
    assert all(ox[a]["observation"].tobytes() == oy[a]["observation"].tobytes() for a in ox)
    ox, oy = x.reset()[0], y.reset()[0]
    assert x.episode_seed == y.episode_seed
