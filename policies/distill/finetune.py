"""Fine-tune the distilled allocator by the SMDP objective, starting from what it imitated.

The macro agent's utility over (vehicle, task | no task) is the distilled scorer; its pick
rule, read as a distribution (`sampled.SampledPolicy`), is the policy π_θ, with the stop
margin as a learned parameter beside the network's. The objective is the team's SMDP
return, J = E[Σ_e γ^(t_e) r_e] with γ = 0.999 per second over the time each macro-action
takes, and the paper's reward (`sampled.RewardClock`). Everything else of the shipped
policy flies as it does at run time: the deferrals and the last call (rules, not learned:
issue #25 asks each to earn its place in an ablation after this), the idle rule, the micro
level on every leg.

The value that sees past the epoch is a Monte Carlo one, paired by scenario: each scenario
seed is flown K times with independent draws; an epoch's advantage is its return-to-go
G_j(t_k) less the mean of the other K − 1 rollouts' returns-to-go from the same moment t_k
(a leave-one-out baseline, as POMO and Kool et al.'s rollout baseline use for routing). It
depends on the scenario and the time, never on rollout j's own actions, so the gradient
stays unbiased, and it carries what a decision does to every later task — a vehicle sent
now is not free for the next one — which the epoch's own features cannot. A learned
critic (QMIX's mixer over the chosen utilities, or V(s) over the epoch's features) was the
alternative; it needs many more episodes to beat a baseline that is exact for the scenario
(docs/training.md says what was tried).

The update is PPO's clipped surrogate on the joint action's probability ratio (several
passes over each batch), plus a KL term to the imitation start on the actions drawn (the
regulariser: the fine-tuned policy may move only where the return says so). After every
`validate_every` iterations the greedy policy plays the validation seeds (1000-1019 by
default); the iteration that validates best is kept — iteration 0 is the start itself, so
the result is never worse than the start on validation.

Seeds: iteration i, scenario j of training seed s plays scenario seed
`FINETUNE_SEED_BASE + s * 100_000 + i * 100 + j`, draws with `(that seed, rollout k)`:
far from the validation (1000s), test (2000s) and DAgger (10 000 000+) seeds.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import random
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mock_vehicle.scenarios import generate
from policies.distill.model import AllocatorNet, Mlp, load, save
from policies.distill.sampled import EpochRecord, SampledPolicy, returns_to_go
from policies.micro import MicroHook
from policies.sim.event_sim import EventSimulator
from policies.sim.metrics import EpisodeMetrics

log = logging.getLogger(__name__)

FINETUNE_SEED_BASE = 30_000_000
ESTIMATORS = ("rollout", "branch", "paired")


@dataclass(frozen=True)
class FinetuneConfig:
    seed: int = 0
    start: str = "policies/pretrained/distilled"  # a distilled-allocator checkpoint
    stop_margin: float | None = None  # None: the start's manifest's
    defer_s: float | None = 600.0
    defer_task_s: float | None = 30.0
    last_call_s: float | None = 30.0
    micro: str | None = "pretrained"
    scenarios: tuple[str, ...] = ("multi_constraint", "temporal", "baseline")
    sizes: tuple[int, ...] = (3, 5, 10, 10, 20)
    iterations: int = 200
    scenarios_per_iteration: int = 4
    # "branch": per scenario seed, the greedy run and `branches` runs that deviate from it at
    # one epoch each; "paired": `rollouts` runs drawing at every epoch (module docstring).
    estimator: str = "rollout"
    branches: int = 8
    # "rollout" (policy improvement by rollouts): per scenario seed, `states` epochs of the
    # greedy run, `deviations` drawn joint actions at each, each flown out greedily; a state's
    # label is the best deviation when it beats the greedy action's return by `improve_by`.
    states: int = 4
    deviations: int = 3
    improve_by: float = 0.1
    fit_steps: int = 8
    fit_batch: int = 256
    rollouts: int = 4  # K draws per scenario seed (the paired baseline)
    gamma_per_s: float = 0.999
    lr: float = 1e-4
    margin_lr: float = 2e-3
    ppo_epochs: int = 4
    clip: float = 0.2
    kl_coef: float = 0.05
    max_grad_norm: float = 1.0
    validate_every: int = 10
    val_settings: tuple[tuple[str, int], ...] = (
        ("multi_constraint", 10),
        ("temporal", 10),
        ("multi_constraint", 20),
        ("temporal", 20),
    )
    val_seeds: tuple[int, ...] = tuple(range(1000, 1020))
    wall_limit_s: float = 3600.0  # the budget per training seed

    def __post_init__(self) -> None:
        if self.iterations < 1 or self.scenarios_per_iteration < 1:
            raise ValueError("iterations and scenarios_per_iteration must be >= 1")
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"estimator must be one of {', '.join(ESTIMATORS)}, not {self.estimator!r}")
        if self.branches < 1:
            raise ValueError("branches must be >= 1")
        if self.rollouts < 2:
            raise ValueError("rollouts must be >= 2: the baseline is the other rollouts' mean")
        if not 0.0 < self.gamma_per_s <= 1.0:
            raise ValueError("gamma_per_s must lie in (0, 1]")
        if self.validate_every < 1:
            raise ValueError("validate_every must be >= 1")
        if min(self.val_seeds, default=0) < 1000 or max(self.val_seeds, default=0) >= 2000:
            raise ValueError("val_seeds must be validation seeds (1000-1999), never test seeds")


@dataclass
class Rollout:
    records: list[EpochRecord]
    advantages: np.ndarray = field(default_factory=lambda: np.zeros(0))
    events: list[tuple[float, float]] = field(default_factory=list)
    metrics: EpisodeMetrics | None = None
    choice_times_s: list[float] = field(default_factory=list)
    rule_record: EpochRecord | None = None  # a branch's: the pick rule's action where it deviated

    def return_per_task(self) -> float:
        """The episode's undiscounted return over its number of tasks (what validation scores)."""
        tasks = self.metrics.tasks_total if self.metrics is not None else 0
        return float(sum(r for _, r in self.events)) / max(tasks, 1)


_MICRO: dict[str, MicroHook] = {}


def _micro(ckpt: str | None) -> MicroHook | None:
    if ckpt is None:
        return None
    if ckpt not in _MICRO:  # loaded once per process: the hook keeps no episode state
        from policies.ahsmdp.micro_level import load_micro_level

        _MICRO[ckpt] = load_micro_level(ckpt, f"finetune: micro={ckpt!r}")
    return _MICRO[ckpt]


def make_policy(config: FinetuneConfig, net: AllocatorNet, margin: float, rng: np.random.Generator,
                explore: bool, deviate_at: int | None = None) -> SampledPolicy:  # fmt: skip
    policy = SampledPolicy(
        net,
        rng=rng,
        explore=explore,
        deviate_at=deviate_at,
        stop_margin=margin,
        defer_s=config.defer_s,
        defer_task_s=config.defer_task_s if config.defer_s is not None else None,
        last_call_s=config.last_call_s,
    )
    policy.micro = _micro(config.micro)
    return policy


def play(config: FinetuneConfig, net: AllocatorNet, margin: float, scenario: str, n: int, seed: int,
         draw_seed: int | None, deviate_at: int | None = None) -> Rollout:  # fmt: skip
    """One episode: drawing at every epoch (`draw_seed`), the greedy policy (`draw_seed`
    None: validation, the branch estimator's reference), or the greedy policy with one
    drawn deviation at its `deviate_at`-th epoch with a choice (a branch)."""
    rng = np.random.default_rng(draw_seed if draw_seed is not None else 0)
    explore = draw_seed is not None and deviate_at is None
    policy = make_policy(config, net, margin, rng, explore=explore, deviate_at=deviate_at)
    sim = EventSimulator(generate(scenario, n, seed), policy, seed)
    policy.world = sim
    metrics = sim.run()
    policy.clock.read(sim, metrics.end_time_s)  # what accrued after the last epoch
    return Rollout(policy.records, events=policy.clock.events, metrics=metrics,
                   choice_times_s=policy.choice_times_s, rule_record=policy.rule_record)  # fmt: skip


def iteration_settings(config: FinetuneConfig, iteration: int) -> list[tuple[str, int, int]]:
    out = []
    for j in range(config.scenarios_per_iteration):
        seed = FINETUNE_SEED_BASE + config.seed * 100_000 + iteration * 100 + j
        rng = random.Random(seed)
        out.append((rng.choice(config.scenarios), rng.choice(config.sizes), seed))
    return out


def paired_advantages(group: Sequence[Rollout], gamma_per_s: float) -> None:
    """Each rollout's advantage at each of its epochs: its return-to-go less the mean of the
    other rollouts' returns-to-go from the same moment (the module docstring)."""
    for j, ro in enumerate(group):
        times = np.array([r.time_s for r in ro.records], dtype=np.float64)
        own = returns_to_go(ro.events, times, gamma_per_s)
        others = [returns_to_go(o.events, times, gamma_per_s) for i, o in enumerate(group) if i != j]
        ro.advantages = own - np.mean(others, axis=0) if others else own


# --- the update -------------------------------------------------------------------------


class _Torch:
    """The scorer and the stop margin as torch parameters, and the frozen start."""

    def __init__(self, net: AllocatorNet, margin: float, config: FinetuneConfig) -> None:
        import torch

        self.torch = torch
        self.mean = torch.from_numpy(net.mean).float()
        self.std = torch.from_numpy(net.std).float()
        self.score = self._module(net.score)
        self.start = self._module(net.score)
        for p in self.start.parameters():
            p.requires_grad_(False)
        self.margin = torch.nn.Parameter(torch.tensor(float(margin)))
        self.opt = torch.optim.Adam(
            [{"params": list(self.score.parameters()), "lr": config.lr},
             {"params": [self.margin], "lr": config.margin_lr}]
        )  # fmt: skip
        self.start_margin = float(margin)
        self.labels: list[EpochRecord] = []  # the rollout estimator's improving labels, all kept
        self.visited: deque[EpochRecord] = deque(maxlen=4096)  # its recent states, for the KL

    def _module(self, mlp: Mlp) -> Any:
        from policies.distill.model import torch_mlp

        sizes = [mlp.weights[0].shape[0], *(w.shape[1] for w in mlp.weights)]
        module = torch_mlp(sizes)
        linear = [m for m in module if hasattr(m, "weight")]
        with self.torch.no_grad():
            for layer, w, b in zip(linear, mlp.weights, mlp.biases, strict=True):
                layer.weight.copy_(self.torch.from_numpy(w.T.copy()).float())
                layer.bias.copy_(self.torch.from_numpy(b.copy()).float())
        return module

    def net(self, base: AllocatorNet) -> AllocatorNet:
        linear = [m for m in self.score if hasattr(m, "weight")]
        score = Mlp(
            tuple(m.weight.detach().double().numpy().T.copy() for m in linear),
            tuple(m.bias.detach().double().numpy().copy() for m in linear),
        )
        return AllocatorNet(score, base.fast, base.mean, base.std)


def _batch(records: Sequence[EpochRecord]) -> dict[str, Any]:
    """All entries of the records concatenated, and each step as index lists into them."""
    import torch

    feats = np.concatenate([r.features for r in records])
    offsets = np.cumsum([0] + [len(r.rows) for r in records])
    width = max(len(r.rows) for r in records)
    steps = [(i, a, d) for i, r in enumerate(records) for a, d in zip(r.alive, r.drawn, strict=True)]
    index = np.zeros((len(steps), width), dtype=np.int64)
    pair = np.zeros((len(steps), width), dtype=np.bool_)
    stop = np.zeros((len(steps), width), dtype=np.bool_)
    chosen = np.zeros(len(steps), dtype=np.int64)  # position within the step's row
    stopped = np.zeros(len(steps), dtype=np.bool_)
    owner = np.zeros(len(steps), dtype=np.int64)
    for s, (i, alive, drawn) in enumerate(steps):
        n = len(alive)
        index[s, :n] = offsets[i] + np.arange(n)
        c = records[i].cols
        pair[s, :n] = alive & (c >= 0)
        stop[s, :n] = alive & (c < 0)
        stopped[s] = drawn < 0
        chosen[s] = max(drawn, 0)
        owner[s] = i
    return {
        "x": torch.from_numpy(feats),
        "index": torch.from_numpy(index),
        "pair": torch.from_numpy(pair),
        "stop": torch.from_numpy(stop),
        "chosen": torch.from_numpy(chosen),
        "stopped": torch.from_numpy(stopped),
        "owner": torch.from_numpy(owner),
        "epochs": len(records),
    }


def _step_dists(module: Any, margin: Any, model: _Torch, b: dict[str, Any]) -> tuple[Any, Any]:
    """Each step's distribution: log P(stop) (steps,) and log P(pair e) (steps, width), −1e9
    off the alive pairs (`sampled.SampledPolicy`: stop with σ(z), else a pair by softmax)."""
    torch = model.torch
    logits = module((b["x"] - model.mean) / model.std).squeeze(-1)[b["index"]]
    neg = torch.tensor(-1e9)
    pair_logits = torch.where(b["pair"], logits, neg)
    log_p = torch.logsumexp(pair_logits, dim=1)
    log_s = torch.logsumexp(torch.where(b["stop"], logits, neg), dim=1)
    z = log_s + margin - log_p
    log_stop = torch.nn.functional.logsigmoid(z)
    log_pairs = torch.nn.functional.logsigmoid(-z)[:, None] + pair_logits - log_p[:, None]
    return log_stop, torch.where(b["pair"], log_pairs, neg)  # finite: no NaN in the gradients


def _log_probs(module: Any, margin: Any, model: _Torch, b: dict[str, Any]) -> Any:
    """log π(joint action) of each record of the batch: the sum over its steps."""
    torch = model.torch
    log_stop, log_pairs = _step_dists(module, margin, model, b)
    picked = log_pairs.gather(1, b["chosen"][:, None]).squeeze(1)
    step = torch.where(b["stopped"], log_stop, picked)
    return torch.zeros(b["epochs"]).index_add(0, b["owner"], step)


def _kl(new: tuple[Any, Any], ref: tuple[Any, Any], pair: Any, torch: Any) -> Any:
    """KL(π_θ ‖ π_start) of each step's distribution, exact (not estimated from the draws,
    which the branch estimator picks off the mode), averaged over the steps."""
    (ns, npairs), (rs, rpairs) = new, ref
    zero = torch.zeros(())
    pairs = torch.where(pair, npairs.exp() * (npairs - rpairs), zero).sum(dim=1)
    return (ns.exp() * (ns - rs) + pairs).mean()


def _step(model: _Torch, loss: Any, config: FinetuneConfig) -> None:
    """One optimiser step on `loss`, the gradient's norm clipped."""
    model.opt.zero_grad()
    loss.backward()
    model.torch.nn.utils.clip_grad_norm_([*model.score.parameters(), model.margin], config.max_grad_norm)
    model.opt.step()


def update(model: _Torch, rollouts: Sequence[Rollout], config: FinetuneConfig) -> dict[str, float]:
    """PPO's clipped surrogate on the joint actions, with a KL term to the start."""
    torch = model.torch
    records = [r for ro in rollouts for r in ro.records]
    if not records or not any(ro.advantages.size for ro in rollouts):
        return {"loss": math.nan, "kl_start": math.nan, "clip_frac": math.nan}
    adv = torch.from_numpy(np.concatenate([ro.advantages for ro in rollouts]).astype(np.float32))
    adv = adv / (adv.std() + 1e-6)
    b = _batch(records)
    with torch.no_grad():
        old = _log_probs(model.score, model.margin, model, b)
        ref = _step_dists(model.start, torch.tensor(model.start_margin), model, b)
    stats: dict[str, float] = {}
    for _ in range(config.ppo_epochs):
        new = _log_probs(model.score, model.margin, model, b)
        ratio = torch.exp(new - old)
        surrogate = torch.minimum(ratio * adv, torch.clamp(ratio, 1 - config.clip, 1 + config.clip) * adv)
        kl = _kl(_step_dists(model.score, model.margin, model, b), ref, b["pair"], torch)
        loss = -surrogate.mean() + config.kl_coef * kl
        _step(model, loss, config)
        clipped = float(((ratio - 1.0).abs() > config.clip).float().mean())
        stats = {"loss": float(loss.detach()), "kl_start": float(kl.detach()), "clip_frac": clipped}
    return stats


# --- validation and the loop ------------------------------------------------------------


def validate(config: FinetuneConfig, net: AllocatorNet, margin: float, pool: Any = None) -> dict[str, float]:
    """The greedy policy on the validation seeds: per setting, mean completion, energy and
    return (undiscounted, per task); `score`: the mean per-task return over the settings."""
    jobs = [(sc, n, s) for sc, n in config.val_settings for s in config.val_seeds]
    args = [(config, net, margin, sc, n, s, None) for sc, n, s in jobs]
    results = _starmap(pool, args)
    out: dict[str, float] = {}
    per_task = []
    for sc, n in config.val_settings:
        runs = [ro for (s2, n2, _), ro in zip(jobs, results, strict=True) if (s2, n2) == (sc, n)]
        ms = [ro.metrics for ro in runs if ro.metrics is not None]
        key = f"{sc}{n}"
        out[f"{key}.completion"] = float(np.mean([m.completion_rate for m in ms]))
        out[f"{key}.energy_wh"] = float(np.mean([m.energy_wh for m in ms]))
        ret = float(np.mean([ro.return_per_task() for ro in runs]))
        out[f"{key}.return_per_task"] = ret
        per_task.append(ret)
    out["score"] = float(np.mean(per_task))
    return out


@dataclass(frozen=True)
class _Best:
    score: float
    iteration: int
    net: AllocatorNet
    margin: float
    validation: dict[str, float]


def train(
    config: FinetuneConfig,
    out_dir: Path,
    jobs: int = 1,
    on_progress: Callable[[int, int, dict[str, float]], None] | None = None,
) -> dict[str, Any]:
    """Fine-tune from `config.start`; write the best-validating iteration's checkpoint to
    `out_dir` and every iteration's row to `out_dir/metrics.csv`. Returns the summary."""
    import torch

    torch.manual_seed(config.seed)
    torch.set_num_threads(1)
    started = time.monotonic()
    base, manifest = load(Path(config.start))
    margin = float(manifest.get("stop_margin", 0.0)) if config.stop_margin is None else config.stop_margin
    model = _Torch(base, margin, config)
    out_dir.mkdir(parents=True, exist_ok=True)
    pool = None
    if jobs > 1:
        from multiprocessing import get_context

        pool = get_context("spawn").Pool(jobs)
    rows: list[dict[str, Any]] = []
    try:
        val = validate(config, base, margin, pool)
        best = _Best(val["score"], 0, base, margin, val)
        rows.append({"iteration": 0, "wall_s": time.monotonic() - started, "stop_margin": margin, **val})
        _write_metrics(out_dir, rows)
        for it in range(1, config.iterations + 1):
            if time.monotonic() - started > config.wall_limit_s:
                log.info("finetune: wall limit reached after %d iterations", it - 1)
                break
            row = _iteration(config, model, base, it, pool)
            row["wall_s"] = time.monotonic() - started
            if it % config.validate_every == 0 or it == config.iterations:
                net, m = model.net(base), float(model.margin.detach())
                val = validate(config, net, m, pool)
                row.update(val)
                if val["score"] > best.score:
                    best = _Best(val["score"], it, net, m, val)
            rows.append(row)
            _write_metrics(out_dir, rows)
            if on_progress is not None:
                on_progress(it, config.iterations, row)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    summary = {
        "chosen_iteration": best.iteration,
        "validation": best.validation,
        "start_validation": rows[0],
        "iterations_run": len(rows) - 1,
        "wall_s": time.monotonic() - started,
    }
    _save(config, best.net, best.margin, manifest, summary, out_dir)
    return summary


def branch_advantage(reference: Rollout, branch: Rollout, gamma_per_s: float) -> float:
    """The return-to-go of a branch from its deviation's epoch less the greedy run's from the
    same moment: the two share every event before it, so this is what the one deviation, and
    the greedy policy's answer to it, did to every reward after."""
    t_k = np.array([branch.records[0].time_s])
    return float(
        returns_to_go(branch.events, t_k, gamma_per_s)[0]
        - returns_to_go(reference.events, t_k, gamma_per_s)[0]
    )


def _starmap(pool: Any, args: Sequence[tuple[Any, ...]]) -> list[Rollout]:
    return list(pool.starmap(play, args)) if pool is not None else [play(*a) for a in args]


def _branches(config: FinetuneConfig, net: AllocatorNet, margin: float, it: int, pool: Any) -> list[Rollout]:
    """The branch estimator's samples of one iteration (each one record, one advantage) and
    the greedy reference runs (no records), for the row's training figures."""
    settings = iteration_settings(config, it)
    refs = _starmap(pool, [(config, net, margin, sc, n, seed, None) for sc, n, seed in settings])
    args, owners = [], []
    for g, ((sc, n, seed), ref) in enumerate(zip(settings, refs, strict=True)):
        rng = np.random.default_rng(seed)
        count = len(ref.choice_times_s)
        for b in range(config.branches if count else 0):
            args.append((config, net, margin, sc, n, seed, seed * 64 + b, int(rng.integers(count))))
            owners.append(g)
    branches = _starmap(pool, args)
    for owner, br in zip(owners, branches, strict=True):
        br.advantages = np.array(
            [branch_advantage(refs[owner], br, config.gamma_per_s)] if br.records else []
        )
    return refs + [br for br in branches if br.records]


def _paired(config: FinetuneConfig, net: AllocatorNet, margin: float, it: int, pool: Any) -> list[Rollout]:
    settings = iteration_settings(config, it)
    args = [(config, net, margin, sc, n, seed, seed * 16 + k) for sc, n, seed in settings
            for k in range(config.rollouts)]  # fmt: skip
    played = _starmap(pool, args)
    groups = [played[g * config.rollouts : (g + 1) * config.rollouts] for g in range(len(settings))]
    for group in groups:
        paired_advantages(group, config.gamma_per_s)
    return played


def _rollout_labels(
    config: FinetuneConfig, net: AllocatorNet, margin: float, it: int, pool: Any
) -> tuple[list[Rollout], list[EpochRecord], list[tuple[float, EpochRecord]], list[float]]:
    """Policy improvement by rollouts: the greedy runs, every deviation's record (the states
    visited), each state's label — its best deviation when that beats the greedy action by
    `improve_by`, else the greedy action (a state where nothing did better says so too) —
    and every deviation's advantage. A label comes with the advantage that made it
    (`improve_by` for the greedy action's)."""
    settings = iteration_settings(config, it)
    refs = _starmap(pool, [(config, net, margin, sc, n, seed, None) for sc, n, seed in settings])
    args, owners = [], []
    for g, ((sc, n, seed), ref) in enumerate(zip(settings, refs, strict=True)):
        count = len(ref.choice_times_s)
        if not count:
            continue
        rng = np.random.default_rng(seed)
        for k in rng.choice(count, size=min(config.states, count), replace=False).tolist():
            for d in range(config.deviations):
                args.append((config, net, margin, sc, n, seed, seed * 64 + k * 8 + d, int(k)))
                owners.append((g, int(k)))
    branches = _starmap(pool, args)
    best: dict[tuple[int, int], tuple[float, EpochRecord]] = {}
    visited: list[EpochRecord] = []
    advantages: list[float] = []
    for owner, br in zip(owners, branches, strict=True):
        if not br.records or br.rule_record is None:
            continue
        adv = branch_advantage(refs[owner[0]], br, config.gamma_per_s)
        visited.append(br.records[0])
        advantages.append(adv)
        if owner not in best:
            best[owner] = (config.improve_by, br.rule_record)
        if adv > best[owner][0]:
            best[owner] = (adv, br.records[0])
    return refs, visited, list(best.values()), advantages


def improve(
    model: _Torch,
    labels: Sequence[EpochRecord],
    visited: Sequence[EpochRecord],
    config: FinetuneConfig,
    rng: np.random.Generator,
) -> dict[str, float]:
    """A few steps on the likelihood of the improving labels gathered so far, with the exact KL
    to the start on the states visited (the imitation start as the regulariser)."""
    torch = model.torch
    if not visited:
        return {"loss": math.nan, "kl_start": math.nan, "nll_labels": math.nan}
    stats: dict[str, float] = {}
    for _ in range(config.fit_steps):
        pick = rng.choice(len(visited), size=min(config.fit_batch, len(visited)), replace=False)
        states = _batch([visited[i] for i in pick.tolist()])
        with torch.no_grad():
            ref = _step_dists(model.start, torch.tensor(model.start_margin), model, states)
        kl = _kl(_step_dists(model.score, model.margin, model, states), ref, states["pair"], torch)
        loss = config.kl_coef * kl
        nll = torch.zeros(())
        if labels:
            chosen = rng.choice(len(labels), size=min(config.fit_batch, len(labels)), replace=False)
            batch = _batch([labels[i] for i in chosen.tolist()])
            nll = -_log_probs(model.score, model.margin, model, batch).mean()
            loss = loss + nll
        _step(model, loss, config)
        stats = {
            "loss": float(loss.detach()),
            "kl_start": float(kl.detach()),
            "nll_labels": float(nll.detach()),
        }
    return stats


def _training_row(it: int, refs: Sequence[Rollout], advantages: Sequence[float]) -> dict[str, Any]:
    """What an iteration's own episodes say: completion, energy and return of the runs that
    fly the current policy (`refs`), and the advantages it measured."""
    done = [ro for ro in refs if ro.metrics is not None]
    return {
        "iteration": it,
        "advantage_mean": float(np.mean(advantages)) if len(advantages) else math.nan,
        "advantage_pos_frac": float(np.mean(np.asarray(advantages) > 0)) if len(advantages) else math.nan,
        "train_completion": float(np.mean([ro.metrics.completion_rate for ro in done if ro.metrics])),
        "train_energy_wh": float(np.mean([ro.metrics.energy_wh for ro in done if ro.metrics])),
        "train_return_per_task": float(np.mean([ro.return_per_task() for ro in done])),
    }


def _iteration(
    config: FinetuneConfig, model: _Torch, base: AllocatorNet, it: int, pool: Any
) -> dict[str, Any]:
    net, margin = model.net(base), float(model.margin.detach())
    if config.estimator == "rollout":
        refs, visited, labelled, advantages = _rollout_labels(config, net, margin, it, pool)
        labels = [rec for _, rec in labelled]
        improving = sum(1 for adv, _ in labelled if adv > config.improve_by)
        model.labels.extend(labels)
        model.visited.extend(visited)
        rng = np.random.default_rng(config.seed * 100_003 + it)
        stats = improve(model, model.labels, model.visited, config, rng)
        extra = {
            "episodes": len(refs) + len(visited),
            "epochs_sampled": len(visited),
            "labels_new": len(labels),
            "labels_improving": improving,
            "labels_total": len(model.labels),
        }
    else:
        collect = _branches if config.estimator == "branch" else _paired
        refs = collect(config, net, margin, it, pool)
        stats = update(model, refs, config)
        advantages = [float(a) for ro in refs for a in ro.advantages]
        extra = {"episodes": len(refs), "epochs_sampled": sum(len(ro.records) for ro in refs)}
    return {
        **_training_row(it, refs, advantages),
        **extra,
        "stop_margin": float(model.margin.detach()),
        **stats,
    }


def _write_metrics(out_dir: Path, rows: Sequence[dict[str, Any]]) -> None:
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with (out_dir / "metrics.csv").open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)


def _save(config: FinetuneConfig, net: AllocatorNet, margin: float, start_manifest: dict[str, Any],
          summary: dict[str, Any], out_dir: Path) -> None:  # fmt: skip
    provenance = {
        "stop_margin": margin,
        "defer_s": config.defer_s,
        "defer_task_s": config.defer_task_s,
        "last_call_s": config.last_call_s,
        "speed": start_manifest.get("speed", "learned"),
        "finetune": {"config": asdict(config), **summary},
        "start": {"checkpoint": config.start, "stop_margin": start_manifest.get("stop_margin"),
                  "config": start_manifest.get("config")},
    }  # fmt: skip
    save(net, out_dir, json.loads(json.dumps(provenance)))
