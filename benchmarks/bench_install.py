"""The operator's install before and after the core/extras split (issue #24), side by side:
its size on disk, and `uavsched run`'s start-up time and resident memory.

For each side a wheel is built from a copy of the sources — `before`: the tree of a git
revision (`--before`, default the last commit before the split); `after`: this work tree —
and installed, not editable, with its core dependencies only into a fresh venv under
`--work`. The wheel of `before` lacks the distilled allocator's weights (the bug the split
fixed with it), so they are copied into its install, or its daemon could not load the
default policy at all.

Measured per side:
- the size of the venv's site-packages (du), pip and setuptools included in both;
- `uavsched run --config FLEET` against a mosquitto on a free loopback port, from a
  directory outside the checkout, `--runs` times, the sides interleaved: the wall time from
  the process's start to the daemon's "MQTT connected" log line (imports, config, the
  policy loaded, the store opened, the broker reached), and its resident memory there
  (VmRSS) and at its peak (VmHWM); then SIGTERM. One untimed run first fills numba's cache.

Run:  .venv/bin/python benchmarks/bench_install.py [--before REV] [--runs 5]
          [--work /tmp/uavsched-bench-install] [--dev-venv .venv]
Needs mosquitto (`make mosquitto`) and a few minutes (torch is installed into `before`).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# The last commit whose pyproject.toml made torch, ortools, pyvrp, deap, matplotlib and
# amqtt core dependencies.
BEFORE = "e4e0c5c6"
LEFT_OUT = ("experiments/results", "reports", "tests")  # no part of the package
READY = "MQTT connected"
MOSQUITTO = ("mosquitto", "/usr/sbin/mosquitto")


@dataclass(frozen=True)
class Side:
    name: str
    venv: Path

    @property
    def python(self) -> Path:
        return self.venv / "bin" / "python"

    @property
    def uavsched(self) -> Path:
        return self.venv / "bin" / "uavsched"


def _run(*args: str | Path, cwd: Path | None = None) -> str:
    return subprocess.run([str(a) for a in args], cwd=cwd, check=True, capture_output=True, text=True).stdout


def _sources_of_revision(rev: str, dest: Path) -> None:
    archive = subprocess.run(["git", "archive", rev], cwd=ROOT, check=True, capture_output=True).stdout
    with tempfile.TemporaryFile() as f:
        f.write(archive)
        f.seek(0)
        with tarfile.open(fileobj=f) as tar:
            members = [m for m in tar.getmembers() if not m.name.startswith(LEFT_OUT)]
            tar.extractall(dest, members=members, filter="data")


def _sources_of_work_tree(dest: Path) -> None:
    excluded = [f":!{p}" for p in LEFT_OUT]
    listed = _run("git", "ls-files", "-z", "--cached", "--others", "--exclude-standard", "--", ".",
                  *excluded, cwd=ROOT).split("\0")  # fmt: skip
    for name in filter(None, listed):
        if (ROOT / name).is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, dest / name)


def build(side: str, rev: str | None, work: Path) -> Side:
    """A fresh venv with the side's wheel and its core dependencies."""
    src, dist, venv = work / side / "src", work / side / "dist", work / side / "venv"
    shutil.rmtree(work / side, ignore_errors=True)
    src.mkdir(parents=True)
    if rev is None:
        _sources_of_work_tree(src)
    else:
        _sources_of_revision(rev, src)
    # Built as a user builds it: in pip's isolated environment, with pyproject's build-system.
    _run(sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--wheel-dir", dist, src)
    wheel = next(dist.glob("uavsched-*.whl"))
    _run(sys.executable, "-m", "venv", venv)
    result = Side(side, venv)
    _run(result.python, "-m", "pip", "install", "--quiet", wheel)
    purelib = Path(
        _run(result.python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])").strip()
    )
    weights = purelib / "policies/pretrained/distilled/weights.npz"
    if not weights.exists():  # the wheel before the fix lacks it
        shutil.copy2(src / "policies/pretrained/distilled/weights.npz", weights)
    return result


def _purelib(side: Side) -> Path:
    return Path(_run(side.python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])").strip())


def site_packages_mb(side: Side) -> float:
    return int(_run("du", "-sk", _purelib(side)).split()[0]) / 1024


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _status_kb(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise LookupError(field)


def start_once(side: Side, config: Path, cwd: Path, timeout_s: float = 60.0) -> dict[str, float]:
    """One `uavsched run`: seconds to READY, RSS and peak RSS there (MB)."""
    started = time.perf_counter()
    proc = subprocess.Popen([str(side.uavsched), "run", "--config", str(config)], cwd=cwd,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        if proc.stderr is None:
            raise RuntimeError("no stderr pipe")
        for line in proc.stderr:
            if READY in line:
                ready_s = time.perf_counter() - started
                rss = _status_kb(proc.pid, "VmRSS") / 1024
                peak = _status_kb(proc.pid, "VmHWM") / 1024
                return {"startup_s": ready_s, "rss_mb": rss, "peak_rss_mb": peak}
            if time.perf_counter() - started > timeout_s:
                break
        raise RuntimeError(f"{side.name}: no {READY!r} line from uavsched run (exit {proc.poll()})")
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _fleet_file(run_dir: Path, port: int) -> Path:
    text = (ROOT / "examples/fleet.yaml").read_text()
    text = text.replace("mqtt://127.0.0.1:1883", f"mqtt://127.0.0.1:{port}")
    config = run_dir / "fleet.yaml"
    config.write_text(text)
    return config


def measure(sides: list[Side], runs: int, work: Path) -> dict[str, dict[str, float]]:
    mosquitto = next((m for m in MOSQUITTO if shutil.which(m) or Path(m).is_file()), None)
    if mosquitto is None:
        raise SystemExit("needs mosquitto: make mosquitto")
    port = _free_port()
    broker = subprocess.Popen(
        [mosquitto, "-p", str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    samples: dict[str, list[dict[str, float]]] = {s.name: [] for s in sides}
    try:
        time.sleep(0.5)
        for i in range(runs + 1):
            for side in sides:
                run_dir = work / side.name / "run"
                shutil.rmtree(run_dir, ignore_errors=True)
                run_dir.mkdir(parents=True)
                sample = start_once(side, _fleet_file(run_dir, port), run_dir)
                if i > 0:  # the first run of each side fills its caches (numba's machine code)
                    samples[side.name].append(sample)
    finally:
        broker.terminate()
        broker.wait()
    return {
        name: {k: statistics.median(x[k] for x in xs) for k in xs[0]} | {"runs": len(xs)}
        for name, xs in samples.items()
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--before", default=BEFORE, help="git revision of the install before")
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--work", type=Path, default=Path("/tmp/uavsched-bench-install"))
    parser.add_argument("--dev-venv", type=Path, default=ROOT / ".venv", help="the dev install, sized too")
    args = parser.parse_args()
    work: Path = args.work.resolve()
    if work.is_relative_to(ROOT):
        raise SystemExit("--work must lie outside the checkout")
    os.environ.pop("VIRTUAL_ENV", None)
    sides = [build("before", args.before, work), build("after", None, work)]
    sizes = {s.name: site_packages_mb(s) for s in sides}
    dev_mb = site_packages_mb(Side("dev", args.dev_venv)) if args.dev_venv.is_dir() else float("nan")
    timings = measure(sides, args.runs, work)
    print(f"{'install':<28} {'site-packages MB':>17} {'start-up s':>11} {'RSS MB':>8} {'peak RSS MB':>12}")
    for s in sides:
        t = timings[s.name]
        label = f"{s.name} ({args.before})" if s.name == "before" else "after (core only)"
        print(f"{label:<28} {sizes[s.name]:>17.0f} {t['startup_s']:>11.2f} {t['rss_mb']:>8.0f} "
              f"{t['peak_rss_mb']:>12.0f}")  # fmt: skip
    print(f"{'dev (every extra)':<28} {dev_mb:>17.0f}")
    print(json.dumps({"bench": "install", "before": args.before, "sizes_mb": sizes, "dev_mb": dev_mb,
                      "timings": timings}))  # fmt: skip


if __name__ == "__main__":
    main()
