"""The `experiments` command: run a named sweep (experiments.profiles) into a folder."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import typer

Fail = Callable[[str], typer.Exit]

# The options, declared once here so the command reads as what it does.
ProfileOption = Annotated[
    str,
    typer.Option(
        "--profile",
        help=(
            "Sweep to run: quick (minutes), paper (hours), evrptw (the E-VRPTW benchmark, "
            "about 35 min of one core), "
            "daemon (the daemon flying mock vehicles beside the event engine, paired: ~40 min) "
            "or daemon-smoke (one pair)."
        ),
    ),
]
OutOption = Annotated[
    Path | None,
    typer.Option(
        "--out",
        help="Results folder (README.md and figures, episodes.jsonl.gz, train/, failed/, "
        "sweep.json); default: a new folder experiments-out/PROFILE-TIME. A folder holding "
        "another profile's report is refused.",
    ),
]
JobsOption = Annotated[
    int | None, typer.Option("--jobs", min=1, help="Worker processes (default: all cores).")
]
RayOption = Annotated[
    str | None,
    typer.Option(
        "--ray-address",
        help="Run the jobs on Ray: 'local' (a local instance), 'auto' or HOST:PORT "
        "(needs the ray extra: pip install 'uavsched\\[ray]').",
    ),
]
ReuseOption = Annotated[
    Path | None,
    typer.Option(
        "--reuse",
        help="Copy in the episodes this cache already holds for the same jobs (a "
        "baselines_table.py cache such as experiments/results/baselines/episodes, or another "
        "sweep's folder) instead of playing them again; the report counts them.",
    ),
]
OnlyOption = Annotated[
    list[str] | None,
    typer.Option(
        "--only",
        help="Run only this table of the profile (repeatable; e.g. --only scenarios --only scale). "
        "The report still covers every table.",
    ),
]
TrainOption = Annotated[
    bool,
    typer.Option(
        "--train/--no-train",
        help="--no-train: start no training; play only the checkpoints already trained "
        "(to report a sweep whose trainings are not all done).",
    ),
]
StaleOption = Annotated[
    bool,
    typer.Option(
        "--allow-stale",
        help="Use cached episodes played by another code version instead of refusing them "
        "(the report's header then lists the versions it was built from).",
    ),
]


def register(app: typer.Typer, fail: Fail) -> None:
    @app.command()
    def experiments(
        profile: ProfileOption = "quick",
        out: OutOption = None,
        jobs: JobsOption = None,
        ray_address: RayOption = None,
        reuse: ReuseOption = None,
        only: OnlyOption = None,
        train: TrainOption = True,
        allow_stale: StaleOption = False,
    ) -> None:
        """Run a sweep: every job not finished in OUT, on a process pool or Ray (docs/experiments.md)."""
        from experiments.profiles import PROFILES
        from experiments.runner import run_profile

        chosen = PROFILES.get(profile)
        if chosen is None:
            raise fail(f"unknown profile {profile!r} (profiles: {', '.join(PROFILES)})")
        try:
            report = run_profile(
                chosen, out, jobs, ray_address, reuse=reuse, only=only, train=train, allow_stale=allow_stale
            )
        except (RuntimeError, OSError, ValueError) as e:
            raise fail(str(e)) from e
        typer.echo(
            f"{report.out}: {report.played} played, {report.skipped} already done, "
            f"{len(report.failed)} failed of {report.total} jobs in {report.wall_s:.0f} s"
        )
        if report.failed:
            raise typer.Exit(code=1)
