"""The fine-tuning of the distilled allocator by the SMDP objective: the pick rule as a
distribution (its mode is the rule; the log-probabilities the update uses are the ones it
draws with), the reward clock, the returns-to-go, the paired baseline, and a smoke run of
the experiment script."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from policies.distill.candidates import N_FEATURES, FlatCandidates
from policies.distill.finetune import FinetuneConfig, Rollout, _batch, _log_probs, _Torch, paired_advantages
from policies.distill.model import AllocatorNet, Mlp, load
from policies.distill.policy import DistilledPolicy
from policies.distill.sampled import (
    ENERGY_COST_PER_WH,
    EpochRecord,
    RewardClock,
    SampledPolicy,
    returns_to_go,
)
from policies.sim.records import TaskState

SHIPPED = Path(__file__).resolve().parents[1] / "policies" / "pretrained" / "distilled"


def small_net(seed: int) -> AllocatorNet:
    rng = np.random.default_rng(seed)
    score = Mlp(
        (rng.normal(size=(N_FEATURES, 8)), rng.normal(size=(8, 1))), (rng.normal(size=8), np.zeros(1))
    )
    fast = Mlp((rng.normal(size=(N_FEATURES, 1)),), (np.zeros(1),))
    return AllocatorNet(score, fast, np.zeros(N_FEATURES), np.ones(N_FEATURES))


def flat_list(seed: int, vehicles: int = 2, tasks: int = 3) -> FlatCandidates:
    """Every (vehicle, task) pair, then one "no task" entry per vehicle, random features."""
    rng = np.random.default_rng(seed)
    rows = [r for r in range(vehicles) for _ in range(tasks)] + list(range(vehicles))
    cols = [c for _ in range(vehicles) for c in range(tasks)] + [-1] * vehicles
    feats = rng.normal(size=(len(rows), N_FEATURES))
    return FlatCandidates(feats, np.array(rows, dtype=np.int64), np.array(cols, dtype=np.int64))


def test_without_exploring_it_picks_as_the_pick_rule() -> None:
    net = small_net(0)
    for s in range(20):
        flat = flat_list(s)
        ref = DistilledPolicy(net, stop_margin=-1.0).choose(flat)
        got = SampledPolicy(net, rng=np.random.default_rng(0), explore=False, stop_margin=-1.0).choose(flat)
        assert got == ref


def test_the_rules_decisions_are_the_distributions_modes() -> None:
    """Each step of the rule's picks is the draw of highest probability at that step."""
    net = small_net(1)
    for s in range(20):
        flat = flat_list(s, vehicles=3, tasks=3)
        policy = DistilledPolicy(net, stop_margin=0.5)
        score, _ = policy.logits(flat)
        alive = np.ones(len(score), dtype=bool)
        for row, col, _ in policy.choose(flat):
            pairs, stops = alive & (flat.cols >= 0), alive & (flat.cols < 0)
            z = math.log(np.exp(score[stops]).sum()) + 0.5 - math.log(np.exp(score[pairs]).sum())
            assert z < 0.0  # continuing is at least as likely as stopping
            top = int(np.flatnonzero(pairs)[np.argmax(score[pairs])])
            assert (int(flat.rows[top]), int(flat.cols[top])) == (row, col)
            alive &= (flat.rows != row) & (flat.cols != col)


def test_the_update_scores_a_draw_with_the_probability_it_was_drawn_with() -> None:
    """Empirical frequencies of the joint actions over many draws match exp(log π) from the
    torch computation the update uses."""
    net = small_net(2)
    flat = flat_list(3, vehicles=2, tasks=2)
    policy = SampledPolicy(net, rng=np.random.default_rng(7), stop_margin=0.3)
    draws = 6000
    for _ in range(draws):
        policy.choose(flat)
    records = policy.records
    assert len(records) == draws
    counts = Counter(tuple(r.drawn) for r in records)
    firsts: dict[tuple[int, ...], EpochRecord] = {}
    for r in records:
        firsts.setdefault(tuple(r.drawn), r)
    model = _Torch(net, 0.3, FinetuneConfig())
    distinct = list(firsts.values())
    probs = np.exp(_log_probs(model.score, model.margin, model, _batch(distinct)).detach().numpy())
    assert probs.sum() == pytest.approx(1.0, abs=1e-4)  # every joint action was seen
    for r, p in zip(distinct, probs, strict=True):
        freq = counts[tuple(r.drawn)] / draws
        assert freq == pytest.approx(p, abs=4 * math.sqrt(p * (1 - p) / draws) + 1e-3)


def test_returns_to_go_discount_by_the_time_to_each_reward() -> None:
    events = [(10.0, 1.0), (110.0, -0.5)]
    g = returns_to_go(events, np.array([0.0, 10.0, 50.0, 200.0]), 0.99)
    assert g[0] == pytest.approx(0.99**10 - 0.5 * 0.99**110)
    assert g[1] == pytest.approx(1.0 - 0.5 * 0.99**100)
    assert g[2] == pytest.approx(-0.5 * 0.99**60)
    assert g[3] == 0.0


def test_the_paired_baseline_is_the_other_rollouts_mean() -> None:
    def rollout(reward: float) -> Rollout:
        rec = EpochRecord(0.0, np.zeros((1, N_FEATURES), np.float32), np.zeros(1, np.int16),
                          np.zeros(1, np.int16), [], [])  # fmt: skip
        return Rollout([rec], events=[(0.0, reward)])

    group = [rollout(1.0), rollout(2.0), rollout(6.0)]
    paired_advantages(group, 1.0)
    assert [float(ro.advantages[0]) for ro in group] == pytest.approx([1 - 4, 2 - 3.5, 6 - 1.5])


class _Task:
    def __init__(self, state: TaskState) -> None:
        self.state = state


class _Vehicle:
    def __init__(self, energy_wh: float, soc: float) -> None:
        from policies.interface import VehicleStatus

        self.energy_wh, self.soc, self.status, self.stranded = energy_wh, soc, VehicleStatus.LANDED, False


class _World:
    def __init__(self) -> None:
        self.tasks = [_Task(TaskState.OPEN) for _ in range(3)]
        self.vehicles = [_Vehicle(0.0, 1.0)]


def test_the_reward_clock_counts_tasks_losses_and_energy_as_the_paper_weighs_them() -> None:
    world, clock = _World(), RewardClock()
    clock.read(world, 0.0)
    assert clock.events == []
    world.tasks[0].state, world.tasks[1].state = TaskState.COMPLETED, TaskState.EXPIRED
    world.vehicles[0].energy_wh, world.vehicles[0].soc = 10.0, 0.0  # ω_e at an empty battery: 10
    clock.read(world, 50.0)
    ((t, reward),) = clock.events
    assert t == 50.0
    assert reward == pytest.approx(1.0 - 0.5 - 10 * 10.0 * ENERGY_COST_PER_WH)
    world.vehicles[0].stranded = True
    world.tasks[2].state = TaskState.FAILED
    clock.read(world, 60.0)
    assert clock.events[-1][0] == 60.0
    assert clock.events[-1][1] == pytest.approx(-10.0 - 1.0)
    assert pytest.approx(0.009) == ENERGY_COST_PER_WH


def test_a_quick_finetune_run_writes_a_checkpoint_the_policy_loads(tmp_path: Path) -> None:
    from experiments.train_finetune import main

    out = tmp_path / "ft"
    assert main(["--quick", "--start", str(SHIPPED), "--out", str(out)]) == 0
    net, manifest = load(out)
    assert manifest["finetune"]["iterations_run"] == 2
    assert manifest["defer_s"] == 600.0
    assert manifest["last_call_s"] == 30.0
    rows = (out / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 3  # header, the start, two iterations
    from policies.registry import load as load_policy

    policy = load_policy(f"distilled:checkpoint={out}")
    assert isinstance(policy, DistilledPolicy)
    assert policy.stop_margin == pytest.approx(float(manifest["stop_margin"]))


def test_validation_seeds_may_not_be_test_seeds() -> None:
    with pytest.raises(ValueError, match="test seeds"):
        FinetuneConfig(val_seeds=(2000,))


def test_a_branch_shares_the_greedy_runs_past_and_deviates_once() -> None:
    """The branch estimator's premise: a run that deviates at its k-th epoch with a choice is
    the greedy run up to that moment, and differs in the joint action taken there."""
    from policies.distill.finetune import branch_advantage, play

    config = FinetuneConfig(start=str(SHIPPED))
    net, manifest = load(SHIPPED)
    margin = float(manifest["stop_margin"])
    ref = play(config, net, margin, "temporal", 5, 1001, None)
    assert ref.records == []
    assert len(ref.choice_times_s) > 5
    never = play(config, net, margin, "temporal", 5, 1001, 9, deviate_at=len(ref.choice_times_s) + 3)
    assert never.events == ref.events  # no deviation: the greedy episode again
    k = len(ref.choice_times_s) // 2
    branch = play(config, net, margin, "temporal", 5, 1001, 9, deviate_at=k)
    assert len(branch.records) == 1
    t_k = branch.records[0].time_s
    assert t_k == ref.choice_times_s[k]
    assert branch.choice_times_s[: k + 1] == ref.choice_times_s[: k + 1]
    assert [e for e in branch.events if e[0] <= t_k] == [e for e in ref.events if e[0] <= t_k]
    assert branch.events != ref.events  # what followed the deviation differs
    assert math.isfinite(branch_advantage(ref, branch, 0.999))


def test_an_update_moves_the_policy_towards_better_draws_and_stays_finite() -> None:
    """One PPO step on a draw with a positive advantage and one with a negative: the first
    becomes likelier, the second less likely, the parameters stay finite, KL ≥ 0."""
    import torch

    net = small_net(4)
    flat = flat_list(5, vehicles=2, tasks=3)
    policy = SampledPolicy(net, rng=np.random.default_rng(3), stop_margin=0.0)
    seen: dict[tuple[int, ...], EpochRecord] = {}
    while len(seen) < 2:
        policy.choose(flat)
        seen.setdefault(tuple(policy.records[-1].drawn), policy.records[-1])
    good, bad = list(seen.values())[:2]
    model = _Torch(net, 0.0, FinetuneConfig(lr=1e-2, kl_coef=0.01))
    before = np.exp(_log_probs(model.score, model.margin, model, _batch([good, bad])).detach().numpy())
    rollouts = [Rollout([good], advantages=np.array([1.0])), Rollout([bad], advantages=np.array([-1.0]))]
    from policies.distill.finetune import update

    stats = update(model, rollouts, FinetuneConfig(lr=1e-2, kl_coef=0.01))
    after = np.exp(_log_probs(model.score, model.margin, model, _batch([good, bad])).detach().numpy())
    assert after[0] > before[0]
    assert after[1] < before[1]
    assert stats["kl_start"] >= 0.0
    assert all(bool(torch.isfinite(p).all()) for p in model.score.parameters())


def test_rollout_labels_are_the_deviations_that_beat_the_greedy_return() -> None:
    """Policy improvement by rollouts labels a state with its best deviation only when that
    deviation's return beats the greedy action's by `improve_by`, else with the greedy action;
    every deviation's state is kept for the KL."""
    from dataclasses import replace

    from policies.distill.finetune import _rollout_labels, improve

    config = replace(
        FinetuneConfig(start=str(SHIPPED)), scenarios_per_iteration=1, sizes=(5,), states=3, deviations=2
    )
    net, manifest = load(SHIPPED)
    margin = float(manifest["stop_margin"])
    strict = replace(config, improve_by=1e9)
    refs, visited, labels, advantages = _rollout_labels(strict, net, margin, 1, None)
    assert len(refs) == 1
    assert len(visited) == len(advantages) > 0
    assert all(adv == 1e9 for adv, _ in labels)  # nothing beats greedy by 10⁹: its own action
    assert labels
    assert not any(rec is v for _, rec in labels for v in visited)  # the rule's records, not a draw
    lax = replace(config, improve_by=-1e9)
    _, visited2, labels2, advantages2 = _rollout_labels(lax, net, margin, 1, None)
    assert advantages2 == advantages  # the same draws: the seeds are the iteration's
    assert 0 < len(labels2) <= 3  # one per state: its best deviation
    assert all(adv > -1e9 for adv, _ in labels2)
    model = _Torch(net, margin, config)
    stats = improve(model, [rec for _, rec in labels2], visited2, config, np.random.default_rng(0))
    assert math.isfinite(stats["nll_labels"])
    assert stats["kl_start"] >= 0.0
