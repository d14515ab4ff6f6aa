"""One joint macro decision: the AH-SMDP policy beside the greedy dispatcher, on real snapshots.

Snapshots: one episode of `--scenario` with N vehicles is played by the event
simulator with the greedy policy, and every `FleetSnapshot` it passes to
`decide()` is recorded. Then, `--repeats` times over those snapshots, in
episode order, in the same process and interleaved snapshot by snapshot:

- AH-SMDP, stage by stage: `featurize` (snapshot → observations and masks),
  `forward` (the agent network in numpy, GRU state carried from decision to
  decision), `decode` (`select_slots` with the conflict rule, then
  `slots_to_actions`); `pipeline` is their sum, one joint decision;
- AH-SMDP, `AhSmdpPolicy.decide()` end to end: the pipeline plus what the
  policy adds (the per-vehicle GRU state kept by vehicle id, and the micro
  network's speed choice for each new Serve);
- greedy: `GreedyPolicy.decide()`.

Reported per decision: median, p99 and mean (ms), and the ratios AH-SMDP / greedy;
then a JSON line. Weights: the shipped checkpoint (`policies.registry.PRETRAINED_POLICY`)
when it exists, else a randomly initialised network with the default `TrainConfig`
(the timing does not depend on the weights), written and loaded through the
checkpoint code like a trained one; the output says which. `--reference` also
times the pre-optimisation featurizer and decoder frozen in
tests/test_features_equivalence.py (same forward), for a before/after in one run.
`--clock cpu` times with the thread's CPU clock instead of the wall clock, which
a machine shared with other work disturbs less.

`--blas-threads` then times the AH-SMDP forward pass and `decide()` over the snapshots
with the BLAS library's default thread count (what a process got before
`policies.threads.limit_blas_threads`) and with the one thread the inference entry points
now set, in alternating whole passes (`--repeats` of each); a before/after in one run,
reported as medians, p99 and their ratio (docs/operations.md, "One BLAS thread at inference").

`--baselines SPEC …` (or `--baselines all`: every registered policy that loads) also
times each named policy's `decide()` on the same snapshots, in episode order, one
policy after another (`--baseline-repeats` passes; a stateful planner keeps its plan
between snapshots as in an episode, so a solver that reuses its plan when nothing
changed shows it); the clairvoyant oracle's one-off `plan_episode` is timed apart.

`--own [SPEC ...]` is another mode: each policy on ITS OWN episode's snapshots. Greedy's
snapshots are what greedy leaves (at N = 50 one free vehicle at the median); a policy that
leaves more vehicles free, or holds them, meets other epochs. So each named policy (none
named: `greedy` and the shipped `distilled:micro=pretrained`; `all`: as `--baselines all`)
plays one episode of `--scenario` with N vehicles, every snapshot it is asked about is
recorded, and then `--repeats` passes over its own snapshots, the policies taking turns
pass by pass, time a freshly loaded copy's `decide()` in episode order (its state, e.g. the
commitments it keeps, built up as in the episode). Each snapshot's memoised views are
dropped before every call, so a pass pays what the episode paid. One BLAS thread
(`policies.threads.limit_blas_threads`, as every inference entry point). Reported per
policy: the epochs, the free vehicles per epoch, median / p99 / mean ms of `decide()`, the
median's and p99's ratio to greedy on greedy's own snapshots, and the episode's own
`decide_cpu_s / decision_epochs`; then a JSON line.

Run:  .venv/bin/python benchmarks/bench_decision.py [--n 50] [--seed 0] [--repeats 5]
          [--scenario multi_constraint] [--reference] [--clock wall|cpu]
          [--baselines all | SPEC ...] [--baseline-repeats 1] [--blas-threads]
      .venv/bin/python benchmarks/bench_decision.py --own [all | SPEC ...] [--n 50] [--seed 3]
          [--repeats 5] [--clock cpu]
"""

from __future__ import annotations

import argparse
import functools
import gc
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mock_vehicle.scenarios import generate
from policies.ahsmdp.checkpoint import is_checkpoint, load_policy
from policies.ahsmdp.policy import AhSmdpPolicy
from policies.decode import select_slots, slots_to_actions
from policies.greedy import GreedyPolicy
from policies.interface import FleetSnapshot, MacroAction
from policies.observation import Observation, featurize
from policies.registry import PRETRAINED_POLICY
from policies.sim import EventSimulator

F32 = NDArray[np.float32]


class Recorder:
    """Greedy, keeping every snapshot it is asked about."""

    name = "greedy"

    def __init__(self) -> None:
        self.inner = GreedyPolicy()
        self.snapshots: list[FleetSnapshot] = []

    def reset(self, seed: int) -> None:
        self.inner.reset(seed)

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        self.snapshots.append(snapshot)
        return self.inner.decide(snapshot)


def collect_snapshots(scenario: str, n: int, seed: int) -> list[FleetSnapshot]:
    recorder = Recorder()
    EventSimulator(generate(scenario, n, seed), recorder, seed).run()
    return recorder.snapshots


def random_policy(scenario: str, n: int, seed: int, out_dir: Path) -> AhSmdpPolicy:
    """A randomly initialised AH-SMDP policy (default TrainConfig), through a checkpoint."""
    import torch  # only needed here

    from policies.agents.rnn_agent import RnnAgent
    from policies.ahsmdp.checkpoint import save_checkpoint
    from policies.ahsmdp.config import TrainConfig
    from policies.envs.smdp import EnvConfig
    from policies.learners.micro import MicroQNet
    from policies.micro import MICRO_OBS_DIM, N_MICRO_ACTIONS

    config = TrainConfig(env=EnvConfig(scenario=scenario, n=n), seed=seed)
    torch.manual_seed(seed)
    features = config.env.features
    agent = RnnAgent(features.obs_dim, features.n_actions, config.hidden_dim)
    micro = MicroQNet(MICRO_OBS_DIM, N_MICRO_ACTIONS, config.micro_hidden_dim)
    save_checkpoint(out_dir, config, {"agent": agent, "micro": micro}, {}, 0, 0.0, {}, "bench_decision")
    return _as_ahsmdp(load_policy(out_dir))


def _as_ahsmdp(policy: object) -> AhSmdpPolicy:
    # The stage-by-stage timing reads the AH-SMDP policy's parts (featurizer, agent, decoder).
    if not isinstance(policy, AhSmdpPolicy):
        raise TypeError(f"expected an AH-SMDP checkpoint, got {type(policy).__name__}")
    return policy


def load_ahsmdp(scenario: str, n: int, seed: int, tmp: Path) -> tuple[AhSmdpPolicy, str]:
    if is_checkpoint(PRETRAINED_POLICY):
        return _as_ahsmdp(load_policy(PRETRAINED_POLICY)), f"shipped checkpoint {PRETRAINED_POLICY}"
    return (
        random_policy(scenario, n, seed, tmp),
        f"randomly initialised network, default TrainConfig ({PRETRAINED_POLICY} not found)",
    )


Featurize = Callable[..., Observation]
Decode = Callable[..., Any]


def load_reference() -> tuple[Featurize, Decode, Decode]:
    """The frozen pre-optimisation featurize / select_slots / slots_to_actions."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    import test_features_equivalence as ref

    return ref.reference_featurize, ref.reference_select_slots, ref.reference_slots_to_actions


class Stats:
    def __init__(self) -> None:
        self.samples: dict[str, list[float]] = {}

    def add(self, name: str, seconds: float) -> None:
        self.samples.setdefault(name, []).append(seconds)

    def summary(self, name: str) -> dict[str, float]:
        xs = self.samples[name]
        return {
            "median_ms": statistics.median(xs) * 1e3,
            "p99_ms": float(np.percentile(xs, 99)) * 1e3,
            "mean_ms": statistics.fmean(xs) * 1e3,
        }


def _time_pipeline(
    args: argparse.Namespace,
    snapshots: list[FleetSnapshot],
    policy: AhSmdpPolicy,
    greedy: GreedyPolicy,
    reference: Any,
    clock: Callable[[], float],
) -> Stats:
    """Each stage of the AH-SMDP decision, its `decide()`, greedy's, and (with `reference`) the
    frozen pre-optimisation stages, timed on the same snapshots in episode order."""
    fcfg, agent = policy.features, policy.agent
    # Warm up (caches, first-call costs), then time.
    for snap in snapshots[: min(20, len(snapshots))]:
        policy.decide(snap)
        greedy.decide(snap)
    stats = Stats()
    gc.collect()
    for _ in range(args.repeats):
        policy.reset(args.seed)
        greedy.reset(args.seed)
        hidden: F32 = np.zeros((args.n, agent.hidden_dim), dtype=np.float32)
        ref_hidden = hidden
        for snap in snapshots:
            ids, now = snap.fleet.ids, snap.time_s
            t0 = clock()
            obs = featurize(snap, fcfg)
            t1 = clock()
            q, hidden = agent.forward(obs.obs, hidden)
            t2 = clock()
            slots_to_actions(select_slots(q, obs, fcfg), obs, ids, now, fcfg)
            t3 = clock()
            policy.decide(snap)
            t4 = clock()
            greedy.decide(snap)
            t5 = clock()
            stats.add("featurize", t1 - t0)
            stats.add("forward", t2 - t1)
            stats.add("decode", t3 - t2)
            stats.add("pipeline", t3 - t0)
            stats.add("decide", t4 - t3)
            stats.add("greedy", t5 - t4)
            if reference is not None:
                ref_featurize, ref_select, ref_to_actions = reference
                r0 = clock()
                robs = ref_featurize(snap, fcfg)
                r1 = clock()
                rq, ref_hidden = agent.forward(robs.obs, ref_hidden)
                r2 = clock()
                ref_to_actions(ref_select(rq, robs, fcfg), robs, ids, now, fcfg)
                r3 = clock()
                stats.add("ref_featurize", r1 - r0)
                stats.add("ref_forward", r2 - r1)
                stats.add("ref_decode", r3 - r2)
                stats.add("ref_pipeline", r3 - r0)
    return stats


def _report_pipeline(
    stats: Stats, with_reference: bool
) -> tuple[dict[str, dict[str, float]], dict[str, float]]:
    """Print the per-stage table and the ratios to greedy; return both."""
    rows = [
        ("featurize", "AH-SMDP  featurize"),
        ("forward", "AH-SMDP  forward"),
        ("decode", "AH-SMDP  decode"),
        ("pipeline", "AH-SMDP  pipeline (sum)"),
        ("decide", "AH-SMDP  policy.decide()"),
        ("greedy", "greedy   policy.decide()"),
    ]
    if with_reference:
        rows += [
            ("ref_featurize", "before   featurize"),
            ("ref_forward", "before   forward"),
            ("ref_decode", "before   decode"),
            ("ref_pipeline", "before   pipeline (sum)"),
        ]
    table = {key: stats.summary(key) for key, _ in rows}
    print(f"\n  {'per decision':<26} {'median ms':>10} {'p99 ms':>10} {'mean ms':>10}")
    for key, label in rows:
        s = table[key]
        print(f"  {label:<26} {s['median_ms']:>10.3f} {s['p99_ms']:>10.3f} {s['mean_ms']:>10.3f}")
    g = table["greedy"]
    ratios = {
        f"{key}_over_greedy_{m}": table[key][f"{m}_ms"] / g[f"{m}_ms"]
        for key in ("pipeline", "decide")
        for m in ("median", "p99")
    }
    print(
        f"\n  AH-SMDP / greedy, median: pipeline {ratios['pipeline_over_greedy_median']:.2f}x, "
        f"decide() {ratios['decide_over_greedy_median']:.2f}x; p99: pipeline "
        f"{ratios['pipeline_over_greedy_p99']:.2f}x, decide() {ratios['decide_over_greedy_p99']:.2f}x"
    )
    pipe = table["pipeline"]["median_ms"]
    print(f"  pipeline median {pipe:.3f} ms vs paper ~0.48 ms, target <= 0.2 ms")
    if with_reference:
        speedup = table["ref_featurize"]["median_ms"] / table["featurize"]["median_ms"]
        print(f"  featurize speed-up over the frozen reference (median): {speedup:.2f}x")
    return table, ratios


def run(args: argparse.Namespace) -> dict[str, Any]:
    clock = time.perf_counter if args.clock == "wall" else time.thread_time
    started = time.perf_counter()
    snapshots = collect_snapshots(args.scenario, args.n, args.seed)
    collect_s = time.perf_counter() - started
    with tempfile.TemporaryDirectory() as tmp:
        policy, weights = load_ahsmdp(args.scenario, args.n, args.seed, Path(tmp))
    greedy = GreedyPolicy()
    reference = load_reference() if args.reference else None
    free_counts = [int(s.fleet.free.sum()) for s in snapshots]
    print(f"scenario={args.scenario} N={args.n} seed={args.seed} clock={args.clock}")
    print(f"AH-SMDP weights: {weights}")
    print(
        f"snapshots: {len(snapshots)} from one greedy episode ({collect_s:.1f} s), free vehicles per "
        f"snapshot: median {statistics.median(free_counts):g}, max {max(free_counts)}; "
        f"repeats {args.repeats} -> {len(snapshots) * args.repeats} decisions each"
    )
    stats = _time_pipeline(args, snapshots, policy, greedy, reference, clock)
    table, ratios = _report_pipeline(stats, reference is not None)
    specs = getattr(args, "baselines", None) or []
    baselines = time_baselines(args, snapshots, specs, clock) if specs else {}
    blas = time_blas_threads(args, snapshots, clock) if getattr(args, "blas_threads", False) else {}
    return {
        **({"baselines": baselines} if baselines else {}),
        **({"blas": blas} if blas else {}),
        "bench": "decision",
        "scenario": args.scenario,
        "n": args.n,
        "seed": args.seed,
        "clock": args.clock,
        "weights": "checkpoint" if weights.startswith("shipped") else "random",
        "snapshots": len(snapshots),
        "decisions": len(snapshots) * args.repeats,
        **{f"{key}_{m}": round(v, 4) for key, s in table.items() for m, v in s.items()},
        **{k: round(v, 3) for k, v in ratios.items()},
    }


def time_blas_threads(
    args: argparse.Namespace, snapshots: list[FleetSnapshot], clock: Callable[[], float]
) -> dict[str, float]:
    """The forward pass and `decide()` with the default BLAS threads and with one, in
    alternating passes over the snapshots (each setting its own policy and GRU state)."""
    from threadpoolctl import ThreadpoolController

    from policies.threads import INFERENCE_BLAS_THREADS, blas_threads

    controller = ThreadpoolController()
    default = blas_threads() or 1
    settings = {"default": default, "one": INFERENCE_BLAS_THREADS}
    with tempfile.TemporaryDirectory() as tmp:
        policies = {k: load_ahsmdp(args.scenario, args.n, args.seed, Path(tmp))[0] for k in settings}
    fcfg = policies["default"].features
    stats = Stats()
    for snap in snapshots[: min(20, len(snapshots))]:  # warm-up, as above
        for key, threads in settings.items():
            with controller.limit(limits=threads, user_api="blas"):
                policies[key].decide(snap)
    gc.collect()
    for _ in range(args.repeats):
        # Whole passes, the settings alternating: within a pass the thread pool behaves as in a
        # process that keeps one setting (switching it per call would disturb its threads).
        for key, threads in settings.items():
            policy = policies[key]
            policy.reset(args.seed)
            hidden = np.zeros((args.n, policy.agent.hidden_dim), dtype=np.float32)
            with controller.limit(limits=threads, user_api="blas"):
                for snap in snapshots:
                    obs = featurize(snap, fcfg)
                    t0 = clock()
                    _, hidden = policy.agent.forward(obs.obs, hidden)
                    t1 = clock()
                    policy.decide(snap)
                    t2 = clock()
                    stats.add(f"forward_{key}", t1 - t0)
                    stats.add(f"decide_{key}", t2 - t1)
    out: dict[str, float] = {"blas_threads_default": default, "blas_threads_one": settings["one"]}
    print(f"\n  BLAS threads: default {default} vs {settings['one']} (alternate passes, {args.clock} clock)")
    print(f"  {'per decision':<26} {'median ms':>10} {'p99 ms':>10} {'mean ms':>10}")
    for stage in ("forward", "decide"):
        for key, threads in settings.items():
            summary = stats.summary(f"{stage}_{key}")
            out.update({f"{stage}_{key}_{m}": round(v, 4) for m, v in summary.items()})
            label = f"AH-SMDP  {stage}, {threads} thread{'s' if threads > 1 else ''}"
            print(
                f"  {label:<26} {summary['median_ms']:>10.3f} {summary['p99_ms']:>10.3f} "
                f"{summary['mean_ms']:>10.3f}"
            )
        ratios = {m: out[f"{stage}_default_{m}_ms"] / out[f"{stage}_one_{m}_ms"] for m in ("median", "p99")}
        out.update({f"{stage}_default_over_one_{m}": round(r, 2) for m, r in ratios.items()})
        print(f"  {stage}: default / one thread: median {ratios['median']:.2f}x, p99 {ratios['p99']:.2f}x")
    return out


def baseline_specs(names: list[str]) -> list[str]:
    """`all` expands to every registered name that loads (greedy+micro with the shipped checkpoint)."""
    if names != ["all"]:
        return names
    from policies.registry import REGISTRY, is_available

    return [f"{n}:pretrained" if n == "greedy+micro" else n for n in REGISTRY if is_available(n)]


def time_baselines(
    args: argparse.Namespace, snapshots: list[FleetSnapshot], specs: list[str], clock: Callable[[], float]
) -> dict[str, dict[str, float]]:
    """Per policy: median, p99 and mean ms of `decide()` over the snapshots, and the ratio to greedy."""
    from policies.registry import load

    scenario = generate(args.scenario, args.n, args.seed)
    repeats = getattr(args, "baseline_repeats", 1)
    out: dict[str, dict[str, float]] = {}
    print(f"\n  {'decide() per snapshot':<34} {'median ms':>10} {'p99 ms':>10} {'mean ms':>10}")
    for spec in baseline_specs(specs):
        policy = load(spec)
        stats = Stats()
        plan_s = 0.0
        for _ in range(repeats):
            policy.reset(args.seed)
            planner = getattr(policy, "plan_episode", None)
            if planner is not None:  # the oracle plans the whole episode once, up front
                t0 = clock()
                planner(scenario)
                plan_s = clock() - t0
            for snap in snapshots:
                t0 = clock()
                policy.decide(snap)
                stats.add(spec, clock() - t0)
        out[spec] = {k: round(v, 4) for k, v in stats.summary(spec).items()}
        if planner is not None:
            out[spec]["plan_episode_s"] = round(plan_s, 3)
        s = out[spec]
        extra = f"  (+ plan_episode {plan_s:.1f} s)" if planner is not None else ""
        print(f"  {spec:<34} {s['median_ms']:>10.3f} {s['p99_ms']:>10.3f} {s['mean_ms']:>10.3f}{extra}")
    return out


OWN_DEFAULT = ("greedy", "distilled:micro=pretrained")


class Recording:
    """A policy, keeping every snapshot it is asked about."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy
        self.name = str(policy.name)
        self.snapshots: list[FleetSnapshot] = []

    def reset(self, seed: int) -> None:
        self.policy.reset(seed)

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        self.snapshots.append(snapshot)
        result: Mapping[str, MacroAction] = self.policy.decide(snapshot)
        return result


_MEMOISED = tuple(k for k, v in vars(FleetSnapshot).items() if isinstance(v, functools.cached_property))


def forget_views(snapshot: FleetSnapshot) -> None:
    """Drop the snapshot's memoised views (`functools.cached_property`), so that a replayed
    `decide()` builds them again, as it did in the episode."""
    for key in _MEMOISED:
        snapshot.__dict__.pop(key, None)


def own_specs(names: list[str]) -> list[str]:
    """The policies of `--own`: greedy first (the ratios' reference), then those named."""
    specs = baseline_specs(names) if names else list(OWN_DEFAULT)
    return ["greedy", *[s for s in specs if s != "greedy"]]


def time_own_episodes(args: argparse.Namespace, names: list[str]) -> dict[str, Any]:
    """Each policy's `decide()` on the snapshots of its own episode (see the module docstring)."""
    from policies.registry import load
    from policies.threads import limit_blas_threads

    limit_blas_threads()
    clock = time.perf_counter if args.clock == "wall" else time.thread_time
    scenario = generate(args.scenario, args.n, args.seed)
    specs = own_specs(names)
    episodes: dict[str, tuple[list[FleetSnapshot], float]] = {}
    for spec in specs:
        recording = Recording(load(spec))
        metrics = EventSimulator(scenario, recording, args.seed).run()
        per_epoch_ms = metrics.decide_cpu_s / max(metrics.decision_epochs, 1) * 1e3
        episodes[spec] = (recording.snapshots, per_epoch_ms)
    policies = {spec: load(spec) for spec in specs}
    stats = Stats()
    for spec, policy in policies.items():  # warm-up: first-call costs, caches
        policy.reset(args.seed)
        for snap in episodes[spec][0][:20]:
            policy.decide(snap)
    gc.collect()
    for _ in range(args.repeats):
        for spec, policy in policies.items():  # the policies take turns, pass by pass
            policy.reset(args.seed)
            planner = getattr(policy, "plan_episode", None)
            if planner is not None:
                planner(scenario)
            for snap in episodes[spec][0]:
                forget_views(snap)
                t0 = clock()
                policy.decide(snap)
                stats.add(spec, clock() - t0)
    return own_report(args, specs, episodes, stats)


def own_report(
    args: argparse.Namespace,
    specs: list[str],
    episodes: Mapping[str, tuple[list[FleetSnapshot], float]],
    stats: Stats,
) -> dict[str, Any]:
    print(
        f"scenario={args.scenario} N={args.n} seed={args.seed} clock={args.clock}, one BLAS thread, "
        f"{args.repeats} passes over each policy's own episode"
    )
    head = f"  {'decide() on its own snapshots':<34} {'epochs':>6} {'free':>5} {'median ms':>10}"
    print(f"{head} {'p99 ms':>8} {'mean ms':>8} {'x greedy':>9} {'p99 x':>6} {'episode ms':>11}")
    greedy = stats.summary("greedy")
    out: dict[str, Any] = {}
    for spec in specs:
        snaps, episode_ms = episodes[spec]
        s = stats.summary(spec)
        free = statistics.median(int(x.fleet.free.sum()) for x in snaps)
        row = {
            "epochs": len(snaps),
            "free_median": free,
            **{k: round(v, 4) for k, v in s.items()},
            "median_over_greedy": round(s["median_ms"] / greedy["median_ms"], 2),
            "p99_over_greedy": round(s["p99_ms"] / greedy["p99_ms"], 2),
            "episode_decide_ms_per_epoch": round(episode_ms, 4),
        }
        out[spec] = row
        print(
            f"  {spec:<34} {len(snaps):>6} {free:>5g} {s['median_ms']:>10.3f} {s['p99_ms']:>8.3f} "
            f"{s['mean_ms']:>8.3f} {row['median_over_greedy']:>8.2f}x {row['p99_over_greedy']:>5.2f}x "
            f"{episode_ms:>11.3f}"
        )
    return {
        "bench": "decision_own",
        "scenario": args.scenario,
        "n": args.n,
        "seed": args.seed,
        "clock": args.clock,
        "repeats": args.repeats,
        "policies": out,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--n", type=int, default=50, help="fleet size")
    parser.add_argument("--seed", type=int, default=0, help="scenario and episode seed")
    parser.add_argument("--repeats", type=int, default=5, help="passes over the recorded snapshots")
    parser.add_argument("--scenario", default="multi_constraint")
    parser.add_argument("--reference", action="store_true", help="also time the frozen pre-optimisation code")
    parser.add_argument("--clock", choices=("wall", "cpu"), default="wall")
    parser.add_argument("--baselines", nargs="*", default=[], help="policy specs to time, or 'all'")
    parser.add_argument("--baseline-repeats", type=int, default=1, help="passes for --baselines")
    parser.add_argument(
        "--blas-threads",
        action="store_true",
        help="also time forward and decide() with the default BLAS threads and with one, alternating",
    )
    parser.add_argument(
        "--own",
        nargs="*",
        default=None,
        help="each policy on its own episode's snapshots (none named: greedy and the shipped default)",
    )
    args = parser.parse_args()
    if args.own is not None:
        print(json.dumps(time_own_episodes(args, args.own)))
        return
    print(json.dumps(run(args)))


if __name__ == "__main__":
    main()
