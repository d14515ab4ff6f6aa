"""The `experiments` command: run a named sweep (experiments.profiles) into a folder."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import typer

Fail = Callable[[str], typer.Exit]


def register(app: typer.Typer, fail: Fail) -> None:
    @app.command()
    def experiments(
        profile: Annotated[
            str,
            typer.Option(
                "--profile",
                help=(
                    "Sweep to run: quick (minutes), paper (hours), evrptw (the E-VRPTW benchmark, hours), "
                    "daemon (the daemon flying mock vehicles beside the event engine, paired: ~40 min) "
                    "or daemon-smoke (one pair)."
                ),
            ),
        ] = "quick",
        out: Annotated[
            Path,
            typer.Option(
                "--out",
                help="Results folder (README.md and figures, episodes/, train/, failed/, sweep.json).",
            ),
        ] = Path("reports"),
        jobs: Annotated[
            int | None, typer.Option("--jobs", min=1, help="Worker processes (default: all cores).")
        ] = None,
        ray_address: Annotated[
            str | None,
            typer.Option(
                "--ray-address",
                help="Run the jobs on Ray: 'local' (a local instance), 'auto' or HOST:PORT "
                "(needs the uavsched[ray] extra).",
            ),
        ] = None,
        reuse: Annotated[
            Path | None,
            typer.Option(
                "--reuse",
                help="Copy in episode results this folder already holds (a baselines_table.py cache, or "
                "another sweep's episodes/) instead of playing them again; the report counts them.",
            ),
        ] = None,
        only: Annotated[
            list[str] | None,
            typer.Option(
                "--only",
                help="Run only this table of the profile (repeatable; e.g. --only scenarios --only scale). "
                "The report still covers every table.",
            ),
        ] = None,
        train: Annotated[
            bool,
            typer.Option(
                "--train/--no-train",
                help="--no-train: start no training; play only the checkpoints already trained "
                "(to report a sweep whose trainings are not all done).",
            ),
        ] = True,
    ) -> None:
        """Run a sweep: every job not finished in OUT, on a process pool or Ray (docs/experiments.md)."""
        from experiments.profiles import PROFILES, run_profile

        chosen = PROFILES.get(profile)
        if chosen is None:
            raise fail(f"unknown profile {profile!r} (profiles: {', '.join(PROFILES)})")
        try:
            report = run_profile(
                chosen, out, jobs or os.cpu_count() or 1, ray_address, reuse=reuse, only=only, train=train
            )
        except (RuntimeError, OSError, ValueError) as e:
            raise fail(str(e)) from e
        typer.echo(
            f"{out}: {report.played} played, {report.skipped} already done, {len(report.failed)} failed "
            f"of {report.total} jobs in {report.wall_s:.0f} s"
        )
        if report.failed:
            raise typer.Exit(code=1)
