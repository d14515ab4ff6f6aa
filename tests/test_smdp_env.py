"""The macro SMDP environment: decision epochs per alignment, discounts, the conflict rule,
availability of chosen slots, terminal rewards, and fidelity to the event simulator."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mock_vehicle.scenarios import generate
from mock_vehicle.scenarios.model import (
    Area,
    Fleet,
    Scenario,
    Station,
    Task,
    VehicleConfig,
    VehicleSpec,
    Wind,
)
from policies.decode import actions_to_slots, select_slots
from policies.envs.smdp import MAX_EPOCHS_PER_INSTANT, Alignment, EnvConfig, SmdpEnv, StepResult
from policies.greedy import GreedyPolicy
from policies.interface import VehicleStatus
from policies.observation import FeatureConfig, Observation
from policies.reward import RewardConfig
from policies.sim.event_sim import EventSimulator
from policies.sim.world import TaskState

MAX_STEPS = 3000

OnStep = Callable[[SmdpEnv, float, StepResult, Observation], None]
SEEDS = (3, 17, 29)


def _alive(env: SmdpEnv) -> list[int]:
    return [v.idx for v in env.world.vehicles if v.status is not VehicleStatus.LOST]


def _check_world_assignment(env: SmdpEnv) -> None:
    """One task never goes to two vehicles, and the task and vehicle records agree."""
    world = env.world
    held = [world.tasks[v.task].spec.id for v in world.vehicles if v.task >= 0]
    assert len(held) == len(set(held)), f"a task held by two vehicles at t={env.time_s}: {held}"
    for task in world.tasks:
        if task.state is TaskState.ASSIGNED:
            assert task.assigned >= 0
            assert world.vehicles[task.assigned].task == task.idx
    for v in world.vehicles:
        if v.task >= 0:
            assert world.tasks[v.task].assigned == v.idx


def _check_slots(slots: np.ndarray, obs: Observation, cfg: FeatureConfig) -> None:
    n = len(slots)
    chosen_tasks = []
    for i in range(n):
        s = int(slots[i])
        if not obs.free[i]:
            assert s == cfg.continue_action
            # Busy (or lost) agents have exactly one available action: continue.
            assert obs.avail[i].tolist() == [a == cfg.continue_action for a in range(cfg.n_actions)]
            continue
        assert obs.avail[i, s], f"agent {i} chose unavailable slot {s}"
        assert s != cfg.continue_action
        assert not obs.avail[i, cfg.continue_action]
        if s < cfg.k_tasks:
            tid = obs.task_slots[i][s]
            assert tid is not None
            chosen_tasks.append(tid)
    assert len(chosen_tasks) == len(set(chosen_tasks)), f"one task for two agents: {chosen_tasks}"


def _rollout(
    cfg: EnvConfig, seed: int, epsilon: float = 1.0, on_step: OnStep | None = None
) -> tuple[SmdpEnv, int]:
    env = SmdpEnv(cfg)
    obs = env.reset(seed)
    rng = np.random.default_rng([seed, 99])
    fcfg = cfg.features
    steps = 0
    while not env.done:
        q = rng.standard_normal(obs.avail.shape).astype(np.float32)
        slots = select_slots(q, obs, fcfg, epsilon, rng)
        _check_slots(slots, obs, fcfg)
        t0 = env.time_s
        res = env.step(slots)
        _check_world_assignment(env)
        if on_step is not None:
            on_step(env, t0, res, obs)
        obs = res.obs
        steps += 1
        assert steps < MAX_STEPS, "the episode does not end"
    return env, steps


# ---------------------------------------------------------------- rollouts per alignment


@pytest.mark.parametrize("alignment", list(Alignment))
@pytest.mark.parametrize("scenario", ["baseline", "multi_constraint"])
def test_random_rollouts_end_and_never_double_assign(alignment: Alignment, scenario: str) -> None:
    for seed in SEEDS:
        cfg = EnvConfig(scenario=scenario, n=4, alignment=alignment)
        env, steps = _rollout(cfg, seed)
        assert env.done
        assert steps > 0
        m = env.metrics()
        assert m.tasks_completed + m.tasks_failed + m.tasks_expired == m.tasks_total
        assert env.world.all_tasks_terminal


@pytest.mark.parametrize("alignment", [Alignment.ASYNC, Alignment.BARRIER])
def test_discount_is_gamma_to_the_duration(alignment: Alignment) -> None:
    gamma = 0.995
    cfg = EnvConfig(scenario="baseline", n=3, alignment=alignment, gamma_per_s=gamma)
    seen: list[tuple[float, float]] = []

    def on_step(env: SmdpEnv, t0: float, res: StepResult, obs: Observation) -> None:
        assert res.duration_s == pytest.approx(env.time_s - t0, abs=1e-9)
        assert res.duration_s >= 0.0
        assert res.discount == pytest.approx(gamma**res.duration_s, rel=1e-12)
        seen.append((res.duration_s, res.discount))

    _rollout(cfg, 5, on_step=on_step)
    assert any(d > 1.0 for d, _ in seen)  # the check ran on real durations, not only zeros


def test_barrier_epochs_wait_for_every_vehicle_or_t_max() -> None:
    kinds = {60.0: {"all_free": 0, "t_max": 0}, 300.0: {"all_free": 0, "t_max": 0}}
    for t_max, count in kinds.items():
        cfg = EnvConfig(scenario="multi_constraint", n=4, alignment=Alignment.BARRIER, t_max_s=t_max)

        def on_step(
            env: SmdpEnv,
            t0: float,
            res: StepResult,
            obs: Observation,
            t_max: float = t_max,
            count: dict[str, int] = count,
        ) -> None:
            if env.done:
                return
            alive = _alive(env)
            all_free = all(env.world.vehicles[i].free for i in alive)
            timed_out = env.time_s >= t0 + t_max - 1e-6
            assert (
                all_free or timed_out
            ), f"barrier epoch at t={env.time_s} with busy vehicles, {env.time_s - t0:.1f} s into the round"
            count["all_free" if all_free else "t_max"] += 1

        for seed in SEEDS:
            env = SmdpEnv(cfg)
            obs = env.reset(seed)
            assert obs.free[_alive(env)].all()  # the first round starts with everyone free
            _rollout(cfg, seed, on_step=on_step)
    # Both ways a round ends were exercised.
    assert kinds[300.0]["all_free"] > 0
    assert kinds[60.0]["t_max"] > 0


def test_fixed_epochs_on_the_grid_and_constant_discount() -> None:
    gamma, step = 0.998, 30.0
    cfg = EnvConfig(scenario="baseline", n=4, alignment=Alignment.FIXED, gamma_per_s=gamma, fixed_step_s=step)
    off_grid: list[tuple[float, float]] = []

    def on_step(env: SmdpEnv, t0: float, res: StepResult, obs: Observation) -> None:
        assert res.discount == pytest.approx(gamma**step, rel=1e-12)
        if not env.done:
            k = env.time_s / step
            if abs(k - round(k)) > 1e-6 or res.duration_s != pytest.approx(step, abs=1e-6):
                off_grid.append((env.time_s, res.duration_s))

    for seed in SEEDS:
        _rollout(cfg, seed, on_step=on_step)
    assert not off_grid, f"fixed-step epochs off the {step:.0f} s grid (time, ΔT): {off_grid[:6]}"


def test_async_epochs_whenever_a_vehicle_is_free(monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = EnvConfig(scenario="multi_constraint", n=4, alignment=Alignment.ASYNC)
    for seed in SEEDS:
        env = SmdpEnv(cfg)
        log: list[tuple[float, bool, bool, int]] = []
        accept = env._accept

        def spy(
            t: float,
            env: SmdpEnv = env,
            accept: Callable[[float], bool] = accept,
            log: list[tuple[float, bool, bool, int]] = log,
        ) -> bool:
            any_free = any(env.world.vehicles[i].free for i in _alive(env))
            ok = accept(t)
            log.append((t, ok, any_free, env._instant_count))
            return ok

        monkeypatch.setattr(env, "_accept", spy)
        obs = env.reset(seed)
        rng = np.random.default_rng(seed)
        while not env.done:
            assert obs.free.any()
            q = rng.standard_normal(obs.avail.shape).astype(np.float32)
            obs = env.step(select_slots(q, obs, cfg.features, 1.0, rng)).obs
        assert log
        for t, ok, any_free, count in log:
            if count <= MAX_EPOCHS_PER_INSTANT:
                assert ok == any_free, f"t={t}: accepted={ok} with a free vehicle={any_free}"


# ---------------------------------------------------------------- select_slots on real observations


@functools.cache
def _observations() -> tuple[tuple[Observation, ...], FeatureConfig]:
    cfg = EnvConfig(scenario="multi_constraint", n=5, alignment=Alignment.ASYNC)
    collected: list[Observation] = []
    for seed in (1, 2):
        env = SmdpEnv(cfg)
        obs = env.reset(seed)
        rng = np.random.default_rng(seed)
        while not env.done:
            collected.append(obs)
            q = rng.standard_normal(obs.avail.shape).astype(np.float32)
            obs = env.step(select_slots(q, obs, cfg.features, 0.5, rng)).obs
    return tuple(collected), cfg.features


def test_collected_observations_have_conflicts_and_masked_slots() -> None:
    observations, fcfg = _observations()
    shared = masked = 0
    for obs in observations:
        free = np.flatnonzero(obs.free)
        ids = [t for i in free for t in obs.task_slots[i] if t is not None]
        shared += len(ids) != len(set(ids))
        for i in free:
            masked += any(t is not None and not obs.avail[i, s] for s, t in enumerate(obs.task_slots[i]))
    # The property test below meets both situations.
    assert shared > 0
    assert masked > 0


@given(
    index=st.integers(0, 10_000),
    epsilon=st.sampled_from([0.0, 0.0, 0.3, 1.0]) | st.floats(0.0, 1.0),
    seed=st.integers(0, 2**31),
    scale=st.sampled_from([1e-3, 1.0, 1e3]),
)
@settings(max_examples=300, deadline=None)
def test_select_slots_never_chooses_a_masked_action(
    index: int, epsilon: float, seed: int, scale: float
) -> None:
    observations, fcfg = _observations()
    obs = observations[index % len(observations)]
    rng = np.random.default_rng(seed)
    q = (rng.standard_normal(obs.avail.shape) * scale).astype(np.float32)
    slots = select_slots(q, obs, fcfg, epsilon, rng)
    _check_slots(slots, obs, fcfg)
    if epsilon == 0.0:
        # Greedy: each agent's choice is its best slot not taken by an agent served before it.
        best = np.where(obs.avail, q, -np.inf).max(axis=1)
        taken: set[str] = set()
        for i in np.argsort(-best, kind="stable"):
            if not obs.free[i]:
                continue
            row = obs.avail[i].copy()
            for s, tid in enumerate(obs.task_slots[i]):
                if tid is not None and tid in taken:
                    row[s] = False
            row[fcfg.continue_action] = False
            assert q[i, slots[i]] == np.where(row, q[i], -np.inf).max()
            if slots[i] < fcfg.k_tasks:
                taken.add(obs.task_slots[i][slots[i]])


# ---------------------------------------------------------------- rewards


def _one_task_scenario(priority: int) -> Scenario:
    return Scenario(
        name="one_task",
        area=Area(width_m=4000.0, height_m=4000.0),
        fleet=Fleet(
            spec=VehicleSpec(battery_capacity_wh=100.0),
            vehicles=[VehicleConfig(id="uav0", east_m=2000.0, north_m=2000.0)],
        ),
        stations=[Station(id="depot", east_m=2000.0, north_m=2000.0)],
        wind=Wind(),
        tasks=[
            Task(
                id="t0",
                east_m=2800.0,
                north_m=2000.0,
                release_s=5.0,
                deadline_s=2000.0,
                service_s=30.0,
                priority=priority,
            )
        ],
        horizon_s=3000.0,
    )


def _play_serve(env: SmdpEnv) -> list[tuple[float, float, bool]]:
    """Hold until the task is offered, serve it, then hold: (start time, reward, done) per step."""
    obs = env.reset(0)
    fcfg = env.config.features
    out = []
    while not env.done:
        slots = np.full(env.n_agents, fcfg.continue_action)
        if obs.free[0]:
            slots[0] = 0 if obs.avail[0, 0] else fcfg.hold_action
        t0 = env.time_s
        res = env.step(slots)
        out.append((t0, float(res.rewards[0]), res.done))
        obs = res.obs
    return out


@pytest.mark.parametrize("micro", [True, False])
def test_completed_task_pays_its_vehicle(micro: bool) -> None:
    gamma, priority = 0.999, 3
    scen = _one_task_scenario(priority)
    paid = SmdpEnv(EnvConfig(micro=micro, gamma_per_s=gamma), scenario=scen)
    unpaid = SmdpEnv(
        EnvConfig(micro=micro, gamma_per_s=gamma, reward=RewardConfig(task_reward=0.0)), scenario=scen
    )
    a, b = _play_serve(paid), _play_serve(unpaid)
    assert paid.metrics().tasks_completed == 1
    assert [(t, d) for t, _, d in a] == [(t, d) for t, _, d in b]  # the reward does not change dynamics
    t_done = paid.world.vehicles[0].last_done_s
    assert t_done > 0.0
    diffs = [(t0, ra - rb) for (t0, ra, _), (_, rb, _) in zip(a, b, strict=True)]
    credited = [(t0, d) for t0, d in diffs if abs(d) > 1e-9]
    assert len(credited) == 1, diffs
    t0, d = credited[0]
    assert t0 <= t_done
    # task_reward · (1 + priority_weight · (priority − 1)), discounted from completion to the step start.
    weight = 1.0 + RewardConfig().priority_weight * (priority - 1)
    assert d == pytest.approx(weight * gamma ** (t_done - t0), rel=1e-5)
    paying_step = next(r for (s, r, _) in a if s == t0)
    assert paying_step > 0.0
    # Every other step only costs (running costs are negative).
    assert all(r <= 0.0 for s, r, _ in b)


# ---------------------------------------------------------------- fidelity to the simulator


def _greedy_through_env(scenario: str, n: int, seed: int, micro: bool) -> float:
    env = SmdpEnv(EnvConfig(scenario=scenario, n=n, micro=micro, alignment=Alignment.ASYNC))
    obs = env.reset(seed)
    greedy = GreedyPolicy()
    while not env.done:
        acts = dict(greedy.decide(env.snapshot))
        obs = env.step(actions_to_slots(acts, obs, env.world.vehicle_ids, env.config.features)).obs
    return env.metrics().completion_rate


def test_greedy_through_the_env_matches_the_event_simulator() -> None:
    """Tolerances: without the micro level the env replays the simulator's greedy episode
    (per seed within one task of 4·N, mean within 0.02); with it (legs cut at checkpoints,
    cruise at each, so gusts are drawn per segment) the mean over seeds stays within 0.1."""
    scenario, n, seeds = "temporal", 4, range(100, 104)
    sim, flat, micro = [], [], []
    for seed in seeds:
        sim.append(EventSimulator(generate(scenario, n, seed), GreedyPolicy(), seed).run().completion_rate)
        flat.append(_greedy_through_env(scenario, n, seed, micro=False))
        micro.append(_greedy_through_env(scenario, n, seed, micro=True))
    one_task = 1.0 / (4 * n)
    assert all(abs(a - b) <= one_task + 1e-9 for a, b in zip(sim, flat, strict=True)), (sim, flat)
    assert abs(np.mean(sim) - np.mean(flat)) <= 0.02
    assert abs(np.mean(sim) - np.mean(micro)) <= 0.1, (sim, micro)
    assert min(sim) < 1.0  # temporal binds: the comparison is not trivially 1 == 1


def test_info_sizes_the_networks() -> None:
    env = SmdpEnv(EnvConfig(scenario="baseline", n=3))
    info = env.info()
    obs = env.reset(1)
    assert info["n_agents"] == 3 == obs.obs.shape[0]
    assert info["obs_dim"] == obs.obs.shape[1]
    assert info["n_actions"] == obs.avail.shape[1]
    assert info["state_dim"] == obs.state.shape[0]
    assert math.isfinite(float(obs.obs.sum()))


def test_priority_weight_scales_the_task_reward() -> None:
    gamma, priority = 0.999, 3
    scen = _one_task_scenario(priority)
    flat = SmdpEnv(EnvConfig(micro=False, gamma_per_s=gamma), scenario=scen)
    weighted = SmdpEnv(
        EnvConfig(micro=False, gamma_per_s=gamma, reward=RewardConfig(priority_weight=0.5)), scenario=scen
    )
    total_flat = sum(r for _, r, _ in _play_serve(flat))
    total_weighted = sum(r for _, r, _ in _play_serve(weighted))
    t_done = flat.world.vehicles[0].last_done_s
    assert flat.metrics().tasks_completed == weighted.metrics().tasks_completed == 1
    # 1 + 0.5 · (3 − 1) = 2 instead of 1: one extra task reward, discounted to its step's start,
    # so between γ^t_done (a step starting at 0) and 1 (a step starting at completion).
    extra = total_weighted - total_flat
    assert gamma**t_done - 1e-9 <= extra <= 1.0 + 1e-9
