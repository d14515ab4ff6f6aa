"""The dispatcher: on every wake-up, expire late tasks, let the safety supervisor rule, and
ask the policy what the free vehicles do next (docs/daemon.md, "Dispatch").

    dispatcher = Dispatcher(host)
    host.spawn(dispatcher.loop(), "dispatcher"); host.spawn(dispatcher.watchdog(), "watchdog")
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Mapping

import numpy as np

import mavlink_bridge as mb
from policies.interface import Charge, Hold, MacroAction, Serve
from scheduler.freshness import battery_stale
from scheduler.host import DaemonHost
from scheduler.micro_exec import fleet_wind
from scheduler.records import TERMINAL, Job, TrackedVehicle
from scheduler.store import TaskState
from scheduler.supervisor import OverrideKind, VehicleFacts, arrival_soc, safety_override

log = logging.getLogger(__name__)


class Dispatcher:
    def __init__(self, host: DaemonHost) -> None:
        self.host = host
        # The stations stay where the config puts them: their coordinates as arrays, once.
        self._station_ids = list(host.stations)
        self._station_east_m = np.array([host.stations[i][1] for i in self._station_ids])
        self._station_north_m = np.array([host.stations[i][2] for i in self._station_ids])

    async def watchdog(self) -> None:
        while not self.host.stopped.is_set():
            await asyncio.sleep(self.host.config.watchdog_s)
            self.host.wake()

    async def loop(self) -> None:
        while not self.host.stopped.is_set():
            await self.host.wake_event.wait()
            self.host.wake_event.clear()
            if self.host.stopped.is_set():
                return
            try:
                await self.dispatch_once()
            except Exception:
                log.exception("dispatch failed; trying again at the next wake-up")

    async def dispatch_once(self) -> None:
        self.host.last_pass_s = time.monotonic()
        now = self.host.mission_now()
        if self.host.unwritten_log:
            self.host.write_unwritten()
        self._expire(now)
        self._supervise()
        for tv in self.host.vehicles.values():
            self.host.publish_vehicle(tv)
        free = [tv for tv in self.host.vehicles.values() if self.is_free(tv)]
        if not free:
            return
        snapshot = self.host.view.snapshot(now, self.host.open_tasks(), self.is_free)
        actions: Mapping[str, MacroAction] = self.host.policy.decide(snapshot)
        taken: set[str] = set()
        for tv in free:
            action = actions.get(tv.id, Hold())
            if isinstance(action, Hold):
                tv.last_event_s = None  # idle by choice: not a reaction to time
                if action.until_s is not None:
                    self.host.wake_at(action.until_s, now)
            if isinstance(action, Serve):
                if action.task_id in taken:
                    continue
                task = self.host.get_task(action.task_id)
                if task is None or task.state != TaskState.ACCEPTED:
                    continue
                taken.add(action.task_id)
                self.host.set_state(task, TaskState.ASSIGNED, tv.id, None)
                self.host.start_job(tv, Job("serve", task_id=task.id, station_id=None), speed=action.speed)
                self.host.decision(tv, "serve", task.id, None, "policy")
            elif isinstance(action, Charge):
                self.host.start_job(
                    tv, Job("charge", station_id=action.station_id, target_soc=action.target_soc)
                )
                self.host.decision(tv, "charge", None, action.station_id, "policy")

    def is_free(self, tv: TrackedVehicle) -> bool:
        s = tv.state
        return (
            s is not None
            and tv.in_service
            and not tv.recovering
            and tv.job is None
            and time.monotonic() >= tv.retry_after_s
            and s.link_up
            and not math.isnan(s.lat_deg)
            and not math.isnan(s.battery_remaining_pct)
            and self.host.stale_reason(tv) is None
        )

    def _expire(self, now: float) -> None:
        if not self.host.intake.pending:  # while a burst is being committed, the store already counts it
            self.host.intake.open_count = self.host.store.open_count()
        for due in self.host.store.open_tasks(due_by_s=now):  # only those past their deadline: cheap
            task = self.host.unwritten.get(due.id, due)
            if task.state in TERMINAL or task.id in self.host.intake.pending:
                continue
            if task.state == TaskState.ACCEPTED:
                self.host.set_state(task, TaskState.EXPIRED, None, "nobody could take it before its deadline")
            else:
                tv = self.host.vehicles.get(task.vehicle_id or "")
                if tv is not None and tv.job is not None and tv.job.task_id == task.id:
                    self.host.cancel_job(tv)
                    self.host.spawn(self.host.jobs.hold(tv), f"hold-{tv.id}")
                self.host.set_state(
                    task, TaskState.FAILED, task.vehicle_id, "deadline passed before the service ended"
                )

    def _vehicle_facts(
        self, tv: TrackedVehicle, s: mb.VehicleState, wind: tuple[float, float]
    ) -> VehicleFacts:
        """What the supervisor rules on: the estimated charge, the age of the battery reading,
        and the charge on arrival at the station the vehicle reaches with the most left."""
        east, north = self.host.view.local(s)
        soc = self.host.soc_estimate(tv)
        arrival_pct, arrival_id = math.nan, None
        charge_id, charge_arrival_pct = None, math.nan
        ids = self._station_ids
        if s.in_air and ids and not math.isnan(east) and not math.isnan(soc):
            left = arrival_soc(
                soc, east, north, self._station_east_m, self._station_north_m, self.host.costs,
                self.host.capacity_wh(tv), *wind, self.host.config.thresholds.reach_energy_margin,
            )  # fmt: skip
            best = int(np.argmax(left))
            arrival_pct, arrival_id = float(left[best]) * 100.0, ids[best]
            if tv.job is not None and tv.job.kind == "charge" and tv.job.station_id in ids:
                charge_id = tv.job.station_id
                charge_arrival_pct = float(left[ids.index(charge_id)]) * 100.0
        return VehicleFacts(
            tv.id,
            s.link_up,
            tv.in_service,
            s.in_air,
            soc * 100.0,
            east,
            north,
            tv.job is not None and tv.job.kind == "charge",
            tv.failures,
            at_station=not s.in_air and self.host.view.at_station(tv) is not None,
            consecutive_timeouts=tv.timeouts,
            battery_stale=battery_stale(
                s, time.monotonic(), self.host.config.time_scale, self.host.freshness
            ),
            arrival_pct=arrival_pct,
            arrival_station_id=arrival_id,
            failsafe_critical_pct=self.host.failsafe(tv).critical_pct,
            charge_station_id=charge_id,
            charge_arrival_pct=charge_arrival_pct,
            conflict=s.conflict,
        )

    def _supervise(self) -> None:
        stations = self.host.view.station_facts()
        th = self.host.config.thresholds
        wind_e, wind_n, _ = fleet_wind(tv.state for tv in self.host.vehicles.values())
        for tv in self.host.vehicles.values():
            s = tv.state
            if s is None:
                continue
            facts = self._vehicle_facts(tv, s, (wind_e, wind_n))
            ruling = safety_override(
                facts, stations, battery_critical_pct=th.battery_critical_pct,
                failures_out_of_service=th.command_failures_out_of_service,
                timeouts_out_of_service=th.command_timeouts_out_of_service,
                reach_margin_pct=th.reach_margin_pct,
            )  # fmt: skip
            if ruling is None:
                continue
            if ruling.kind is OverrideKind.OUT_OF_SERVICE:
                self.host.cancel_job(tv, release_reason=f"vehicle out of service: {ruling.reason}")
                tv.in_service = False
                tv.reason = ruling.reason
                log.warning("vehicle %s out of service: %s", tv.id, ruling.reason)
            elif ruling.kind is OverrideKind.RELEASE:
                if tv.job is not None:
                    self.host.cancel_job(tv, release_reason=f"vehicle {tv.id}: {ruling.reason}")
                tv.reason = ruling.reason
            elif ruling.kind is OverrideKind.CHARGE and ruling.station_id is not None:
                self.host.cancel_job(tv, release_reason=f"vehicle {tv.id}: {ruling.reason}")
                self.host.start_job(tv, Job("charge", station_id=ruling.station_id))
                self.host.decision(tv, "charge", None, ruling.station_id, f"safety: {ruling.reason}")
