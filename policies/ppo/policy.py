"""A trained MAPPO / IPPO actor as a `Policy`: the shared actor on each vehicle's observation,
decoded greedily (the most probable open slot) with the conflict rule. No micro level: legs
are flown at the macro action's speed (cruise). The critic is used in training only."""

from __future__ import annotations

from collections.abc import Mapping

from policies.ahsmdp.numpy_agent import NumpyMlp
from policies.decode import select_slots, slots_to_actions
from policies.interface import FleetSnapshot, MacroAction
from policies.observation import FeatureConfig, featurize


class PpoPolicy:
    micro = None

    def __init__(self, actor: NumpyMlp, features: FeatureConfig, name: str = "mappo") -> None:
        self.name = name
        self.actor = actor
        self.features = features

    def reset(self, seed: int) -> None:
        return None

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        obs = featurize(snapshot, self.features)
        logits = self.actor.forward(obs.obs)
        slots = select_slots(logits, obs, self.features)
        return slots_to_actions(slots, obs, snapshot.fleet.ids, snapshot.time_s, self.features)
