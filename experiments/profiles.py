"""Named sweeps: which policies, scenarios, fleet sizes and seeds a profile plays.

`quick` is the pipeline on a tiny budget (a handful of short episodes on validation
seeds): it exists so that the whole path — jobs, workers, result files, the summary —
can be run end to end in a test and in a minute by hand.
"""

from __future__ import annotations

import json
import platform
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from rich.console import Console

from experiments.baselines_table import table
from experiments.sweep import EPISODES, Job, SweepReport, code_version, grid, run_sweep


@dataclass(frozen=True)
class Profile:
    name: str
    description: str
    policies: tuple[str, ...]
    settings: tuple[tuple[str, int], ...]
    seeds: tuple[int, ...]
    reference: str  # the policy the summary pairs every other one with

    def jobs(self) -> list[Job]:
        return grid(self.policies, self.settings, self.seeds)


PROFILES: dict[str, Profile] = {
    p.name: p
    for p in (
        Profile(
            "quick",
            "greedy and a small re-planning GA on two scenarios at N = 3, validation seeds 100-101",
            ("greedy", "ga-replan:population=8,generations=4,replan_generations=2"),
            (("multi_constraint", 3), ("temporal", 3)),
            (100, 101),
            "greedy",
        ),
    )
}


def run_profile(
    profile: Profile,
    out: Path,
    workers: int | None = None,
    ray_address: str | None = None,
    console: Console | None = None,
) -> SweepReport:
    """Run the profile's sweep into `out` and write `out/sweep.json` and `out/summary.md`."""
    started = time.time()
    report = run_sweep(profile.jobs(), out, workers, ray_address, console)
    text, rows = table(
        list(profile.policies), list(profile.settings), list(profile.seeds), out / EPISODES, profile.reference
    )
    command = shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]])
    header = (
        f"# Sweep `{profile.name}`\n\n{profile.description}.\n\n"
        f"Command: `{command}`; code {code_version()}; "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime(started))}; "
        f"{platform.node()} ({platform.machine()}); {report.played} played, {report.skipped} already done, "
        f"{len(report.failed)} failed, in {report.wall_s:.0f} s.\n\n"
    )
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.md").write_text(header + text + "\n", encoding="utf-8")
    summary = {
        "profile": profile.name,
        "command": command,
        "code_version": code_version(),
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started)),
        "host": platform.node(),
        "backend": "ray" if ray_address is not None else "process-pool",
        "jobs": report.total,
        "played": report.played,
        "skipped": report.skipped,
        "failed": report.failed,
        "wall_s": report.wall_s,
        "rows": rows,
        "results": sorted(str(j.result_path(out).relative_to(out)) for j in profile.jobs()),
    }
    (out / "sweep.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return report
