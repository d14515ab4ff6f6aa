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
        profile: Annotated[str, typer.Option("--profile", help="Sweep to run: quick.")] = "quick",
        out: Annotated[
            Path, typer.Option("--out", help="Results folder (episodes/, failed/, sweep.json, summary.md).")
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
    ) -> None:
        """Run a sweep: every job not finished in OUT, on a process pool or Ray (docs/experiments.md)."""
        from experiments.profiles import PROFILES, run_profile

        chosen = PROFILES.get(profile)
        if chosen is None:
            raise fail(f"unknown profile {profile!r} (profiles: {', '.join(PROFILES)})")
        try:
            report = run_profile(chosen, out, jobs or os.cpu_count() or 1, ray_address)
        except (RuntimeError, OSError) as e:
            raise fail(str(e)) from e
        typer.echo(
            f"{out}: {report.played} played, {report.skipped} already done, {len(report.failed)} failed "
            f"of {report.total} jobs in {report.wall_s:.0f} s"
        )
        if report.failed:
            raise typer.Exit(code=1)
