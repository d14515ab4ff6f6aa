"""The executable AH-SMDP policy keeps one GRU state per vehicle id, whatever the fleet order."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from mock_vehicle.scenarios import generate
from policies.agents.rnn_agent import RnnAgent
from policies.ahsmdp.numpy_agent import NumpyRnnAgent
from policies.ahsmdp.policy import AhSmdpPolicy
from policies.interface import FleetArrays, FleetSnapshot
from policies.observation import FeatureConfig, featurize
from policies.sim.event_sim import EventSimulator


class _Recorder:
    name = "recorder"

    def __init__(self) -> None:
        self.snapshots: list[FleetSnapshot] = []

    def reset(self, seed: int) -> None:
        return None

    def decide(self, snapshot: FleetSnapshot) -> dict[str, object]:
        self.snapshots.append(snapshot)
        return {}


def _policy() -> AhSmdpPolicy:
    torch.manual_seed(0)
    cfg = FeatureConfig()
    net = RnnAgent(cfg.obs_dim, cfg.n_actions, 16)
    weights = {k: v.detach().numpy().copy() for k, v in net.state_dict().items()}
    return AhSmdpPolicy(NumpyRnnAgent(weights), cfg, micro=None)


def _reversed(snap: FleetSnapshot) -> FleetSnapshot:
    return replace(snap, fleet=FleetArrays.from_views(list(reversed(snap.vehicles))))


def test_hidden_state_follows_the_vehicle_id_not_its_row() -> None:
    rec = _Recorder()
    EventSimulator(generate("baseline", 4, 0), rec, 0).run()  # type: ignore[arg-type]
    first, second = rec.snapshots[0], rec.snapshots[3]
    policy = _policy()
    policy.decide(first)
    h_first = {vid: policy._hidden[i].copy() for i, vid in enumerate(first.fleet.ids)}
    flipped = _reversed(second)
    policy.decide(flipped)
    obs = featurize(flipped, policy.features)
    for i, vid in enumerate(flipped.fleet.ids):
        _, expected = policy.agent.forward(obs.obs[i : i + 1], h_first[vid][None, :])
        np.testing.assert_allclose(policy._hidden[i], expected[0], rtol=1e-6, atol=1e-7)
    # reset forgets: the same call from zeros gives another state
    policy.reset(0)
    policy.decide(flipped)
    _, from_zero = policy.agent.forward(obs.obs, np.zeros_like(policy._hidden))
    np.testing.assert_allclose(policy._hidden, from_zero, rtol=1e-6, atol=1e-7)
