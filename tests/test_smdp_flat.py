"""The flat SMDP baseline (`smdp`): the (slot, speed) action layout, masks, the speed reaching
the world with no micro level, γ^ΔT over variable durations, and a checkpoint that loads and plays."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from mock_vehicle.scenarios import generate
from policies import registry
from policies.ahsmdp.checkpoint import load_manifest
from policies.envs.smdp import EnvConfig, SmdpEnv
from policies.interface import Serve, SpeedLevel
from policies.observation import FeatureConfig
from policies.sim.event_sim import EventSimulator
from policies.smdp_flat.actions import (
    N_SPEEDS,
    SPEEDS,
    flat_avail,
    n_flat_actions,
    select_flat,
    slot_utilities,
    to_flat,
)
from policies.smdp_flat.config import FlatSmdpConfig
from policies.smdp_flat.policy import FlatSmdpPolicy
from policies.smdp_flat.train import FlatSmdpTrainer

FEATURES = FeatureConfig(k_tasks=4, m_stations=2, id_width=4)
TINY = FlatSmdpConfig(
    env=EnvConfig(scenario="baseline", n=3, micro=False, features=FEATURES),
    episodes=3,
    batch_episodes=2,
    buffer_episodes=8,
    hidden_dim=8,
    validate_every=0,
)


def test_flat_layout_repeats_each_slot_per_speed() -> None:
    cfg = FEATURES
    assert n_flat_actions(cfg) == (4 + 2) * 3 + 2
    avail = np.array([[True, False, True, False, True, False, True, False]])
    flat = flat_avail(avail, cfg)
    assert flat.shape == (1, n_flat_actions(cfg))
    for slot in range(cfg.k_tasks + cfg.m_stations):
        for speed in range(N_SPEEDS):
            assert flat[0, to_flat(slot, speed, cfg)] == avail[0, slot]
    assert flat[0, to_flat(cfg.hold_action, 0, cfg)] == avail[0, cfg.hold_action]
    assert flat[0, to_flat(cfg.continue_action, 0, cfg)] == avail[0, cfg.continue_action]
    q = np.arange(n_flat_actions(cfg), dtype=np.float32)[None]
    util = slot_utilities(q, cfg)
    assert util[0, 1] == to_flat(1, 2, cfg)  # a slot's utility is its best speed's


@pytest.mark.parametrize("epsilon", [0.0, 0.5, 1.0])
def test_choices_are_available_and_carry_their_speed(epsilon: float) -> None:
    env = SmdpEnv(EnvConfig(scenario="multi_constraint", n=6, micro=False))
    cfg = env.config.features
    rng = np.random.default_rng(4)
    obs = env.reset(7)
    steps = 0
    while not env.done and steps < 80:
        q = rng.standard_normal((env.n_agents, n_flat_actions(cfg))).astype(np.float32)
        # Masked actions score highest: choosing one would be visible.
        q[~flat_avail(obs.avail, cfg)] += 100.0
        slots, flat, speeds = select_flat(q, obs, cfg, epsilon, rng)
        fa = flat_avail(obs.avail, cfg)
        for i in range(env.n_agents):
            if obs.free[i]:
                assert fa[i, flat[i]] or slots[i] == cfg.hold_action
            else:
                assert slots[i] == cfg.continue_action
            moving = slots[i] < cfg.k_tasks + cfg.m_stations
            assert (i in speeds) == moving
            if moving:
                speed = SPEEDS.index(speeds[i])
                assert flat[i] == to_flat(int(slots[i]), speed, cfg)
                if epsilon == 0.0:  # greedy: the best speed of the chosen slot
                    assert speed == int(q[i, slots[i] * N_SPEEDS : (slots[i] + 1) * N_SPEEDS].argmax())
        obs = env.step(slots, speeds).obs
        steps += 1
    assert steps > 10


def test_the_speed_reaches_the_world_without_a_micro_level() -> None:
    env = SmdpEnv(EnvConfig(scenario="baseline", n=2, micro=False))
    cfg = env.config.features
    obs = env.reset(3)
    assert env.world.micro is None
    hold_all = np.full(env.n_agents, cfg.hold_action, dtype=np.int64)
    while not (obs.free & obs.avail[:, 0]).any():  # until a task is released
        obs = env.step(hold_all).obs
    i = int(np.flatnonzero(obs.free & obs.avail[:, 0])[0])
    slots = hold_all.copy()
    slots[i] = 0
    task_id = obs.task_slots[i][0]
    assert task_id is not None
    vid = env.world.vehicle_ids[i]
    applied: list[Any] = []
    plans: list[list[Any]] = []
    original = env.world.apply_actions

    def spy(t: float, askable: Any, actions: Any) -> None:
        applied.append(actions)
        # With no micro hook the world flies the leg in one piece at the speed the action names.
        plans.append(env.world.build_plan(env.world.vehicles[i], actions[vid]))
        original(t, askable, actions)

    env.world.apply_actions = spy  # type: ignore[method-assign]
    env.step(slots, {i: SpeedLevel.FAST})
    assert applied[0][vid] == Serve(task_id, SpeedLevel.FAST)
    cruise_legs = [s for s in plans[0] if s.airspeed_m_s > 0.0]
    assert cruise_legs
    assert cruise_legs[0].airspeed_m_s == env.world.spec.max_airspeed_m_s


def test_training_records_variable_durations_and_loads(tmp_path: Path) -> None:
    out = tmp_path / "smdp"
    trainer = FlatSmdpTrainer(TINY, out)
    logs = trainer.train()
    assert [e.episode for e in logs] == [0, 1, 2]
    episode = trainer.replay._episodes[-1]
    assert episode.avail.shape[-1] == n_flat_actions(FEATURES)
    assert episode.actions.max() < n_flat_actions(FEATURES)
    # Async epochs: ΔT varies, and the discount is γ^ΔT of each step.
    assert len(set(np.round(episode.discount, 6).tolist())) > 3
    assert np.all((episode.discount > 0) & (episode.discount <= 1))
    manifest = load_manifest(out)
    assert manifest.algorithm == "smdp"
    assert manifest.config == TINY
    policy = registry.load(out)
    assert isinstance(policy, FlatSmdpPolicy)
    assert policy.micro is None
    scen = generate("baseline", 3, 100)
    obs = SmdpEnv(TINY.env).reset(100)
    h = np.zeros((3, TINY.hidden_dim), dtype=np.float32)
    with torch.no_grad():
        q_t, _ = trainer.agent(torch.from_numpy(obs.obs), torch.from_numpy(h))
    np.testing.assert_allclose(policy.agent.forward(obs.obs, h)[0], q_t.numpy(), atol=1e-5)
    m = EventSimulator(scen, policy, 100).run()
    assert m.decision_epochs > 0
    assert m.tasks_total == 12


def test_config_refuses_a_micro_level() -> None:
    with pytest.raises(ValueError, match="no micro level"):
        FlatSmdpConfig(env=EnvConfig(micro=True))
