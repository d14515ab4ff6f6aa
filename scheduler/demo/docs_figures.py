"""The demo's figures and pictures that the docs show, from one rerunnable script.

    python -m scheduler.demo.docs_figures            # run the demo, write the pictures and the figures
    python -m scheduler.demo.docs_figures --check    # nothing written: are the docs today's?

A run flies `uavsched demo --seed 0` (what `make demo` runs) as a child process, measures it
(wall time to the prompt, CPU, peak memory), then writes `docs/img/demo-map.png` and
`docs/img/demo-timeline.png` (the README's and docs/demo.md's pictures), `docs/img/demo-figures.json`
(what was measured, the fast simulator's figures for the same scenario, seed and policy, and the
pictures' SHA-256), and the paragraph of docs/demo.md between `<!-- docs-figures:demo` and
`<!-- /docs-figures:demo -->`, rendered from that JSON.

Two kinds of figure, checked differently (`problems`, run by tests/test_docs_figures.py in CI):
the fast simulator's episode is deterministic, so it is recomputed and must equal the recorded
one (a change of the default policy or of the simulator shows up as a failing test until this
script is rerun); the live demo's figures follow wall-clock timing and the machine's load, so
they are not reproduced — the check is that the docs quote exactly what the JSON recorded and
that the pictures are the ones that run drew.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Final

from scheduler.demo.options import DEFAULT_N, DEFAULT_SCENARIO, DEFAULT_SEED

ROOT: Final = Path(__file__).resolve().parents[2]
IMG: Final = ROOT / "docs" / "img"
FIGURES_JSON: Final = IMG / "demo-figures.json"
DEMO_MD: Final = ROOT / "docs" / "demo.md"
PICTURES: Final = {"map.png": "demo-map.png", "timeline.png": "demo-timeline.png"}
DEMO_ARGS: Final = ("demo", "--seed", str(DEFAULT_SEED))  # `make demo`'s, less --out
BLOCK: Final = "demo"
_BEGIN_RE: Final = re.compile(rf"<!-- docs-figures:{BLOCK}\b[^>]*-->\n")
_END: Final = f"<!-- /docs-figures:{BLOCK} -->"
_SIM_KEYS: Final = ("completion_rate", "tasks_completed", "tasks_total", "energy_wh", "charges", "makespan_s")


class DocsFiguresError(RuntimeError):
    """The demo did not run to its end, or the docs have no block to write."""


@dataclass(frozen=True)
class Measured:
    """The demo as a user runs it: its metrics.json, and what the process cost."""

    metrics: dict[str, Any]
    command_wall_s: float
    cpu_s: float
    max_rss_mb: float


def simulator_figures() -> dict[str, Any]:
    """The fast simulator's episode for the demo's default scenario, N, seed and policy (deterministic)."""
    from mock_vehicle.scenarios import generate
    from policies.registry import DEFAULT_POLICY
    from scheduler.demo.results import fast_simulator

    metrics = fast_simulator(
        generate(DEFAULT_SCENARIO, DEFAULT_N, DEFAULT_SEED), DEFAULT_POLICY, DEFAULT_SEED
    )
    values: dict[str, Any] = dict(metrics.metrics.as_dict())
    # numpy scalars (the simulator returns some) as plain JSON numbers
    plain = {k: values[k].item() if hasattr(values[k], "item") else values[k] for k in _SIM_KEYS}
    return {"policy": DEFAULT_POLICY, **plain}


def run_demo_process(out_dir: Path) -> Measured:
    """`uavsched demo --seed 0 --out OUT_DIR` as a child process (as a user runs it), measured."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "scheduler.cli", *DEMO_ARGS, "--out", str(out_dir)],
        capture_output=True,
        text=True,
        check=False,
    )
    wall_s = time.monotonic() - started
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise DocsFiguresError(f"the demo exited with {proc.returncode}: {proc.stderr.strip()[-2000:]}")
    metrics = json.loads((out_dir / "metrics.json").read_text(encoding="utf-8"))
    cpu_s = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return Measured(metrics, wall_s, cpu_s, after.ru_maxrss / 1024.0)  # ru_maxrss: KiB on Linux


def figures_document(measured: Measured, sim: dict[str, Any], pictures: dict[str, str]) -> dict[str, Any]:
    """What demo-figures.json holds: the command, the run, the simulator, the pictures' hashes."""
    m = measured.metrics
    keys = ("scenario", "n", "seed", "speedup", "policy", "completion_rate", "tasks_total", "tasks_completed",
            "tasks_expired", "tasks_failed", "energy_wh", "charges", "makespan_s", "end_time_s", "wall_s",
            "vehicles_lost", "vehicles_stranded")  # fmt: skip
    return {
        "command": "uavsched " + " ".join(DEMO_ARGS),
        "date": datetime.now(UTC).date().isoformat(),
        "demo": {k: m[k] for k in keys},
        "loop_lag_p99_ms": round(1000.0 * m["loop_lag_s"].get("p99", 0.0)),
        "command_wall_s": round(measured.command_wall_s, 1),
        "cpu_pct_of_one_core": round(100.0 * measured.cpu_s / measured.command_wall_s),
        "max_rss_mb": round(measured.max_rss_mb),
        "simulator": sim,
        "pictures": pictures,
    }


def _pct(rate: float) -> str:
    return f"{100.0 * rate:.0f} %"


def render_paragraph(doc: dict[str, Any]) -> str:
    """docs/demo.md's paragraph for `doc` (a demo-figures.json)."""
    d, s = doc["demo"], doc["simulator"]
    not_completed = [
        f"{d[k]} {label}" for k, label in (("tasks_expired", "expired"), ("tasks_failed", "failed")) if d[k]
    ]
    extra = f", {', '.join(not_completed)}" if not_completed else ""
    return (
        f"`{doc['command']}` on {doc['date']} ({d['scenario']}, N={d['n']}, {d['tasks_total']} tasks, "
        f"{d['speedup']:g}×, `{d['policy']}`, embedded broker): {doc['command_wall_s']:.1f} s of wall time "
        f"from the command to its prompt ({d['wall_s']:.1f} s of episode, {d['end_time_s'] / 60.0:.1f} "
        f"mission minutes), {doc['cpu_pct_of_one_core']} % of one core on average, {doc['max_rss_mb']} MB "
        f"resident, loop lateness p99 {doc['loop_lag_p99_ms']} ms. Completion {_pct(d['completion_rate'])} "
        f"({d['tasks_completed']}/{d['tasks_total']}{extra}) against the fast simulator's "
        f"{_pct(s['completion_rate'])} ({s['tasks_completed']}/{s['tasks_total']}), energy "
        f"{d['energy_wh']:.0f} Wh against {s['energy_wh']:.0f} Wh, {d['charges']} charges against "
        f"{s['charges']}, makespan {d['makespan_s'] / 60.0:.1f} against "
        f"{s['makespan_s'] / 60.0:.1f} minutes, "
        f"{d['vehicles_lost']} vehicles lost. The pictures above are that run; "
        "`python -m scheduler.demo.docs_figures` makes them and this paragraph again.\n"
    )


def replace_block(text: str, body: str) -> str:
    """`text` with the docs-figures block's content replaced by `body`."""
    begin = _BEGIN_RE.search(text)
    end = text.find(_END, begin.end()) if begin is not None else -1
    if begin is None or end < 0:
        raise DocsFiguresError(f"docs/demo.md: no `<!-- docs-figures:{BLOCK} ... -->` … `{_END}` block")
    return text[: begin.end()] + body + text[end:]


def block_of(text: str) -> str | None:
    """The docs-figures block's content, or None when there is none."""
    begin = _BEGIN_RE.search(text)
    end = text.find(_END, begin.end()) if begin is not None else -1
    return text[begin.end() : end] if begin is not None and end >= 0 else None


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def regenerate() -> dict[str, Any]:
    """Run the demo and write the pictures, demo-figures.json and docs/demo.md's paragraph."""
    sim = simulator_figures()
    with tempfile.TemporaryDirectory(prefix="uavsched-docs-figures-") as tmp:
        measured = run_demo_process(Path(tmp) / "out")
        pictures = {}
        for produced, shown in PICTURES.items():
            shutil.copyfile(Path(tmp) / "out" / produced, IMG / shown)
            pictures[shown] = _sha256(IMG / shown)
    doc = figures_document(measured, sim, pictures)
    FIGURES_JSON.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    DEMO_MD.write_text(
        replace_block(DEMO_MD.read_text(encoding="utf-8"), render_paragraph(doc)), encoding="utf-8"
    )
    return doc


def problems(sim: dict[str, Any] | None = None) -> list[str]:
    """What in the docs is not today's (empty: all is): the simulator's figures recomputed
    (`sim`, or computed here) against the recorded ones; docs/demo.md's paragraph against the
    JSON; the pictures against their recorded hashes."""
    doc = json.loads(FIGURES_JSON.read_text(encoding="utf-8"))
    found = []
    today = sim if sim is not None else simulator_figures()
    recorded = doc["simulator"]
    for key, value in today.items():
        if not _same(value, recorded.get(key)):
            found.append(
                f"the fast simulator's {key} is {value!r} today, the docs' run recorded {recorded.get(key)!r}"
            )
    shown = block_of(DEMO_MD.read_text(encoding="utf-8"))
    if shown != render_paragraph(doc):
        found.append("docs/demo.md's figures paragraph is not the one demo-figures.json renders")
    for name, digest in doc["pictures"].items():
        if _sha256(IMG / name) != digest:
            found.append(f"docs/img/{name} is not the picture of the recorded run")
    return found


def _same(today: Any, recorded: Any) -> bool:
    """Equal, floats to 1e-6 (JSON keeps them to the last digit; the tolerance is for platforms)."""
    if isinstance(today, float) and isinstance(recorded, int | float):
        return abs(today - recorded) <= 1e-6 * max(1.0, abs(today))
    return bool(today == recorded)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m scheduler.demo.docs_figures",
        description="The demo's pictures and figures in the docs: made again, or (--check) checked.",
    )
    parser.add_argument(
        "--check", action="store_true", help="write nothing; exit 1 if the docs are not today's"
    )
    args = parser.parse_args(argv)
    if args.check:
        found = problems()
        for line in found:
            sys.stderr.write(f"{line}\n")
        if found:
            sys.stderr.write("rerun: python -m scheduler.demo.docs_figures\n")
        return 1 if found else 0
    doc = regenerate()
    sys.stdout.write(render_paragraph(doc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
