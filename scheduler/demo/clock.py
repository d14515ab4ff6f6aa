"""The demo's mission clock (mission seconds since the episode started), and how late its loop runs.

The daemon's own clock (`Daemon.mission_now`, wall time since its store's epoch × the time
scale) starts when its store is created, a few wall seconds before the vehicles are up and
the first task goes out. The episode's time zero is the moment the feeder starts; release
times, deadlines and every time the demo shows or writes are counted from there.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable


class EpisodeClock:
    """Mission seconds since `start()`; 0 before it."""

    def __init__(self) -> None:
        self._mission_now: Callable[[], float] | None = None
        self._t0 = 0.0

    @property
    def started(self) -> bool:
        return self._mission_now is not None

    def start(self, mission_now: Callable[[], float]) -> None:
        """Time zero is now on `mission_now` (the daemon's mission clock)."""
        self._mission_now = mission_now
        self._t0 = mission_now()

    def now(self) -> float:
        return 0.0 if self._mission_now is None else self._mission_now() - self._t0

    def of_mission(self, mission_s: float | None) -> float:
        """Episode time of a daemon mission time (as in the MQTT payloads); now when None."""
        if mission_s is None or self._mission_now is None:
            return self.now()
        return max(0.0, mission_s - self._t0)


class LoopLag:
    """How late the event loop wakes up, sampled every `every_s` wall seconds while `run()` runs.

    At 100× a loop that is 0.1 s late is 10 mission seconds late: telemetry read late, commands
    sent late. The demo reports the figures (`metrics.json`) and warns when they are large, so
    that a result far from the simulator's on a busy machine explains itself.
    """

    def __init__(self, every_s: float = 0.05) -> None:
        self.every_s = every_s
        self.samples: list[float] = []

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            start = loop.time()
            await asyncio.sleep(self.every_s)
            self.samples.append(max(0.0, loop.time() - start - self.every_s))

    def quantile(self, q: float) -> float:
        if not self.samples:
            return 0.0
        ordered = sorted(self.samples)
        return ordered[min(len(ordered) - 1, int(q * len(ordered)))]

    def summary(self) -> dict[str, float]:
        return {
            "p50": round(self.quantile(0.5), 4),
            "p99": round(self.quantile(0.99), 4),
            "max": round(max(self.samples, default=0.0), 4),
        }
