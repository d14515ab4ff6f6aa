"""The task feeder: the scenario's tasks, each published on MQTT at its release time.

It is a client like any other (`uavsched submit`, an operator's system): it knows nothing of
the daemon but its topics, and sends `TaskSubmit` payloads (`scheduler/mqtt_api.py`) on
`tasks/submit` with QoS 1. A task is sent when the episode's mission clock reaches its release
time (the clock runs at the speedup), with its deadline relative to that moment
(`deadline_in_s` = deadline − release), so a late publish (a slow broker) shortens nothing.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from typing import Final

from mock_vehicle.geo import GeoOrigin
from mock_vehicle.scenarios.model import Scenario, Task
from scheduler.bus import MqttBus
from scheduler.demo.clock import EpisodeClock
from scheduler.mqtt_api import TaskSubmit, Topics

log = logging.getLogger(__name__)

MIN_WAIT_S: Final = 1e-6  # wall


def submission(task: Task, geo: GeoOrigin) -> TaskSubmit:
    """The `TaskSubmit` for a scenario task, to be sent at its release time."""
    lat, lon, _ = geo.to_geodetic(task.east_m, task.north_m)
    return TaskSubmit(
        id=task.id,
        lat=lat,
        lon=lon,
        alt=task.alt_m,
        deadline_in_s=task.deadline_s - task.release_s,
        service_s=task.service_s,
        priority=task.priority,
    )


class TaskFeeder:
    """Publishes every task of `scenario` at its release time on `clock`, then returns."""

    def __init__(
        self,
        bus: MqttBus,
        topics: Topics,
        scenario: Scenario,
        clock: EpisodeClock,
        speedup: float,
        on_submitted: Callable[[str], None] | None = None,
    ) -> None:
        self.bus = bus
        self.topics = topics
        self.clock = clock
        self.speedup = speedup
        self.on_submitted = on_submitted
        geo = GeoOrigin(scenario.origin.lat_deg, scenario.origin.lon_deg, scenario.origin.alt_m)
        ordered = sorted(scenario.tasks, key=lambda t: (t.release_s, t.id))
        self._queue = [(t.release_s, submission(t, geo)) for t in ordered]
        self.sent = 0

    @property
    def total(self) -> int:
        return len(self._queue)

    async def run(self) -> None:
        for release_s, payload in self._queue:
            # Sleep in wall seconds until the mission clock reaches the release; re-read the
            # clock after waking, the loop may have been busy. A wait shorter than a microsecond
            # counts as none: a loop whose clock has that resolution (a virtual clock) would wake
            # at once, not later, and never get there.
            while (wait_s := (release_s - self.clock.now()) / self.speedup) > MIN_WAIT_S:
                await asyncio.sleep(wait_s)
            await self.bus.publish(self.topics.submit, payload, qos=1)
            self.sent += 1
            if self.on_submitted is not None:
                self.on_submitted(payload.id)
        log.debug("feeder: all %d tasks published", self.sent)
