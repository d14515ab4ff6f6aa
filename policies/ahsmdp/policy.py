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
from policies.features import FeatureConfig, featurize
from policies.interface import FleetSnapshot, MacroAction, Serve
from policies.masking import MaskingConfig, micro_mask
from policies.micro import LegOutcome, MicroAction, MicroContext, micro_context, micro_features, speed_level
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
        if self.micro is None:
            return actions
        return {vid: self._with_speed(snapshot, vid, a) for vid, a in actions.items()}

    def _with_speed(self, snap: FleetSnapshot, vid: str, action: MacroAction) -> MacroAction:
        """The micro level's choice at the start of the leg, as the macro action's speed."""
        if self.micro is None or not isinstance(action, Serve):
            return action
        v = snap.vehicle(vid)
        task = snap.task(action.task_id)
        ctx = micro_context(
            vehicle=0,
            time_s=snap.time_s,
            east_m=v.east_m,
            north_m=v.north_m,
            target_east_m=task.east_m,
            target_north_m=task.north_m,
            soc=v.soc,
            wind_east_m_s=snap.wind_east_m_s,
            wind_north_m_s=snap.wind_north_m_s,
            spec=snap.spec,
            on_charge_leg=False,
            release_s=task.release_s,
            deadline_s=task.deadline_s,
            service_s=task.service_s,
        )
        if ctx is None or ctx.remaining_m < 1.0:
            return action
        choice = self.micro.choose(ctx)
        return Serve(action.task_id, speed_level(choice))
