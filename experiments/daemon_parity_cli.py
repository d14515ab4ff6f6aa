"""The daemon-parity table on a grid of one's own (`experiments.daemon_parity` for what it measures).

python -m experiments.daemon_parity_cli --seeds 1000-1004 --settings temporal:5 --out /tmp/d
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from rich.console import Console

from experiments.daemon_parity import DEFAULT_SPEEDUP, SETTINGS
from experiments.profiles import daemon_profile
from experiments.runner import run_profile


def _setting(text: str) -> tuple[str, int]:
    scenario, sep, n = text.partition(":")
    if not sep or not n.isdigit():
        raise argparse.ArgumentTypeError(f"expected SCENARIO:N, got {text!r}")
    return scenario, int(n)


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    from policies.registry import DEFAULT_POLICY

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="results folder (README.md, episodes/)")
    ap.add_argument("--seeds", default="1000-1019", help="seeds: 1000-1019, or 1000,1003")
    ap.add_argument("--settings", type=_setting, nargs="+", default=list(SETTINGS), help="SCENARIO:N …")
    ap.add_argument("--policy", default=DEFAULT_POLICY, help="a policy spec (default: the shipped one)")
    ap.add_argument("--speedup", type=float, default=DEFAULT_SPEEDUP, help="the daemon's mission s / wall s")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes (1: one episode at a time)")
    ap.add_argument("--ray-address", default=None, help="run on Ray: local, auto or HOST:PORT")
    return ap.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the parity profile on the grid the arguments give; 1 when a job failed."""
    from policies.sim.evaluate import parse_seeds

    args = parse_args(argv)
    seeds = tuple(parse_seeds(args.seeds))
    cli = ["python", "-m", "experiments.daemon_parity_cli", "--seeds", args.seeds, "--settings"]
    cli += [f"{s}:{n}" for s, n in args.settings]
    cli += ["--policy", args.policy, "--speedup", f"{args.speedup:g}"]
    profile = daemon_profile(args.policy, tuple(args.settings), seeds, args.speedup, cli=tuple(cli))
    report = run_profile(profile, args.out, args.jobs, args.ray_address)
    Console().print(
        f"{args.out}: {report.played} played, {report.skipped} already done, {len(report.failed)} failed "
        f"of {report.total} jobs in {report.wall_s:.0f} s"
    )
    return 1 if report.failed else 0


if __name__ == "__main__":
    sys.exit(main())
