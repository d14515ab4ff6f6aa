"""Every baseline against AH-SMDP (pretrained): the table of docs/baselines.md.

    nice -n 10 .venv/bin/python experiments/baselines_table.py --jobs 2 \
        --out experiments/results/baselines/table.md

Plays each policy on each setting (scenario, N) over the seeds (default: the fresh
test seeds 2000-2029), one episode per (policy, scenario, N, seed), and caches each
episode in the cache --cache names (one compressed file, `experiments.episode_cache`:
keyed on the policy resolved to its parameters and files, so a changed checkpoint is
played again), so a rerun plays only what is missing: run it again as baselines land.
Episodes of another code version are refused unless `--allow-stale`. A policy that
does not load yet (a module not built, a checkpoint not trained) is skipped, and the
output says so. `--fresh NAME` drops a
policy's cached episodes (after its code changed).

The table: completion (mean ± std over seeds), energy Wh, vehicles lost, invalid
actions, seconds of wall time per episode, and, paired with the reference policy on
the same seeds, the mean completion difference with its 95 % Student-t interval and
wins / ties / losses (policies.sim.paired).
"""

from __future__ import annotations

import argparse
import json
import shlex
import statistics
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from experiments.episode_cache import (
    CODE_VERSION,
    EpisodeCache,
    StaleCacheError,
    require_fresh,
    stamp,
    version_text,
)
from experiments.jobs import Job
from experiments.slugs import slug
from policies.registry import PolicyUnavailableError, UnknownPolicyError, load
from policies.sim.evaluate import parse_seeds
from policies.sim.metrics import EpisodeMetrics
from policies.sim.paired import PairedComparison, play_many

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_POLICIES = (
    "pretrained",
    "greedy",
    "greedy-fast",
    "greedy+micro:pretrained",
    "ortools",
    "pyvrp",
    "oracle",
    "ga",
    "ga-replan",
    "mappo",
    "ippo",
    "smdp",
)
DEFAULT_SETTINGS = ("multi_constraint:10", "temporal:10", "baseline:10", "multi_constraint:50")


def cached_metrics(cache: EpisodeCache, spec: str, scenario: str, n: int, seed: int) -> EpisodeMetrics | None:
    """The cached episode of exactly this policy (resolved: a changed checkpoint is another one)."""
    return cache.metrics(Job(spec, scenario, n, seed))


def write_cached(cache: EpisodeCache, spec: str, scenario: str, n: int, seed: int, m: EpisodeMetrics) -> None:
    job = Job(spec, scenario, n, seed)
    payload = {"policy": spec, "scenario": scenario, "n": n, "seed": seed, "commit": _commit()}
    cache.put(stamp(job, {**payload, "metrics": m.as_dict(), "command": job.command}))


_COMMIT: list[str] = []


def _commit() -> str:
    if not _COMMIT:
        try:
            out = subprocess.run(
                ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True, timeout=10
            )
            _COMMIT.append(out.stdout.strip() or "unknown")
        except (OSError, subprocess.SubprocessError):
            _COMMIT.append("unknown")
    return _COMMIT[0]


def available(specs: list[str]) -> tuple[list[str], dict[str, str]]:
    """The specs that load, and why each other one does not."""
    ok, skipped = [], {}
    for spec in specs:
        try:
            load(spec)
        except (UnknownPolicyError, PolicyUnavailableError, ValueError) as err:
            skipped[spec] = str(err)
            continue
        ok.append(spec)
    return ok, skipped


def parse_settings(items: list[str]) -> list[tuple[str, int]]:
    out = []
    for item in items:
        scenario, _, n = item.partition(":")
        if not n.isdigit():
            raise SystemExit(f"bad setting {item!r}: expected SCENARIO:N")
        out.append((scenario, int(n)))
    return out


def run_missing(
    specs: list[str], settings: list[tuple[str, int]], seeds: list[int], cache: EpisodeCache, jobs: int
) -> tuple[int, dict[str, str]]:
    """Play what the cache lacks, setting by setting (the cheap settings first, so a partial
    run has whole rows); a policy that raises is reported and dropped, the run goes on."""
    played, failed = 0, {}
    started = time.perf_counter()
    for scenario, n in settings:
        for spec in specs:
            if spec in failed:
                continue
            todo = [s for s in seeds if cached_metrics(cache, spec, scenario, n, s) is None]
            if not todo:
                continue
            print(f"{spec} {scenario} N={n}: {len(todo)} episodes ({jobs} worker(s))", flush=True)

            def done(
                i: int,
                m: EpisodeMetrics,
                spec: str = spec,
                scenario: str = scenario,
                n: int = n,
                todo: list[int] = todo,
            ) -> None:
                seed = todo[i]
                write_cached(cache, spec, scenario, n, seed, m)
                print(
                    f"  [{time.perf_counter() - started:7.0f} s] {spec} {scenario} N={n} seed {seed}: "
                    f"completion {m.completion_rate:.3f}, {m.energy_wh:.0f} Wh, {m.wall_s:.1f} s",
                    flush=True,
                )

            try:
                play_many([(spec, scenario, n, s) for s in todo], jobs, done)
            except Exception as err:  # one broken policy must not stop the others' rows
                failed[spec] = f"{type(err).__name__}: {err}"
                print(f"  {spec} failed: {failed[spec]}", flush=True)
            cache.flush()
            played += len(todo)
    return played, failed


def _fmt_ci(c: PairedComparison) -> tuple[str, str]:
    d = c.completion_diff
    w, t, lose = c.wins_ties_losses
    return f"{d.mean:+.3f} [{d.low:+.3f}, {d.high:+.3f}]", f"{w}/{t}/{lose}"


def table(
    specs: list[str], settings: list[tuple[str, int]], seeds: list[int], cache: EpisodeCache, reference: str
) -> tuple[str, list[dict[str, Any]]]:
    lines = [
        "| setting | policy | completion | energy Wh | lost | invalid | s / episode "
        f"| Δ completion vs {reference} (95 % t-CI) | W/T/L |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    rows: list[dict[str, Any]] = []
    for scenario, n in settings:
        runs = {spec: [cached_metrics(cache, spec, scenario, n, s) for s in seeds] for spec in specs}
        ref = runs.get(reference)
        for spec in specs:
            got = runs[spec]
            if any(m is None for m in got):
                lines.append(f"| {scenario} N={n} | {spec} | (missing episodes) | | | | | | |")
                continue
            ms = [m for m in got if m is not None]
            comp = [m.completion_rate for m in ms]
            delta, wtl = "", ""
            if ref is not None and spec != reference and all(m is not None for m in ref):
                c = PairedComparison(
                    spec, reference, scenario, n, tuple(seeds), tuple(ms), tuple(m for m in ref if m)
                )
                delta, wtl = _fmt_ci(c)
            row = {
                "scenario": scenario,
                "n": n,
                "policy": spec,
                "completion_mean": statistics.fmean(comp),
                "completion_std": statistics.stdev(comp) if len(comp) > 1 else 0.0,
                "energy_wh": statistics.fmean(m.energy_wh for m in ms),
                "vehicles_lost": sum(m.vehicles_lost for m in ms),
                "invalid_actions": sum(m.invalid_actions for m in ms),
                "wall_s_per_episode": statistics.fmean(m.wall_s for m in ms),
            }
            rows.append(row)
            lines.append(
                f"| {scenario} N={n} | {spec} | {row['completion_mean']:.3f} ± {row['completion_std']:.3f} "
                f"| {row['energy_wh']:.0f} | {row['vehicles_lost']} | {row['invalid_actions']} "
                f"| {row['wall_s_per_episode']:.1f} | {delta} | {wtl} |"
            )
    return "\n".join(lines), rows


def _parse(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policies", nargs="+", default=list(DEFAULT_POLICIES))
    ap.add_argument("--settings", nargs="+", default=list(DEFAULT_SETTINGS), help="SCENARIO:N ...")
    ap.add_argument("--seeds", default="2000-2029")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--reference", default="pretrained")
    ap.add_argument(
        "--cache",
        type=Path,
        default=ROOT / "experiments" / "results" / "baselines" / "episodes",
        help="the episode cache DIR/NAME, stored as DIR/NAME.jsonl.gz (experiments.episode_cache)",
    )
    ap.add_argument("--fresh", nargs="*", default=[], help="drop these policies' cached episodes first")
    ap.add_argument(
        "--allow-stale",
        action="store_true",
        help="use cached episodes of another code version (the table says which versions it holds)",
    )
    ap.add_argument("--out", type=Path, default=None, help="write the Markdown table (and a .json) here")
    ap.add_argument("--table-only", action="store_true", help="play nothing; tabulate what is cached")
    return ap.parse_args(argv)


def versions_note(versions: Mapping[str, int]) -> str:
    """The line a table starts with when its episodes are not all of this code version."""
    if set(versions) <= {CODE_VERSION}:
        return ""
    return f"Episodes of code versions {version_text(versions)}; this code is {CODE_VERSION}.\n\n"


def main() -> None:
    a = _parse()
    seeds = parse_seeds(a.seeds)
    settings = parse_settings(a.settings)
    cache = EpisodeCache(a.cache)
    for spec in a.fresh:
        cache.drop([name for name in cache.records if name.startswith(f"{slug(spec)}/")])
    specs, skipped = available(a.policies)
    for spec, why in skipped.items():
        print(f"skipped {spec}: {why}", flush=True)
    wanted = [Job(spec, scenario, n, s) for spec in specs for scenario, n in settings for s in seeds]
    try:
        require_fresh(cache, wanted, a.allow_stale)
    except StaleCacheError as err:
        raise SystemExit(str(err)) from err
    started = time.perf_counter()
    played, failed = (0, {}) if a.table_only else run_missing(specs, settings, seeds, cache, a.jobs)
    skipped.update({spec: f"failed while playing: {why}" for spec, why in failed.items()})
    wall = time.perf_counter() - started
    text, rows = table(specs, settings, seeds, cache, a.reference)
    text = versions_note(cache.versions(wanted)) + text
    command = "python " + " ".join(shlex.quote(x) for x in sys.argv)
    footer = (
        f"\nSeeds {a.seeds} ({len(seeds)} per setting); played {played} episodes in {wall:.0f} s "
        f"with {a.jobs} worker(s); skipped: {', '.join(skipped) or 'none'}.\nCommand: `{command}`\n"
    )
    print(text + footer)
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(text + "\n" + footer)
        summary = {"command": command, "seeds": seeds, "skipped": skipped, "rows": rows, "wall_s": wall}
        a.out.with_suffix(".json").write_text(json.dumps(summary, indent=2) + "\n")


if __name__ == "__main__":
    main()
