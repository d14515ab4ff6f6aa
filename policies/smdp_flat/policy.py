"""A trained flat SMDP agent as a `Policy`: the shared GRU agent scores every (slot, speed),
decoded greedily with the conflict rule; the macro action carries the speed (no micro level)."""

from __future__ import annotations

from collections.abc import Mapping

from policies.ahsmdp.numpy_agent import NumpyRnnAgent
from policies.ahsmdp.policy import AhSmdpPolicy
from policies.decode import slots_to_actions
from policies.interface import FleetSnapshot, MacroAction
from policies.observation import FeatureConfig, featurize
from policies.smdp_flat.actions import select_flat


class FlatSmdpPolicy(AhSmdpPolicy):
    """AH-SMDP's executable policy (the GRU state kept per vehicle id) with the flat decoding."""

    def __init__(self, agent: NumpyRnnAgent, features: FeatureConfig, name: str = "smdp") -> None:
        super().__init__(agent, features, None, name=name)

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        obs = featurize(snapshot, self.features)
        ids = snapshot.fleet.ids
        q, self._hidden = self.agent.forward(obs.obs, self._hidden_for(ids))
        self._hidden_ids = ids
        slots, _, speeds = select_flat(q, obs, self.features)
        return slots_to_actions(slots, obs, ids, snapshot.time_s, self.features, speeds)
