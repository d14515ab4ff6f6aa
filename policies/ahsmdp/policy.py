"""A trained AH-SMDP policy as a `Policy`: what the simulator and the daemon call.

The agent network runs once per decision for every vehicle (the GRU's hidden
state is kept per vehicle id, so the policy runs at any fleet size); slots are
decoded greedily with the conflict rule of `policies.decode`. The micro level,
when the checkpoint has one, is exposed as `micro` (a `MicroHook`): the
simulators and the daemon (`scheduler/micro_exec.py`) fly legs checkpoint by
checkpoint with it; its choice at the start of a leg is also the macro
action's speed.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray

from policies.ahsmdp.numpy_agent import NumpyMlp, NumpyRnnAgent
from policies.decode import select_slots, slots_to_actions
from policies.interface import FleetSnapshot, MacroAction
from policies.masking import MaskingConfig, micro_mask
from policies.micro import LegOutcome, MicroAction, MicroContext, micro_features, with_micro_speed
from policies.observation import FeatureConfig, featurize
from policies.reward import RewardConfig

F32 = NDArray[np.float32]


class GreedyMicro:
    """The micro Q network decoded greedily within Algorithm 1's mask."""

    def __init__(self, net: NumpyMlp, masking: MaskingConfig, reward: RewardConfig) -> None:
        self.net = net
        self.masking = masking
        self.reward = reward

    def choose(self, ctx: MicroContext) -> MicroAction:
        mask = micro_mask(
            ctx.soc, ctx.rho_time, ctx.on_charge_leg, self.masking, self.reward, ctx.hovers_on_leg
        )
        q = self.net.forward(micro_features(ctx)[None, :])[0]
        return MicroAction(int(np.argmax(np.where(mask, q, -np.inf))))

    def leg_ended(self, vehicle: int, time_s: float, outcome: LegOutcome) -> None:
        return None


class AhSmdpPolicy:
    def __init__(
        self,
        agent: NumpyRnnAgent,
        features: FeatureConfig,
        micro: GreedyMicro | None,
        name: str = "ahsmdp",
    ) -> None:
        self.name = name
        self.agent = agent
        self.features = features
        self.micro = micro
        # The GRU state of each vehicle, as one [N, H] array for the fleet order last seen.
        self._hidden_ids: tuple[str, ...] = ()
        self._hidden = np.zeros((0, agent.hidden_dim), dtype=np.float32)

    def reset(self, seed: int) -> None:
        self._hidden_ids = ()
        self._hidden = np.zeros((0, self.agent.hidden_dim), dtype=np.float32)

    def _hidden_for(self, ids: tuple[str, ...]) -> F32:
        if ids == self._hidden_ids:
            return self._hidden
        known = {vid: i for i, vid in enumerate(self._hidden_ids)}
        out = np.zeros((len(ids), self.agent.hidden_dim), dtype=np.float32)
        for i, vid in enumerate(ids):
            j = known.get(vid)
            if j is not None:
                out[i] = self._hidden[j]
        return out

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        obs = featurize(snapshot, self.features)
        ids = snapshot.fleet.ids
        q, self._hidden = self.agent.forward(obs.obs, self._hidden_for(ids))
        self._hidden_ids = ids
        slots = select_slots(q, obs, self.features)
        actions = slots_to_actions(slots, obs, ids, snapshot.time_s, self.features)
        micro = self.micro
        if micro is None:
            return actions
        return {vid: with_micro_speed(micro, snapshot, vid, a) for vid, a in actions.items()}
