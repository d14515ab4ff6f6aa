"""An experiment, not a mode: the daemon-in-the-loop episode on one virtual clock (lockstep).

    python -m experiments.daemon_lockstep --scenario temporal --n 2 --seed 1000 --policy greedy --runs 3

What `uavsched evaluate --engine daemon` runs (`scheduler.demo.runner.run_episode`), with
every component on one `looptime` event loop whose clock moves only when nothing is ready to
run (it jumps to the next timer), and every time the chain reads taken from that clock. One
episode per child process (the clock is installed by patching process-wide functions), with
PYTHONHASHSEED fixed unless `--hash-seed random`. Prints each run's metrics and whether the
runs agree. What it takes, and why this is not built into the engine, is in
docs/experiments.md ("Daemon in the loop", "One clock").

To make the chain run on one clock it:

- puts the mock vehicles on the episode's loop (`fleet_factory`), not in their thread: in
  virtual time a stall of the loop (an SQLite commit) takes no time, which is what the thread
  was there to hide;
- replaces, process-wide, `time.monotonic` and `time.time` (read by the daemon's mission clock
  and timers, the MAVLink bridge's stamps and deadlines, the mock's mission protocol) and
  paho-mqtt's `time_func` (its keep-alive; bound at import, so not reached by the first) with
  the loop's clock;
- runs `asyncio.to_thread` inline (the daemon commits submissions in a thread, and the loop
  would let the clock run in real time while a thread works);
- runs at speedup 1 (mission time is the virtual time; the vehicles' telemetry goes at PX4's
  own rates in mission time).

Needs `pip install looptime` (not a dependency of the project).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable, Coroutine, Sequence
from typing import Any, Final, TypeVar

from rich.console import Console

from mavlink_bridge.transport import Address
from mock_vehicle.scenarios import Scenario
from scheduler.demo.fleet import FleetThread, ReportSink

T = TypeVar("T")
START_S: Final = 1000.0  # the virtual clock's start (loop seconds)
NOOP_CYCLES: Final = 2  # idle loop passes before the clock jumps (looptime's default is 42)


class SameLoopFleet(FleetThread):
    """`FleetThread`'s vehicles on the caller's own loop."""

    async def start(self, timeout_s: float = 10.0) -> None:
        self._caller_loop = asyncio.get_running_loop()  # where the vehicles' reports are handed
        await self.fleet.start()

    async def stop(self) -> None:
        await self.fleet.stop()


def same_loop_fleet(
    scenario: Scenario, gcs: Address, speedup: float, seed: int, on_report: ReportSink
) -> SameLoopFleet:
    return SameLoopFleet(scenario, gcs, speedup=speedup, seed=seed, on_report=on_report)


def install_virtual_clock() -> asyncio.AbstractEventLoop:
    """A looptime loop, set as this thread's, and every clock of the process read from it."""
    import looptime  # type: ignore[import-not-found, unused-ignore]
    import paho.mqtt.client as paho

    loop: asyncio.AbstractEventLoop = looptime.new_event_loop(start=START_S, noop_cycles=NOOP_CYCLES)
    unix_offset_s = time.time() - START_S
    setattr(time, "monotonic", loop.time)  # noqa: B010 (the experiment: the module's own function)
    setattr(time, "time", lambda: unix_offset_s + loop.time())  # noqa: B010
    setattr(paho, "time_func", loop.time)  # noqa: B010

    async def inline(func: Callable[..., T], /, *args: Any, **kwargs: Any) -> T:
        return func(*args, **kwargs)

    setattr(asyncio, "to_thread", inline)  # noqa: B010
    asyncio.set_event_loop(loop)
    return loop


def child(scenario_name: str, n: int, seed: int, policy_name: str) -> dict[str, Any]:
    """One episode on the virtual clock, in this process (the clock stays installed)."""
    real_clock = time.perf_counter
    started = real_clock()
    loop = install_virtual_clock()
    from mock_vehicle.scenarios import generate
    from policies import registry
    from scheduler.demo.runner import EpisodeSpec, run_episode

    policy = registry.load(policy_name)
    policy.reset(seed)
    spec = EpisodeSpec(
        generate(scenario_name, n, seed), policy_name, policy, seed, 1.0, attach_timeout_s=60.0
    )
    episode: Coroutine[Any, Any, Any] = run_episode(spec, fleet_factory=same_loop_fleet)
    run = loop.run_until_complete(episode)
    metrics = run.metrics
    if metrics is None:
        raise RuntimeError("the episode did not begin")
    return {
        **{k: v for k, v in metrics.as_dict().items() if k != "wall_s"},
        "events": len(run.recorder.events),
        "finished_by": run.finished_by,
        "real_wall_s": real_clock() - started,
    }


def run_children(args: argparse.Namespace) -> list[dict[str, Any]]:
    env = dict(os.environ)
    if args.hash_seed != "random":
        env["PYTHONHASHSEED"] = args.hash_seed
    command = [sys.executable, "-m", "experiments.daemon_lockstep", "--child"]
    command += [
        "--scenario",
        args.scenario,
        "--n",
        str(args.n),
        "--seed",
        str(args.seed),
        "--policy",
        args.policy,
    ]
    results = []
    for _ in range(args.runs):
        done = subprocess.run(
            command, env=env, capture_output=True, text=True, timeout=args.timeout_s, check=True
        )
        results.append(json.loads(done.stdout.strip().splitlines()[-1]))
    return results


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="temporal")
    ap.add_argument("--n", type=int, default=2)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--policy", default="greedy")
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--hash-seed", default="0", help="PYTHONHASHSEED of the runs, or 'random'")
    ap.add_argument("--timeout-s", type=float, default=900.0, help="wall seconds per run at most")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    return ap.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    console = Console(highlight=False)
    if args.child:
        console.out(json.dumps(child(args.scenario, args.n, args.seed, args.policy)))
        return 0
    results = run_children(args)
    for i, r in enumerate(results):
        console.print(
            f"run {i}: completion {r['completion_rate']:.3f}, energy {r['energy_wh']!r} Wh, "
            f"charges {r['charges']}, decisions {r['decisions']}, end {r['end_time_s']:.1f} mission s, "
            f"{r['real_wall_s']:.0f} s of wall time"
        )
    same = all(
        {k: v for k, v in r.items() if k != "real_wall_s"}
        == {k: v for k, v in results[0].items() if k != "real_wall_s"}
        for r in results
    )
    if len(results) > 1:
        verdict = "identical" if same else "DIFFER"
        console.print(f"{len(results)} runs {verdict} (every metric, wall time aside)")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
