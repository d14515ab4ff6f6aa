"""DAgger: train the distilled allocator on the states its own policy visits, labelled by the
rolling-horizon solver (Ross, Gordon & Bagnell, 2011).

Iteration 0 flies the teacher (`ortools` by default) and records, at every epoch, each
free vehicle's candidates and the teacher's choice. Every later iteration flies a mixture
— the teacher with probability β (halved each iteration), the current student otherwise,
drawn per epoch — and still records the teacher's choice at every state visited; the
student is refit on everything gathered so far. The teacher is queried at every epoch of
every episode, so its own warm start is kept; when the student acts, the teacher is told
what was sent (its record of commitments), as the daemon would tell it.

Episodes mix fleet sizes and scenarios (`DaggerConfig.sizes`, `.scenarios`): the features
are relative, so one network serves N = 3 … 50. Besides the built-in scenarios, `scenarios`
may name `evrptw_like` (`mock_vehicle.scenarios.evrptw_like`: random E-VRPTW-like
instances, never the benchmark's own), whose episodes fly the family's own fleet draw
(1–20 vehicles) instead of `sizes`; a name given twice is drawn twice as often.
Seeds are explicit: episode e of iteration i of training seed s plays scenario seed
`10_000_000 + s * 100_000 + i * 1000 + e`, which never meets the validation seeds
(`val_seeds`, 1000-1009) or the test seeds (2000-2029).
"""

from __future__ import annotations

import logging
import math
import random
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mock_vehicle.scenarios import generate, scenario_names
from mock_vehicle.scenarios.evrptw_like import FAMILY_NAME, family_fleet
from policies.distill.candidates import N_FEATURES, Candidates, candidates, flatten
from policies.distill.epoch import epoch_of
from policies.distill.model import AllocatorNet, feature_names, from_torch, mask_inputs, save, torch_mlp
from policies.distill.policy import PER_VEHICLE, DistilledPolicy, expert_label
from policies.interface import Charge, FleetSnapshot, MacroAction, Serve, SpeedLevel
from policies.planning.margins import RoutingConfig
from policies.planning.routing import RoutingInstance, build_instance
from policies.sim.event_sim import EventSimulator
from policies.sim.metrics import EpisodeMetrics

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DaggerConfig:
    seed: int = 0
    teacher: str = "ortools"
    scenarios: tuple[str, ...] = ("multi_constraint", "temporal", "baseline")
    sizes: tuple[int, ...] = (3, 5, 10, 10, 20)
    iterations: int = 5
    episodes_per_iteration: int = 40
    beta_start: float = 1.0
    beta_decay: float = 0.5
    hidden: int = 64
    fit_epochs: int = 40
    batch: int = 256
    lr: float = 2e-3
    weight_decay: float = 1e-5
    val_scenarios: tuple[str, ...] = ("multi_constraint", "temporal")
    val_n: int = 10
    val_seeds: tuple[int, ...] = tuple(range(1000, 1010))
    # Stop margins tried on the validation seeds after each fit (policy.DistilledPolicy);
    # the best is flown in the next iteration's rollouts and kept in the checkpoint.
    stop_margins: tuple[float, ...] = (0.0, -1.0, -2.0, -3.0, -5.0)
    jobs: int = 2
    # Features the network may not read (an ablation): zero at its input in training, and
    # their first-layer weights zeroed in the checkpoint, so inference ignores them too.
    masked_features: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.iterations < 1 or self.episodes_per_iteration < 1:
            raise ValueError("iterations and episodes_per_iteration must be >= 1")
        if not 0.0 <= self.beta_start <= 1.0 or not 0.0 <= self.beta_decay <= 1.0:
            raise ValueError("beta_start and beta_decay must lie in [0, 1]")
        if not self.sizes or min(self.sizes) < 1 or not self.scenarios:
            raise ValueError("sizes must be >= 1 and scenarios non-empty")
        known = set(scenario_names())
        bad = sorted({*self.scenarios, *self.val_scenarios} - known)
        if bad:
            raise ValueError(f"scenarios: unknown {bad}; known: {sorted(known)}")
        unknown = sorted(set(self.masked_features) - set(feature_names()))
        if unknown:
            raise ValueError(f"masked_features: unknown feature(s) {unknown}; known: {feature_names()}")

    def beta(self, iteration: int) -> float:
        return self.beta_start * self.beta_decay**iteration


@dataclass
class Sample:
    """One epoch: the flat candidate list (`features.flatten`) and the teacher's joint choice,
    as indices into that list, in the teacher's order."""

    features: NDArray[np.float32]  # (entries, N_FEATURES)
    rows: NDArray[np.int16]
    cols: NDArray[np.int16]  # −1: "no task"
    picks: tuple[int, ...]  # entries the teacher chose (vehicle, task)
    fast: tuple[int, ...]  # 1 where it flies that leg fast
    # For each entry, the pick (position in `picks`) it is interchangeable with — the same
    # task for a vehicle whose features are the same (vehicles side by side at a depot) —
    # or −1: choosing it counts as choosing that pick.
    equiv: NDArray[np.int16]

    def steps(self) -> list[tuple[NDArray[np.bool_], NDArray[np.bool_]]]:
        """(alive, target) per pick step: the teacher's remaining picks are the targets while
        any remain, then the "no task" entries of the vehicles still free (stop)."""
        alive = np.ones(len(self.rows), dtype=np.bool_)
        out = []
        for s in range(len(self.picks) + 1):
            remaining = s < len(self.picks)
            target = alive & ((self.equiv >= s) if remaining else (self.cols < 0))
            out.append((alive.copy(), target))
            if remaining:  # that pick's vehicle and task are taken
                e = self.picks[s]
                alive &= (self.rows != self.rows[e]) & (self.cols != self.cols[e])
        return out


def teacher_sample(
    inst: RoutingInstance, cands: Candidates, taught: Mapping[str, MacroAction], per_vehicle: int
) -> Sample | None:
    """The epoch as a training sample; None when a teacher's pick is not among the entries
    (beyond the `per_vehicle` soonest tasks, or not offered)."""
    flat = flatten(cands, per_vehicle)
    index = {(int(r), int(c)): i for i, (r, c) in enumerate(zip(flat.rows, flat.cols, strict=True))}
    picks, fast = [], []
    for row, k in enumerate(cands.starts):
        label = expert_label(inst, k, taught.get(inst.starts[k].vehicle_id))
        if label is None:
            return None
        col, is_fast = label
        if col == cands.n_tasks:
            continue
        entry = index.get((row, col))
        if entry is None:
            return None
        picks.append(entry)
        fast.append(is_fast)
    equiv = np.full(len(flat.rows), -1, dtype=np.int16)
    for p, e in enumerate(picks):
        same = (flat.cols == flat.cols[e]) & np.all(np.isclose(flat.features, flat.features[e]), axis=1)
        equiv[same & (equiv < 0)] = p
        equiv[e] = p
    return Sample(
        flat.features.astype(np.float32),
        flat.rows.astype(np.int16),
        flat.cols.astype(np.int16),
        tuple(picks),
        tuple(fast),
        equiv,
    )


@dataclass
class _Mixture:
    """Flies teacher or student per epoch and records the teacher's label at every state."""

    teacher: Any
    student: DistilledPolicy | None
    beta: float
    rng: random.Random
    samples: list[Sample] = field(default_factory=list)
    dropped: int = 0
    name: str = "dagger-mixture"

    def reset(self, seed: int) -> None:
        self.teacher.reset(seed)
        if self.student is not None:
            self.student.reset(seed)

    def decide(self, snapshot: FleetSnapshot) -> dict[str, MacroAction]:
        if not snapshot.fleet.free.any():
            return {}
        # The instance before the teacher decides (its decide() records new commitments),
        # from the teacher's record of what every vehicle was sent, legs at fast.
        inst = build_instance(snapshot, self.routing, self.teacher.commitments)
        epoch = epoch_of(inst)
        cands = candidates(epoch)
        taught = dict(self.teacher.decide(snapshot))
        sample = teacher_sample(inst, cands, taught, PER_VEHICLE)
        if sample is None:
            self.dropped += 1
        elif len(sample.rows):
            self.samples.append(sample)
        if self.student is None or self.rng.random() < self.beta:
            return taught
        acted = self.student.act(snapshot, epoch, cands)
        # Tell the teacher what was sent instead: the student's own record of it.
        sent = {v: self.student.commitments[v] for v, a in acted.items() if isinstance(a, Serve | Charge)}
        self.teacher.commitments.update(sent)
        return acted

    @property
    def routing(self) -> RoutingConfig:
        config: RoutingConfig = self.teacher.routing_config
        return replace(config, speed=SpeedLevel.FAST)


TRAIN_SEED_BASE = 10_000_000  # far above every validation (1000s) and test (2000s) seed


def episode_seed(config: DaggerConfig, iteration: int, episode: int) -> int:
    if not 0 <= episode < 1000 or not 0 <= iteration < 100:
        raise ValueError("at most 100 iterations of 1000 episodes")
    return TRAIN_SEED_BASE + config.seed * 100_000 + iteration * 1000 + episode


def _fleet(name: str, seed: int, size: int) -> int:
    """The fleet an episode flies: `size`, or the family's own draw for `evrptw_like`."""
    return family_fleet(seed) if name == FAMILY_NAME else size


def _episode_setting(config: DaggerConfig, iteration: int, episode: int) -> tuple[str, int, int]:
    seed = episode_seed(config, iteration, episode)
    rng = random.Random(seed)
    name, size = rng.choice(config.scenarios), rng.choice(config.sizes)
    return name, _fleet(name, seed, size), seed


def collect_episode(
    config: DaggerConfig, iteration: int, episode: int, net: AllocatorNet | None, stop_margin: float = 0.0
) -> tuple[list[Sample], int, EpisodeMetrics, str, int]:
    """One episode of the mixture; its samples, the labels dropped, and its metrics."""
    from policies.registry import load

    scenario, n, seed = _episode_setting(config, iteration, episode)
    student = DistilledPolicy(net, stop_margin=stop_margin) if net is not None else None
    mixture = _Mixture(load(config.teacher), student, config.beta(iteration), random.Random(seed + 7))
    metrics = EventSimulator(generate(scenario, n, seed), mixture, seed).run()
    return mixture.samples, mixture.dropped, metrics, scenario, n


def _batches(samples: Sequence[Sample], batch: int, rng: np.random.Generator) -> Any:
    """Padded pick steps: features (B, W, F), alive (B, W), target (B, W); and the speed
    labels of the teacher's picks: features (P, F), fast (P)."""
    import torch

    order = rng.permutation(len(samples))
    for lo in range(0, len(order), batch):
        chunk = [samples[i] for i in order[lo : lo + batch]]
        steps = [(s, alive, target) for s in chunk for alive, target in s.steps()]
        width = max(len(s.rows) for s in chunk)
        x = np.zeros((len(steps), width, N_FEATURES), dtype=np.float32)
        alive_b = np.zeros((len(steps), width), dtype=np.bool_)
        target_b = np.zeros((len(steps), width), dtype=np.bool_)
        for r, (s, alive, target) in enumerate(steps):
            n = len(s.rows)
            x[r, :n], alive_b[r, :n], target_b[r, :n] = s.features, alive, target
        picked = [s.features[list(s.picks)] for s in chunk if s.picks]
        px = np.concatenate(picked) if picked else np.zeros((0, N_FEATURES), dtype=np.float32)
        pf = np.array([f for s in chunk for f in s.fast], dtype=np.float32)
        yield tuple(torch.from_numpy(t) for t in (x, alive_b, target_b, px, pf))


def fit(samples: Sequence[Sample], config: DaggerConfig, seed: int) -> tuple[AllocatorNet, float]:
    """Fit the scorer — at each pick step, the log of the probability mass the softmax over
    what is left puts on the teacher's remaining picks (any order: a set likelihood) — and
    the speed head (logistic, on the teacher's picks); returns the net and the last loss."""
    import torch

    torch.manual_seed(seed)
    stacked = np.concatenate([s.features for s in samples])
    mean = stacked.mean(axis=0).astype(np.float64)
    std = np.maximum(stacked.std(axis=0), 1e-3).astype(np.float64)
    mean_t, std_t = torch.from_numpy(mean).float(), torch.from_numpy(std).float()
    masked = [feature_names().index(f) for f in config.masked_features]
    keep = torch.ones(N_FEATURES)
    keep[masked] = 0.0

    def norm(v: Any) -> Any:
        return (v - mean_t) / std_t * keep

    score = torch_mlp([N_FEATURES, config.hidden, config.hidden, 1])
    fast = torch_mlp([N_FEATURES, config.hidden // 2, 1])
    params = [*score.parameters(), *fast.parameters()]
    opt = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    rng = np.random.default_rng(seed)
    last = math.nan
    for epoch in range(config.fit_epochs):
        for g in opt.param_groups:  # cosine decay to a tenth
            g["lr"] = config.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * epoch / config.fit_epochs)))
        total, count = 0.0, 0
        for x, alive, target, px, pf in _batches(samples, config.batch, rng):
            logits = score(norm(x)).squeeze(-1).masked_fill(~alive, -1e9)
            hit = logits.masked_fill(~target, -1e9)
            loss = (torch.logsumexp(logits, dim=1) - torch.logsumexp(hit, dim=1)).mean()
            if len(pf):
                bce = torch.nn.functional.binary_cross_entropy_with_logits(fast(norm(px)).squeeze(-1), pf)
                loss = loss + 0.5 * bce
            opt.zero_grad()
            loss.backward()  # type: ignore[no-untyped-call]
            opt.step()
            total, count = total + float(loss.detach()) * len(x), count + len(x)
        last = total / max(count, 1)
    return mask_inputs(from_torch(score, fast, mean, std), masked), last


def validate(net: AllocatorNet, config: DaggerConfig, stop_margin: float = 0.0) -> dict[str, float]:
    """Mean completion and energy of the student on the validation seeds, per scenario, and
    `completion`: their mean over the scenarios (`evrptw_like` at the family's fleet for
    each seed, the others at `val_n`)."""
    out: dict[str, float] = {}
    for scenario in config.val_scenarios:
        runs = [
            EventSimulator(
                generate(scenario, _fleet(scenario, s, config.val_n), s),
                DistilledPolicy(net, stop_margin=stop_margin),
                s,
            ).run()
            for s in config.val_seeds
        ]
        out[f"{scenario}.completion"] = float(np.mean([r.completion_rate for r in runs]))
        out[f"{scenario}.energy_wh"] = float(np.mean([r.energy_wh for r in runs]))
    out["completion"] = float(np.mean([out[f"{s}.completion"] for s in config.val_scenarios]))
    return out


def tune_stop_margin(net: AllocatorNet, config: DaggerConfig) -> tuple[float, dict[str, float]]:
    """The margin of `config.stop_margins` that validates best (the first of equals)."""
    results = [(m, validate(net, config, m)) for m in config.stop_margins]
    return max(results, key=lambda r: r[1]["completion"])


def train(
    config: DaggerConfig,
    out_dir: Path,
    on_progress: Callable[[str, int, int], None] | None = None,
) -> tuple[AllocatorNet, list[dict[str, Any]]]:
    """Run DAgger; keep the iteration that validates best; write the checkpoint to `out_dir`."""
    import torch

    torch.set_num_threads(max(1, config.jobs))
    started = time.monotonic()
    data: list[Sample] = []
    history: list[dict[str, Any]] = []
    net: AllocatorNet | None = None
    best: tuple[float, AllocatorNet | None, int, float] = (-math.inf, None, -1, 0.0)
    margin = 0.0
    ctx = get_context("spawn")
    with ProcessPoolExecutor(max_workers=config.jobs, mp_context=ctx) as pool:
        for it in range(config.iterations):
            futures = [
                pool.submit(collect_episode, config, it, e, net if it > 0 else None, margin)
                for e in range(config.episodes_per_iteration)
            ]
            completions, dropped = [], 0
            for done, fut in enumerate(futures, 1):
                samples, lost, metrics, _, _ = fut.result()
                data.extend(samples)
                dropped += lost
                completions.append(metrics.completion_rate)
                if on_progress is not None:
                    on_progress(f"iteration {it} episodes", done, len(futures))
            net, loss = fit(data, config, config.seed * 1000 + it)
            margin, val = tune_stop_margin(net, config)
            score = val["completion"]
            row = {
                "iteration": it,
                "beta": config.beta(it),
                "samples": len(data),
                "labels_dropped": dropped,
                "mixture_completion": float(np.mean(completions)),
                "loss": loss,
                "stop_margin": margin,
                "validation": val,
                "wall_s": time.monotonic() - started,
            }
            history.append(row)
            log.info("dagger iteration %d: %s", it, row)
            if score > best[0]:
                best = (score, net, it, margin)
    assert best[1] is not None  # iterations >= 1
    provenance = {
        "stop_margin": best[3],
        "config": asdict(config),
        "history": history,
        "chosen_iteration": best[2],
        "wall_s": time.monotonic() - started,
    }
    save(best[1], out_dir, provenance)
    return best[1], history
