"""The macro level of the fleet as a PettingZoo `ParallelEnv` (needs the `marl` extra).

One agent per vehicle, "uav0" … "uav{N-1}" in fleet order. Each `step` is one
macro step of `SmdpEnv` (the micro level runs inside it, greedy: cruise unless
masked; set `env.smdp.micro_chooser` to plug a learner in):

- observation (per agent): a `spaces.Dict` with "observation" (float32, the
  agent's row of `Observation.obs`) and "action_mask" (int8, 1 where the slot
  is available), as PettingZoo's masked environments give them;
- action: `Discrete(n_actions)`, the slot layout of `FeatureConfig`
  ([serve slot 0..K-1 | charge slot 0..M-1 | hold | continue]). A busy vehicle's
  mask holds only "continue", and whatever it is sent, it continues;
- reward: the agent's R_i of the macro step (its discounted running cost and
  terminal rewards, `SmdpEnv`);
- infos (per agent): "duration_s" (ΔT of the step), "discount" (γ^ΔT, what an
  SMDP target multiplies by), "state" (the mixer's global state, also `state()`),
  "time_s" (the clock at the new epoch), "free" (whether the agent decides at
  it), "invalid_action" / "conflict" (whether its action this step was
  replaced, see below) and the episode's running counts "invalid_actions" and
  "conflicts";
- `state()` / `state_space`: the mixer's global state, size fixed by N and the stations.

Unavailable actions (the rule): an agent's action is used as given when it is
an integer whose slot is open in its mask. Otherwise (a masked slot, a number
outside the action space, a missing entry) it is replaced and counted in
"invalid_action"/"invalid_actions": a busy agent continues, a free agent holds
or, when the safety shield has taken hold away from it (it must go to charge),
takes its first open slot. Two free agents picking the same task in one step:
agents are served in agent order, the first one gets the task, each later one
falls back as above and is counted in "conflict"/"conflicts". Nothing is raised
for either; an agent name that is not one of `possible_agents` is an error.

Episode end: when the SMDP episode ends (every task terminal, or the scenario's
horizon), every live agent terminates and `agents` empties. A vehicle lost on
the way terminates at the step it is lost (its reward of that step carries the
loss penalty) and leaves `agents`; the others go on. Nothing truncates.

Seeding: `reset(seed=s)` plays the scenario generated with seed s (the same
episode as `SmdpEnv.reset(s)`) and reseeds the generator that draws the seeds
of later `reset()` calls without one; the constructor's `seed` seeds that
generator first.
"""

from __future__ import annotations

import numbers
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray
from pettingzoo import ParallelEnv  # type: ignore[import-untyped]

from policies.envs.smdp import EnvConfig, SmdpEnv
from policies.interface import VehicleStatus
from policies.observation import Observation

__all__ = ["UavFleetParallelEnv"]

AgentObs = dict[str, NDArray[Any]]
AgentInfo = dict[str, Any]

_SEED_RANGE = 2**31


class UavFleetParallelEnv(ParallelEnv):  # type: ignore[misc]
    """See the module docstring."""

    metadata: ClassVar[dict[str, Any]] = {
        "name": "uavsched_macro_v0",
        "render_modes": [],
        "is_parallelizable": True,
    }
    render_mode = None

    def __init__(self, config: EnvConfig | None = None, seed: int | None = None) -> None:
        self.config = config if config is not None else EnvConfig()
        self.smdp = SmdpEnv(self.config)
        info = self.smdp.info()
        self.n_vehicles = info["n_agents"]
        self.n_actions = info["n_actions"]
        self.possible_agents: list[str] = [f"uav{i}" for i in range(self.n_vehicles)]
        self.agents: list[str] = []
        self._index = {agent: i for i, agent in enumerate(self.possible_agents)}
        features = self.config.features
        self._hold = features.hold_action
        self._continue = features.continue_action
        self._k_tasks = features.k_tasks
        self._observation_spaces: dict[str, spaces.Dict] = {
            agent: spaces.Dict(
                {
                    "observation": spaces.Box(-np.inf, np.inf, shape=(info["obs_dim"],), dtype=np.float32),
                    "action_mask": spaces.Box(0, 1, shape=(self.n_actions,), dtype=np.int8),
                }
            )
            for agent in self.possible_agents
        }
        self._action_spaces: dict[str, spaces.Discrete] = {
            agent: spaces.Discrete(self.n_actions) for agent in self.possible_agents
        }
        self.state_space = spaces.Box(-np.inf, np.inf, shape=(info["state_dim"],), dtype=np.float32)
        self._rng = np.random.default_rng(seed)
        self._obs: Observation | None = None
        self.episode_seed: int | None = None
        self.invalid_actions = 0
        self.conflicts = 0

    # ---- spaces ----

    def observation_space(self, agent: str) -> spaces.Dict:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._action_spaces[agent]

    # ---- episode ----

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, AgentObs], dict[str, AgentInfo]]:
        """Start an episode (`options` is accepted and unused)."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            episode_seed = int(seed)
        else:
            episode_seed = int(self._rng.integers(_SEED_RANGE))
        self.episode_seed = episode_seed
        self._obs = obs = self.smdp.reset(episode_seed)
        if self.smdp.n_agents != self.n_vehicles:
            raise RuntimeError(
                f"the scenario has {self.smdp.n_agents} vehicles, the spaces are for {self.n_vehicles}"
            )
        self.invalid_actions = 0
        self.conflicts = 0
        if self.smdp.done:  # an episode over before its first epoch
            self.agents = []
            return {}, {}
        self.agents = [a for a in self.possible_agents if not self._lost(self._index[a])]
        empty = dict.fromkeys(self.agents, False)
        return self._observations(obs), self._infos(obs, 0.0, 1.0, empty, empty)

    def step(
        self, actions: dict[str, Any]
    ) -> tuple[
        dict[str, AgentObs],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, AgentInfo],
    ]:
        obs = self._obs
        if obs is None or self.smdp.done or not self.agents:
            raise RuntimeError("the episode is over (or never began); call reset()")
        unknown = set(actions) - set(self._index)
        if unknown:
            raise ValueError(f"unknown agents {sorted(unknown)}; agents are {self.possible_agents[0]}…")
        slots, invalid, conflict = self._slots(actions, obs)
        result = self.smdp.step(slots)
        self._obs = nxt = result.obs
        live = self.agents
        rewards = {a: float(result.rewards[self._index[a]]) for a in live}
        if result.done:
            terminated = dict.fromkeys(live, True)
        else:
            terminated = {a: self._lost(self._index[a]) for a in live}
        truncated = dict.fromkeys(live, False)
        observations = self._observations(nxt)
        infos = self._infos(nxt, result.duration_s, result.discount, invalid, conflict)
        self.agents = [a for a in live if not terminated[a]]
        return observations, rewards, terminated, truncated, infos

    @property
    def macro_observation(self) -> Observation:
        """The current epoch's featurized view of every vehicle (observations, masks, which task
        or station each slot holds, the global state): for reading, not for changing."""
        if self._obs is None:
            raise RuntimeError("call reset() first")
        return self._obs

    def state(self) -> NDArray[np.float32]:
        if self._obs is None:
            raise RuntimeError("call reset() first")
        return self._obs.state.copy()

    def render(self) -> None:
        return None

    def close(self) -> None:
        return None

    # ---- helpers ----

    def _lost(self, i: int) -> bool:
        return self.smdp.snapshot.fleet.status[i] is VehicleStatus.LOST

    def _fallback(self, obs: Observation, i: int) -> int:
        if not obs.free[i]:
            return self._continue
        row = obs.avail[i]
        return self._hold if row[self._hold] else int(np.argmax(row))

    def _slots(
        self, actions: dict[str, Any], obs: Observation
    ) -> tuple[NDArray[np.int64], dict[str, bool], dict[str, bool]]:
        """The slot of every vehicle under the unavailable-action rule (module docstring)."""
        slots = np.full(self.n_vehicles, self._continue, dtype=np.int64)
        invalid = dict.fromkeys(self.agents, False)
        conflict = dict.fromkeys(self.agents, False)
        taken: set[str] = set()
        for agent in self.agents:
            i = self._index[agent]
            raw = actions.get(agent)
            if isinstance(raw, np.ndarray) and raw.shape == ():
                raw = raw.item()
            slot = int(raw) if isinstance(raw, numbers.Integral) and not isinstance(raw, bool) else -1
            if not (0 <= slot < self.n_actions and obs.avail[i, slot]):
                invalid[agent] = True
                self.invalid_actions += 1
                slot = self._fallback(obs, i)
            if slot < self._k_tasks and obs.free[i]:
                tid = obs.task_slots[i][slot]
                if tid in taken:
                    conflict[agent] = True
                    self.conflicts += 1
                    slot = self._fallback(obs, i)
                elif tid is not None:
                    taken.add(tid)
            slots[i] = slot if obs.free[i] else self._continue
        return slots, invalid, conflict

    def _observations(self, obs: Observation) -> dict[str, AgentObs]:
        mask = obs.avail.astype(np.int8)
        features = obs.obs
        return {
            a: {"observation": features[self._index[a]].copy(), "action_mask": mask[self._index[a]]}
            for a in self.agents
        }

    def _infos(
        self,
        obs: Observation,
        duration_s: float,
        discount: float,
        invalid: dict[str, bool],
        conflict: dict[str, bool],
    ) -> dict[str, AgentInfo]:
        state = obs.state
        time_s = self.smdp.time_s
        return {
            a: {
                "duration_s": duration_s,
                "discount": discount,
                "state": state,
                "time_s": time_s,
                "free": bool(obs.free[self._index[a]]),
                "invalid_action": invalid.get(a, False),
                "conflict": conflict.get(a, False),
                "invalid_actions": self.invalid_actions,
                "conflicts": self.conflicts,
            }
            for a in self.agents
        }
