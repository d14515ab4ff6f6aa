"""Every baseline against AH-SMDP (pretrained): the table of docs/baselines.md.

    nice -n 10 .venv/bin/python experiments/baselines_table.py --jobs 2 \
        --out experiments/results/baselines/table.md

Plays each policy on each setting (scenario, N) over the seeds (default: the fresh
test seeds 2000-2029), one episode per (policy, scenario, N, seed), and caches each
episode's metrics as JSON under --cache, so a rerun plays only what is missing: run
it again as baselines land. A policy that does not load yet (a module not built, a
checkpoint not trained) is skipped, and the output says so. `--fresh NAME` drops a
policy's cached episodes (after its code changed).

The table: completion (mean ± std over seeds), energy Wh, vehicles lost, invalid
actions, seconds of wall time per episode, and, paired with the reference policy on
the same seeds, the mean completion difference with its 95 % Student-t interval and
wins / ties / losses (policies.sim.paired).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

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


def slug(spec: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.+-]", "_", spec)


def cache_path(cache: Path, spec: str, scenario: str, n: int, seed: int) -> Path:
    return cache / slug(spec) / f"{scenario}-n{n}-s{seed}.json"


def read_cached(path: Path) -> EpisodeMetrics | None:
    try:
        raw = json.loads(path.read_text())
        return EpisodeMetrics(**raw["metrics"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def write_cached(path: Path, spec: str, scenario: str, n: int, seed: int, m: EpisodeMetrics) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "policy": spec,
        "scenario": scenario,
        "n": n,
        "seed": seed,
        "commit": _commit(),
        "metrics": m.as_dict(),
    }
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(payload) + "\n")
    os.replace(tmp, path)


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
    specs: list[str], settings: list[tuple[str, int]], seeds: list[int], cache: Path, jobs: int
) -> tuple[int, dict[str, str]]:
    """Play what the cache lacks, setting by setting (the cheap settings first, so a partial
    run has whole rows); a policy that raises is reported and dropped, the run goes on."""
    played, failed = 0, {}
    started = time.perf_counter()
    for scenario, n in settings:
        for spec in specs:
            if spec in failed:
                continue
            todo = [s for s in seeds if read_cached(cache_path(cache, spec, scenario, n, s)) is None]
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
                write_cached(cache_path(cache, spec, scenario, n, seed), spec, scenario, n, seed, m)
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
            played += len(todo)
    return played, failed


def _fmt_ci(c: PairedComparison) -> tuple[str, str]:
    d = c.completion_diff
    w, t, lose = c.wins_ties_losses
    return f"{d.mean:+.3f} [{d.low:+.3f}, {d.high:+.3f}]", f"{w}/{t}/{lose}"


def table(
    specs: list[str], settings: list[tuple[str, int]], seeds: list[int], cache: Path, reference: str
) -> tuple[str, list[dict[str, Any]]]:
    lines = [
        "| setting | policy | completion | energy Wh | lost | invalid | s / episode "
        f"| Δ completion vs {reference} (95 % t-CI) | W/T/L |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    rows: list[dict[str, Any]] = []
    for scenario, n in settings:
        runs = {spec: [read_cached(cache_path(cache, spec, scenario, n, s)) for s in seeds] for spec in specs}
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policies", nargs="+", default=list(DEFAULT_POLICIES))
    ap.add_argument("--settings", nargs="+", default=list(DEFAULT_SETTINGS), help="SCENARIO:N ...")
    ap.add_argument("--seeds", default="2000-2029")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--reference", default="pretrained")
    ap.add_argument("--cache", type=Path, default=ROOT / "experiments" / "results" / "baselines" / "episodes")
    ap.add_argument("--fresh", nargs="*", default=[], help="drop these policies' cached episodes first")
    ap.add_argument("--out", type=Path, default=None, help="write the Markdown table (and a .json) here")
    ap.add_argument("--table-only", action="store_true", help="play nothing; tabulate what is cached")
    a = ap.parse_args()
    seeds = parse_seeds(a.seeds)
    settings = parse_settings(a.settings)
    for spec in a.fresh:
        shutil.rmtree(a.cache / slug(spec), ignore_errors=True)
    specs, skipped = available(a.policies)
    for spec, why in skipped.items():
        print(f"skipped {spec}: {why}", flush=True)
    started = time.perf_counter()
    played, failed = (0, {}) if a.table_only else run_missing(specs, settings, seeds, a.cache, a.jobs)
    skipped.update({spec: f"failed while playing: {why}" for spec, why in failed.items()})
    wall = time.perf_counter() - started
    text, rows = table(specs, settings, seeds, a.cache, a.reference)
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
