"""One-off: the per-episode JSON files of before into one episode cache per folder, and a check.

    python -m experiments.migrate_episode_cache migrate      # episodes/**.json -> episodes.jsonl.gz
    python -m experiments.migrate_episode_cache check        # every shipped table from the caches

Until this migration every table and sweep kept one JSON file per episode under an `episodes/`
folder (15,000 tracked files). `migrate` reads each folder of `FOLDERS` and writes its records
to the cache beside it (`<folder>.jsonl.gz`, `experiments.episode_cache`), played by nothing
new: each record keeps its payload (commit, metrics, command) and gets the code version
`legacy`, since what played it was not recorded as a code version; its identity (the policy
resolved to its parameters and files) is resolved at migration, and says so
(`legacy.identity_resolved`). The folders themselves are then removed by hand (`git rm -r`).

`check` rebuilds every table that `experiments/results/` ships with a `Command:` of
`experiments/baselines_table.py` or `experiments.distilled_ablations` from the caches (with
stale episodes allowed, as legacy ones are) and compares its table lines with the shipped
file's, and rewrites each shipped profile report (`reports/*/README.md`) from its cache into a
scratch copy and compares everything below the header. It prints one line per table and
returns 1 if any differs.
"""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import shutil
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from experiments.daemon_parity import DaemonJob
from experiments.episode_cache import LEGACY, EpisodeCache, cache_file, stamp
from experiments.evrptw_bench import EvrptwJob
from experiments.jobs import Job

log = logging.getLogger(__name__)
ROOT = Path(__file__).resolve().parents[1]
FOLDERS = (
    "experiments/results/baselines/episodes",
    "experiments/results/validation/episodes",
    "reports/paper/episodes",
    "reports/evrptw/episodes",
    "reports/daemon/episodes",
)
REPORTS = ("paper", "evrptw", "daemon")


def job_of(name: str, payload: dict[str, Any]) -> Job | EvrptwJob | DaemonJob:
    """The job a legacy file was the result of (its path under episodes/ is the job's key)."""
    first = name.split("/", 1)[0]
    if "instance" in payload:
        return EvrptwJob(payload["policy"], payload["instance"], payload["release"], int(payload["seed"]))
    if payload.get("engine") == "daemon":
        speedup = float(first.removeprefix("daemon-").removesuffix("x"))
        return DaemonJob(
            payload["policy"], payload["scenario"], int(payload["n"]), int(payload["seed"]), speedup
        )
    plain = Job(payload["policy"], payload["scenario"], int(payload["n"]), int(payload["seed"]))
    return plain if plain.key == name else Job(plain.policy, plain.scenario, plain.n, plain.seed, label=first)


def migrate_folder(folder: Path) -> tuple[int, list[str]]:
    """Write `folder`'s JSON files as one cache; (records written, files not readable or not a job's)."""
    records: list[dict[str, Any]] = []
    bad: list[str] = []
    for path in sorted(folder.rglob("*.json")):
        name = str(path.relative_to(folder).with_suffix(""))
        try:
            payload = json.loads(path.read_text(encoding="utf-8"))
            job = job_of(name, payload)
        except (OSError, ValueError, KeyError, TypeError) as err:
            bad.append(f"{path}: {err}")
            continue
        if job.key != name:
            bad.append(f"{path}: its job's key is {job.key}")
            continue
        record = stamp(job, payload, LEGACY)
        record["legacy"] = {"file": str(path.relative_to(ROOT)), "identity_resolved": "at migration"}
        records.append(record)
    cache = EpisodeCache(folder)
    cache.records = {r["name"]: r for r in records}
    cache.flush()
    return len(records), bad


def _table_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("|")]


def _command(md: Path) -> list[str] | None:
    for line in md.read_text(encoding="utf-8").splitlines():
        if line.startswith("Command: `") and line.endswith("`"):
            return shlex.split(line.removeprefix("Command: `").removesuffix("`"))
    return None


def check_baselines_table(md: Path, argv: list[str]) -> bool:
    from experiments import baselines_table as bt
    from policies.sim.evaluate import parse_seeds

    a = bt._parse([x for x in argv if x not in ("--table-only",)])
    specs, _ = bt.available(a.policies)
    cache = EpisodeCache(a.cache if a.cache.is_absolute() else ROOT / a.cache)
    text, _ = bt.table(specs, bt.parse_settings(a.settings), parse_seeds(a.seeds), cache, a.reference)
    return _table_lines(text) == _table_lines(md.read_text(encoding="utf-8"))


def check_distilled_ablations(md: Path, argv: list[str]) -> bool:
    from experiments import distilled_ablations as da

    with tempfile.TemporaryDirectory() as scratch:
        out = Path(scratch) / "table.md"
        args = [x for x in argv if x not in ("--table-only",)]
        if "--out" in args:
            args[args.index("--out") + 1] = str(out)
        else:
            args += ["--out", str(out)]
        da.main([*args, "--table-only", "--allow-stale"])
        return _table_lines(out.read_text(encoding="utf-8")) == _table_lines(md.read_text(encoding="utf-8"))


def check_report(name: str) -> bool:
    """Rewrite reports/NAME/README.md from its cache in a scratch copy; the same below its header?"""
    from experiments.profiles import PROFILES
    from experiments.report import RunInfo, write_report
    from experiments.sweep import SweepReport

    shipped = ROOT / "reports" / name
    with tempfile.TemporaryDirectory() as scratch:
        copy = Path(scratch) / name
        # Checkpoints are found by content, so the copy's trained ones are the same policies.
        shutil.copytree(shipped, copy, ignore=shutil.ignore_patterns("episodes"))
        write_report(PROFILES[name], copy, SweepReport(total=0), RunInfo(0.0, "check"))
        new = (copy / "README.md").read_text(encoding="utf-8")
    return _after_header(new) == _after_header((shipped / "README.md").read_text(encoding="utf-8"))


def _after_header(text: str) -> list[str]:
    lines = text.splitlines()
    start = next((i for i, line in enumerate(lines) if line.startswith("## ")), len(lines))
    return lines[start:]


def check() -> int:
    failed = 0
    for md in sorted((ROOT / "experiments" / "results").rglob("*.md")):
        argv = _command(md)
        if argv is None:
            continue
        if "experiments/baselines_table.py" in argv[:2]:
            same = check_baselines_table(md, argv[2:])
        elif "experiments.distilled_ablations" in argv[:3]:
            same = check_distilled_ablations(md, argv[3:])
        else:
            continue
        failed += not same
        print(f"{'same' if same else 'DIFFERS'}  {md.relative_to(ROOT)}", flush=True)
    for name in REPORTS:
        same = check_report(name)
        failed += not same
        print(f"{'same' if same else 'DIFFERS'}  reports/{name}/README.md (below its header)", flush=True)
    return 1 if failed else 0


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("step", choices=("migrate", "check"))
    a = ap.parse_args(argv)
    if a.step == "check":
        return check()
    for folder in FOLDERS:
        path = ROOT / folder
        if not path.is_dir():
            print(f"{folder}: not there (migrated already?)")
            continue
        written, bad = migrate_folder(path)
        print(f"{folder}: {written} episodes -> {cache_file(path).relative_to(ROOT)}")
        for line in bad:
            print(f"  not migrated: {line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
