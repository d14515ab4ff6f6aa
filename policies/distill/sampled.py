"""The distilled allocator as a stochastic policy, and the team's reward as it flies: what
the fine-tuning by the SMDP objective (`finetune.py`) collects.

**The pick rule as a distribution.** `DistilledPolicy.choose` compares, at each pick step,
the log-mass of the alive "no task" entries plus the stop margin (log S + m) with the
log-mass of the alive (vehicle, task) entries (log P), stops when the first weighs as much,
else takes the top pair. `SampledPolicy` draws the same decisions instead: stop with
probability σ(z), z = log S + m − log P, else a pair from the softmax over the alive pairs.
Its mode is the pick rule (σ(z) ≥ ½ exactly when the rule stops; the top pair is the
softmax's mode), so the greedy policy flown after training is the structure trained, and
log π(joint action) is the sum over the steps (`step_log_prob`).

**The reward** (`RewardClock`): the paper's team reward, read off the simulator's records at
every epoch: +1 per task completed, −1 per task failed on a constraint, −0.5 per task
expired, −10 per vehicle lost (stranded included), and the energy term of r_lower: each
vehicle's chemical energy drawn since the last epoch, at 0.01 per 400 W for 10 s
(0.009 per Wh), times Table A1's ω_e(E_ratio) at its charge then. The time term of
r_lower (ω_t per control period in flight) is left out: the allocator's effect on time is
already in the tasks it completes before their deadlines, and an episode's return should
not reward a fleet for idling on the ground (decided for issue #25; docs/training.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from policies.distill.candidates import FlatCandidates
from policies.distill.policy import DistilledPolicy
from policies.interface import FleetSnapshot, MacroAction, VehicleStatus
from policies.reward import RewardConfig, omega_energy
from policies.sim.records import TaskState

# 0.01 per control period of 10 s at the 400 W reference: per Wh drawn.
ENERGY_COST_PER_WH = 0.01 * 3600.0 / (400.0 * 10.0)


@dataclass
class EpochRecord:
    """One sampled epoch: the flat candidate list's features, rows and cols, and each pick
    step's alive entries with what was drawn (an entry index, or −1 for stop)."""

    time_s: float
    features: NDArray[np.float32]  # (entries, N_FEATURES), raw (the net normalises)
    rows: NDArray[np.int16]
    cols: NDArray[np.int16]  # −1: "no task"
    alive: list[NDArray[np.bool_]]  # per step
    drawn: list[int]  # per step: entry index, or −1 (stop)


@dataclass
class RewardClock:
    """The team reward accrued between epochs, as (time, reward) events (`module docstring`)."""

    config: RewardConfig = field(default_factory=RewardConfig)
    events: list[tuple[float, float]] = field(default_factory=list)
    _energy_wh: list[float] = field(default_factory=list)
    _counts: tuple[int, int, int, int] = (0, 0, 0, 0)

    def read(self, world: Any, time_s: float) -> None:
        """Add the reward accrued since the last reading, at `time_s`."""
        vehicles = world.vehicles
        if not self._energy_wh:
            self._energy_wh = [0.0] * len(vehicles)
        energy_cost = 0.0
        for i, v in enumerate(vehicles):
            drawn = float(v.energy_wh) - self._energy_wh[i]
            if drawn > 0.0:
                energy_cost += drawn * omega_energy(max(float(v.soc), 0.0), self.config)
            self._energy_wh[i] = float(v.energy_wh)
        done = failed = expired = 0
        for task in world.tasks:
            state = task.state
            done += state is TaskState.COMPLETED
            failed += state is TaskState.FAILED
            expired += state is TaskState.EXPIRED
        lost = sum(1 for v in vehicles if v.status is VehicleStatus.LOST or v.stranded)
        c0 = self._counts
        cfg = self.config
        reward = (
            cfg.task_reward * (done - c0[0])
            - cfg.task_failed_penalty * (failed - c0[1])
            - cfg.task_expired_penalty * (expired - c0[2])
            - cfg.vehicle_lost_penalty * (lost - c0[3])
            - ENERGY_COST_PER_WH * energy_cost
        )
        self._counts = (done, failed, expired, lost)
        if reward != 0.0:
            self.events.append((time_s, reward))


def returns_to_go(
    events: list[tuple[float, float]], times_s: NDArray[np.float64], gamma_per_s: float
) -> NDArray[np.float64]:
    """G(t) = Σ_{t_e ≥ t} γ^(t_e − t) r_e at each of `times_s`: the SMDP return from an epoch,
    discounted over the time each macro-action takes (γ^τ compounded)."""
    if not events:
        return np.zeros(len(times_s))
    t_e = np.array([t for t, _ in events])
    r_e = np.array([r for _, r in events])
    dt = t_e[None, :] - np.asarray(times_s)[:, None]
    weight = np.where(dt >= 0.0, np.power(gamma_per_s, np.maximum(dt, 0.0)), 0.0)
    return np.asarray(weight @ r_e, dtype=np.float64)


def _log_sum_exp(x: NDArray[np.float64]) -> float:
    top = float(np.max(x))
    return top + math.log(float(np.sum(np.exp(x - top))))


def _sigmoid(z: float) -> float:
    if z >= 0.0:
        return 1.0 / (1.0 + math.exp(-z))
    ez = math.exp(z)
    return ez / (1.0 + ez)


class SampledPolicy(DistilledPolicy):
    """`DistilledPolicy` whose pick rule draws its decisions (module docstring) and records
    them, and whose every epoch reads the team reward off the world it flies in.

    Set `world` to the simulator before the episode runs; `rng` draws the decisions. Three
    ways to fly: `explore=True` draws at every epoch with a choice (the paired estimator);
    `explore=False` picks as `DistilledPolicy` does and records only the reward (validation,
    and the reference run of the branch estimator); `deviate_at=k` picks as the rule does
    except at the k-th epoch with a choice, where it draws a joint action other than the
    rule's (redrawn up to `DEVIATION_TRIES` times, then as often at `DEVIATION_TEMPERATURE`:
    a policy imitation made sure of itself rarely strays; none found: the rule's, no record)
    — a branch off the greedy trajectory (`finetune.py`)."""

    DEVIATION_TRIES = 64
    DEVIATION_TEMPERATURE = 3.0

    def __init__(
        self,
        *args: Any,
        rng: np.random.Generator,
        explore: bool = True,
        deviate_at: int | None = None,
        **kwargs: Any,
    ) -> None:
        self.rng = rng
        self.explore = explore
        self.deviate_at = deviate_at
        self.world: Any = None
        self.records: list[EpochRecord] = []
        self.clock = RewardClock()
        self.choice_times_s: list[float] = []
        self.rule_record: EpochRecord | None = None  # with `deviate_at`: the rule's action there
        self._time_s = 0.0
        super().__init__(*args, **kwargs)

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self.records = []
        self.clock = RewardClock()
        self.choice_times_s = []
        self.rule_record = None

    def decide(self, snapshot: FleetSnapshot) -> dict[str, MacroAction]:
        self._time_s = float(snapshot.time_s)
        if self.world is not None:
            self.clock.read(self.world, self._time_s)
        return dict(super().decide(snapshot))

    def choose(self, flat: FlatCandidates) -> list[tuple[int, int, bool]]:
        if not bool((flat.cols >= 0).any()):
            return super().choose(flat)  # nothing to choose: no record, not counted
        k = len(self.choice_times_s)
        self.choice_times_s.append(self._time_s)
        if self.deviate_at is not None:
            return self._deviate(flat) if k == self.deviate_at else super().choose(flat)
        if not self.explore:
            return super().choose(flat)
        picks, record = self._draw(flat)
        self.records.append(record)
        return picks

    def _deviate(self, flat: FlatCandidates) -> list[tuple[int, int, bool]]:
        rule = super().choose(flat)
        chosen = {(r, c) for r, c, _ in rule}
        self.rule_record = self._rule_record(flat, rule)
        for attempt in range(2 * self.DEVIATION_TRIES):
            temperature = 1.0 if attempt < self.DEVIATION_TRIES else self.DEVIATION_TEMPERATURE
            picks, record = self._draw(flat, temperature)
            if {(r, c) for r, c, _ in picks} != chosen:
                self.records.append(record)
                return picks
        return rule

    def _rule_record(self, flat: FlatCandidates, rule: list[tuple[int, int, bool]]) -> EpochRecord:
        """The pick rule's own joint action at this epoch as a record: its picks in order, then
        stop while a pair is left (the label of a state where no deviation did better)."""
        rows, cols = flat.rows, flat.cols
        alive = np.ones(len(rows), dtype=np.bool_)
        alive_steps: list[NDArray[np.bool_]] = []
        drawn: list[int] = []
        for row, col, _ in rule:
            alive_steps.append(alive.copy())
            drawn.append(int(np.flatnonzero((rows == row) & (cols == col))[0]))
            alive &= (rows != row) & (cols != col)
        if (alive & (cols >= 0)).any():
            alive_steps.append(alive.copy())
            drawn.append(-1)
        return EpochRecord(
            self._time_s, flat.features.astype(np.float32), rows.astype(np.int16), cols.astype(np.int16),
            alive_steps, drawn,
        )  # fmt: skip

    def _draw(
        self, flat: FlatCandidates, temperature: float = 1.0
    ) -> tuple[list[tuple[int, int, bool]], EpochRecord]:
        """One joint action drawn step by step, at `temperature` (1: the policy itself; the
        stop margin divided alike), and its record."""
        score, fast = self.logits(flat)
        score = score.astype(np.float64) / temperature
        margin = self.stop_margin / temperature
        rows, cols = flat.rows, flat.cols
        alive = np.ones(len(score), dtype=np.bool_)
        alive_steps: list[NDArray[np.bool_]] = []
        drawn: list[int] = []
        picks: list[tuple[int, int, bool]] = []
        while True:
            pairs = alive & (cols >= 0)
            if not pairs.any():
                break
            stops = alive & (cols < 0)
            log_p = _log_sum_exp(score[pairs])
            z = _log_sum_exp(score[stops]) + margin - log_p
            alive_steps.append(alive.copy())
            if self.rng.random() < _sigmoid(z):
                drawn.append(-1)
                break
            idx = np.flatnonzero(pairs)
            p = np.exp(score[idx] - log_p)
            e = int(idx[min(int(np.searchsorted(np.cumsum(p), self.rng.random() * p.sum())), idx.size - 1)])
            drawn.append(e)
            picks.append((int(rows[e]), int(cols[e]), bool(fast[e] > 0.0)))
            alive &= (rows != rows[e]) & (cols != cols[e])
        record = EpochRecord(
            self._time_s, flat.features.astype(np.float32), rows.astype(np.int16), cols.astype(np.int16),
            alive_steps, drawn,
        )  # fmt: skip
        return picks, record
