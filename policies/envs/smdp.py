"""The macro SMDP over the event-driven simulator (paper §3.2), with the micro level inside.

`SmdpEnv.reset(seed)` plays the episode up to its first decision epoch and
returns every agent's `Observation`; `step(slots)` applies one slot per agent
(busy agents: continue), plays on to the next epoch and returns what the
macro step earned: R_i for each agent (M_up: the discounted running cost of
its micro execution plus its terminal rewards), the duration ΔT and the
discount γ^ΔT that the SMDP target uses.

Alignment of decision epochs:
- `async`: an epoch the moment any vehicle is free (a task ended, a task was
  released, a hold ran out); busy agents keep their action (MacCen-Q style:
  their only available action is `continue`, so targets are conditioned on it).
- `barrier` (the paper): a round ends when every live vehicle has finished
  (ΔT = max_i τ_i; early finishers hover or wait and pay for it) or when the
  round has lasted T_max; then the free ones decide and busy ones continue
  (interrupting a vehicle mid-service or mid-charge would waste the work done).
- `fixed` (the AH-MDP ablation): an epoch every `fixed_step_s`; the discount is
  γ per step, the same at every step.

Reward attribution: a completed task pays its vehicle
`task_reward · (1 + priority_weight · (priority − 1))` (priority_weight 0 by default:
every task counts the same, as the completion rate does),
a failed one costs its vehicle `task_failed_penalty`, an expired one costs the
team `task_expired_penalty` (split over live agents), a lost vehicle costs
`vehicle_lost_penalty`; all discounted from the moment they happen.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from mock_vehicle.scenarios import generate
from mock_vehicle.scenarios.model import Scenario
from policies.decode import slots_to_actions
from policies.interface import FleetSnapshot, MacroAction, SpeedLevel, VehicleStatus
from policies.masking import MaskingConfig, micro_mask
from policies.micro import LegOutcome, MicroAction, MicroContext, micro_features
from policies.observation import FeatureConfig, Observation, featurize, state_dim
from policies.reward import RewardConfig, running_cost
from policies.sim.event_sim import EventSimulator
from policies.sim.metrics import EpisodeMetrics
from policies.sim.world import TERMINAL_TASK_STATES, TaskRT, TaskState, VehicleRT

F32 = NDArray[np.float32]
IntArray = NDArray[np.int64]

# Epochs accepted at one instant before the env lets time move on (guards a policy
# that keeps choosing actions which end at once).
MAX_EPOCHS_PER_INSTANT = 8


class Alignment(StrEnum):
    BARRIER = "barrier"
    ASYNC = "async"
    FIXED = "fixed"


class EnvConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    scenario: str = "multi_constraint"
    n: int = Field(10, ge=1, le=100)
    alignment: Alignment = Alignment.ASYNC
    gamma_per_s: float = Field(0.999, gt=0, le=1)
    # The paper's T_max: long enough for most legs, short enough that hovering early
    # finishers do not drain their packs waiting for the slowest one.
    t_max_s: float = Field(300.0, gt=0)
    fixed_step_s: float = Field(30.0, gt=0)
    micro: bool = True
    features: FeatureConfig = FeatureConfig()
    reward: RewardConfig = RewardConfig()
    masking: MaskingConfig = MaskingConfig()


# (features, mask) -> micro action index: what the trainer plugs in (ε-greedy over its Q).
MicroChooser = Callable[[F32, NDArray[np.bool_]], int]


@dataclass
class MicroTransition:
    obs: F32
    action: int
    reward: float
    discount: float  # γ^τ of the segment
    next_obs: F32
    next_mask: NDArray[np.bool_]
    done: bool


@dataclass
class _PendingMicro:
    obs: F32
    action: int
    t0: float
    energy0_wh: float
    soc0: float
    rho0: float


@dataclass
class StepResult:
    obs: Observation
    rewards: F32  # R_i,K per agent
    duration_s: float  # ΔT_K
    discount: float  # γ^ΔT_K (fixed alignment: γ per step)
    done: bool
    info: dict[str, float] = field(default_factory=dict)


class _EnvWorld(EventSimulator):
    """The event simulator with the env's bookkeeping hooks."""

    def __init__(self, scenario: Scenario, seed: int, env: SmdpEnv) -> None:
        self._env = env
        super().__init__(scenario, _NoPolicy(), seed)
        self.micro = env if env.config.micro else None

    def _terminate(self, task: TaskRT, state: TaskState) -> None:
        if task.state not in TERMINAL_TASK_STATES:
            self._env._task_ended(task, state, self.clock_s)
        super()._terminate(task, state)

    def vehicle_lost(self, v: VehicleRT, t: float) -> None:
        self._env._credit(v.idx, t, -self._env.config.reward.vehicle_lost_penalty)
        super().vehicle_lost(v, t)

    def vehicle_stranded(self, v: VehicleRT, t: float) -> None:
        # Down in the field below the arming floor (PX4's failsafe): lost for the episode, as a crash.
        self._env._credit(v.idx, t, -self._env.config.reward.vehicle_lost_penalty)
        super().vehicle_stranded(v, t)

    def epoch_scheduled(self, t: float) -> None:
        self._env._epoch_scheduled(t)

    def energy_now_wh(self, v: VehicleRT, t: float) -> float:
        if v.step is None or v.status is VehicleStatus.LOST:
            return v.energy_wh
        return v.energy_wh + self._project(v, t)[4]


class _NoPolicy:
    name = "env"

    def reset(self, seed: int) -> None:
        return None

    def decide(self, snapshot: FleetSnapshot) -> dict[str, MacroAction]:
        return {}


class SmdpEnv:
    """One episode at a time of the macro SMDP; see the module docstring."""

    def __init__(self, config: EnvConfig, scenario: Scenario | None = None) -> None:
        self.config = config
        self._fixed_scenario = scenario
        self.micro_chooser: MicroChooser | None = None
        self.micro_transitions: list[MicroTransition] = []
        self._world: _EnvWorld | None = None
        self.n_agents = len(scenario.fleet.vehicles) if scenario is not None else config.n

    # ---- sizes (the env-info contract that sizes the networks) ----

    def info(self) -> dict[str, int]:
        scen = self._scenario(0)
        f = self.config.features
        return {
            "n_agents": len(scen.fleet.vehicles),
            "obs_dim": f.obs_dim,
            "n_actions": f.n_actions,
            "state_dim": state_dim(len(scen.fleet.vehicles), len(scen.stations)),
        }

    def _scenario(self, seed: int) -> Scenario:
        if self._fixed_scenario is not None:
            return self._fixed_scenario
        return generate(self.config.scenario, self.config.n, seed)

    # ---- episode ----

    def reset(self, seed: int) -> Observation:
        scen = self._scenario(seed)
        self.n_agents = len(scen.fleet.vehicles)
        self._world = world = _EnvWorld(scen, seed, self)
        self._rewards = np.zeros(self.n_agents, dtype=np.float64)
        self._t_k = 0.0
        self._tick_due = False
        self._round_deadline = math.inf
        self._instant_t = -1.0
        self._instant_count = 0
        self._pending: dict[int, _PendingMicro] = {}
        self.micro_transitions = []
        self.done = False
        self.end_s = 0.0
        world.start()
        self._epochs = world.epochs()
        if self.config.alignment is Alignment.FIXED:
            world.schedule_epoch(0.0)
        self._obs = self._advance()
        return self._obs

    @property
    def world(self) -> _EnvWorld:
        if self._world is None:
            raise RuntimeError("call reset() first")
        return self._world

    @property
    def time_s(self) -> float:
        return self._t_k

    @property
    def snapshot(self) -> FleetSnapshot:
        return self._snap

    def step(self, slots: IntArray, speeds: dict[int, SpeedLevel] | None = None) -> StepResult:
        """Apply one slot per agent; `speeds` (agent index -> level) sets the airspeed of the
        legs it starts (the flat SMDP's choice; cruise otherwise, or the micro level's when on)."""
        if self.done:
            raise RuntimeError("the episode is over; call reset()")
        world = self.world
        cfg = self.config
        t = self._t_k
        obs = self._obs
        actions = slots_to_actions(slots, obs, world.vehicle_ids, t, cfg.features, speeds)
        askable = [v for v in world.vehicles if obs.free[v.idx]]
        self._energy0 = np.array([world.energy_now_wh(v, t) for v in world.vehicles])
        self._soc0 = np.array([v.soc for v in world.vehicles])
        self._rho0 = np.array([self._rho(v, t) for v in world.vehicles])
        self._rewards = np.zeros(self.n_agents, dtype=np.float64)
        world.decision_epochs += 1
        world.apply_actions(t, askable, actions)
        if cfg.alignment is Alignment.BARRIER:
            self._round_deadline = t + cfg.t_max_s
            world.schedule_epoch(self._round_deadline)
        elif cfg.alignment is Alignment.FIXED:
            world.schedule_epoch(t + cfg.fixed_step_s)
        self._obs = next_obs = self._advance()
        t1 = self._t_k
        duration = t1 - t
        rewards = self._rewards.copy()
        for v in world.vehicles:
            drawn_wh = world.energy_now_wh(v, t1) - self._energy0[v.idx]
            drain_w = drawn_wh * 3600.0 / duration if duration > 0 else 0.0
            rewards[v.idx] += running_cost(
                float(self._soc0[v.idx]),
                float(self._rho0[v.idx]),
                drain_w,
                duration,
                cfg.gamma_per_s,
                cfg.reward,
            )
        discount = cfg.gamma_per_s ** (cfg.fixed_step_s if cfg.alignment is Alignment.FIXED else duration)
        return StepResult(next_obs, rewards.astype(np.float32), duration, discount, self.done)

    def metrics(self) -> EpisodeMetrics:
        if not self.done:
            raise RuntimeError("the episode is not over")
        return self.world.metrics(self.end_s, 0.0)

    def _rho(self, v: VehicleRT, t: float) -> float:
        if v.task < 0:
            return 0.0
        spec = self.world.tasks[v.task].spec
        return min(max((t - spec.release_s) / max(spec.deadline_s - spec.release_s, 1e-6), 0.0), 1.5)

    # ---- the clock ----

    def _accept(self, t: float) -> bool:
        world = self.world
        alive = [v for v in world.vehicles if v.status is not VehicleStatus.LOST]
        align = self.config.alignment
        if align is Alignment.FIXED:
            # A due tick is an epoch even when everyone is busy (all continue): steps stay on the grid.
            if not self._tick_due or not alive:
                return False
        elif not any(v.free for v in alive):
            return False
        elif align is Alignment.BARRIER:
            all_done = all(v.free for v in alive)
            if not (all_done or t >= self._round_deadline - 1e-6):
                return False
        if t == self._instant_t:
            self._instant_count += 1
            if self._instant_count > MAX_EPOCHS_PER_INSTANT:
                return False
        else:
            self._instant_t, self._instant_count = t, 1
        self._tick_due = False
        return True

    def _advance(self) -> Observation:
        world = self.world
        while True:
            try:
                t = next(self._epochs)
            except StopIteration as stop:
                end_s: float = stop.value
                self._finish(end_s)
                break
            if self._accept(t):
                self._t_k = t
                break
        self._snap = world.snapshot(self._t_k)
        return featurize(self._snap, self.config.features)

    def _finish(self, end_s: float) -> None:
        world = self.world
        world.clock_s = end_s
        world.close(end_s)
        for vi in list(self._pending):
            self._close_micro(vi, end_s, 0.0, done=True)
        self.done = True
        self.end_s = end_s
        self._t_k = end_s

    def _epoch_scheduled(self, t: float) -> None:
        if self.config.alignment is Alignment.FIXED:
            self._tick_due = True

    # ---- reward bookkeeping ----

    def _credit(self, agent: int, t: float, amount: float) -> None:
        self._rewards[agent] += amount * self.config.gamma_per_s ** max(t - self._t_k, 0.0)

    def _task_ended(self, task: TaskRT, state: TaskState, t: float) -> None:
        r = self.config.reward
        if state is TaskState.COMPLETED and task.assigned >= 0:
            weight = 1.0 + r.priority_weight * (task.spec.priority - 1)
            self._credit(task.assigned, t, r.task_reward * weight)
        elif state is TaskState.FAILED and task.assigned >= 0:
            self._credit(task.assigned, t, -r.task_failed_penalty)
        elif state in (TaskState.EXPIRED, TaskState.FAILED):
            alive = [v.idx for v in self.world.vehicles if v.status is not VehicleStatus.LOST] or [0]
            for i in alive:
                self._credit(i, t, -r.task_expired_penalty / len(alive))

    # ---- the micro level (the world calls these: SmdpEnv is its MicroHook) ----

    def choose(self, ctx: MicroContext) -> MicroAction:
        cfg = self.config
        feats = micro_features(ctx)
        mask = micro_mask(
            ctx.soc, ctx.rho_time, ctx.on_charge_leg, cfg.masking, cfg.reward, ctx.hovers_on_leg
        )
        self._close_micro(ctx.vehicle, ctx.time_s, 0.0, done=False, next_obs=feats, next_mask=mask)
        if self.micro_chooser is None:
            action = MicroAction.CRUISE if mask[MicroAction.CRUISE] else MicroAction(int(np.argmax(mask)))
        else:
            action = MicroAction(self.micro_chooser(feats, mask))
        v = self.world.vehicles[ctx.vehicle]
        self._pending[ctx.vehicle] = _PendingMicro(
            feats, int(action), ctx.time_s, self.world.energy_now_wh(v, ctx.time_s), ctx.soc, ctx.rho_time
        )
        return action

    def leg_ended(self, vehicle: int, time_s: float, outcome: LegOutcome) -> None:
        r = self.config.reward
        terminal = 0.0
        if outcome is LegOutcome.ARRIVED_TASK:
            v = self.world.vehicles[vehicle]
            if v.task >= 0:
                spec = self.world.tasks[v.task].spec
                on_time = time_s + spec.service_s <= spec.deadline_s
                terminal = r.on_time_arrival_bonus if on_time else -r.late_arrival_penalty
        elif outcome is LegOutcome.LOST:
            terminal = -r.vehicle_lost_penalty
        elif outcome is LegOutcome.DIVERTED:
            terminal = -r.late_arrival_penalty
        self._close_micro(vehicle, time_s, terminal, done=True)

    def _close_micro(
        self,
        vehicle: int,
        t: float,
        terminal: float,
        done: bool,
        next_obs: F32 | None = None,
        next_mask: NDArray[np.bool_] | None = None,
    ) -> None:
        pending = self._pending.pop(vehicle, None)
        if pending is None:
            return
        cfg = self.config
        v = self.world.vehicles[vehicle]
        tau = max(t - pending.t0, 0.0)
        drawn = self.world.energy_now_wh(v, t) - pending.energy0_wh
        drain_w = drawn * 3600.0 / tau if tau > 0 else 0.0
        g = cfg.gamma_per_s**tau
        reward = (
            running_cost(pending.soc0, pending.rho0, drain_w, tau, cfg.gamma_per_s, cfg.reward) + g * terminal
        )
        self.micro_transitions.append(
            MicroTransition(
                pending.obs,
                pending.action,
                reward,
                g,
                next_obs if next_obs is not None else np.zeros_like(pending.obs),
                next_mask if next_mask is not None else np.ones(len(MicroAction), dtype=np.bool_),
                done,
            )
        )
