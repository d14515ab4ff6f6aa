"""The daemon: MQTT task intake, the durable store, event-driven dispatch over MAVLink.

    async with Daemon(config) as daemon:      # or: uavsched run --config fleet.yaml
        await daemon.wait_stopped()

One asyncio TaskGroup holds everything: the MQTT bus, one MAVLink link per
distinct vehicle URL, a reader of each vehicle's events, the dispatcher and
its watchdog, and a job coroutine per busy vehicle. The dispatcher wakes on
events (task submitted or cancelled, waypoint reached, mission complete,
landed, battery low, link lost or regained, a job ending) and on the
watchdog; it expires late tasks, applies the safety supervisor, builds a
`FleetSnapshot` exactly as the simulators do, asks the policy for the free
vehicles, and turns each macro action into a mission it uploads and starts.

Time: the mission clock is (unix time − the store's epoch) × `time_scale`
seconds, so deadlines and durations run on the vehicles' time (the mock's
speedup in tests) and survive a restart. The wall clock is read once, at
start; from then on the clock runs on `time.monotonic()`, so a step of the
system clock (NTP, an operator) moves no deadline.

Intake: a submission is parsed and checked on the event loop (a duplicate of
a stored id is answered with its status first, whatever the resubmission
says), then waits in a bounded intake queue; one writer commits everything
waiting in one transaction, in a worker thread, and only then answers
`accepted`. A full queue, too many open tasks, or a store that cannot write
are answered `rejected` with the reason: nothing is dropped unanswered.

Store trouble: a change of state the store cannot write (disk full) is kept
in memory, acted on, and written (then published) as soon as the store takes
writes again; the daemon stays up.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Coroutine
from dataclasses import replace
from typing import Any, Literal

import mavlink_bridge as mb
from mock_vehicle.physics.battery import usable_capacity_wh
from policies.estimates import spec_costs
from policies.interface import (
    FleetSnapshot,
    Policy,
    SpeedLevel,
)
from policies.registry import load as load_policy
from scheduler.bus import BusAuthError, BusError, MqttBus
from scheduler.config import DaemonConfig, VehicleEntry
from scheduler.dispatch import Dispatcher
from scheduler.fleet_view import FleetView
from scheduler.freshness import FreshnessRules, age_s, battery_stale, estimated_soc, stale_reason
from scheduler.intake import Intake
from scheduler.jobs import JobRunner, MissionWatch, mission_serves
from scheduler.micro_exec import MicroExecutor
from scheduler.mqtt_api import (
    DecisionMsg,
    TaskStatusMsg,
    Topics,
    VehicleStateMsg,
)
from scheduler.records import (
    CRUISE_ALT_M,
    MISSION_STATE_ACTIVE,
    MISSION_STATE_COMPLETE,
    NEAR_M,
    TERMINAL,
    Job,
    JobAborted,
    TrackedVehicle,
    VehicleFailsafe,
)
from scheduler.store import (
    ALLOWED_TRANSITIONS,
    InvalidTransitionError,
    StoredTask,
    StoreError,
    StoreWriteError,
    TaskState,
    TaskStore,
)

# What other modules and tests import from here (the records live in scheduler/records.py).
__all__ = [
    "CRUISE_ALT_M",
    "NEAR_M",
    "Daemon",
    "Job",
    "JobAborted",
    "MissionWatch",
    "TrackedVehicle",
    "VehicleFailsafe",
]

log = logging.getLogger(__name__)

PUBLISH_BATCH = 64  # statuses handed to the bus at once
EXIT_DRAIN_S = 5.0  # what the publisher gets to send its queue on exit
EXIT_TASKS_S = 3.0  # what cancelled loops and jobs get to finish on exit
INTAKE_WAKE_S = 0.25  # new tasks reach the dispatcher within this (vehicle events: at once)
FAILSAFE_PARAMS_TIMEOUT_S = 5.0  # wall seconds for the four parameter reads at attach
# The policies' reserve on arrival is kept at least this far above a vehicle's BAT_CRIT_THR.
PLANNING_MARGIN_PCT = 1.0


class Daemon:
    def __init__(self, config: DaemonConfig, policy: Policy | None = None) -> None:
        self.config = config
        self.store = TaskStore.open(config.store_path, fleet_id=config.fleet_id)  # before anything else
        self.policy = policy if policy is not None else load_policy(config.policy)
        log.info("policy %s", config.describe_policy(self.policy))
        self.topics = Topics(config.fleet_id)
        self.geo = config.geo()
        self.epoch_unix = self.store.epoch_unix()
        # The wall clock once; then the monotonic clock (a clock step must not move deadlines).
        self._clock_anchor = (time.time() - self.epoch_unix, time.monotonic())
        self.vehicles = {e.id: TrackedVehicle(e) for e in config.vehicles}
        self.stations = {s.id: (s, *config.to_local(s.lat_deg, s.lon_deg)) for s in config.stations}
        self.wake_event = asyncio.Event()
        self.stopped = asyncio.Event()
        self._group: asyncio.TaskGroup | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._stack = contextlib.AsyncExitStack()
        self._links: dict[str, mb.Link] = {}
        mq = config.mqtt
        self.bus = MqttBus(
            mq.host,
            mq.port,
            client_id=mq.client_id or f"uavsched-{config.fleet_id}",
            username=mq.username,
            password=mq.password_value(),
            tls=mq.tls,
            tls_ca_file=mq.ca_file,
            tls_cert_file=mq.cert_file,
            tls_key_file=mq.key_file,
            keepalive_s=mq.keepalive_s,
        )
        self.decisions = 0
        self.reaction_s: list[float] = []  # event → next mission upload, wall seconds
        # One publisher drains this in order, so a task's statuses never overtake each other.
        self._outbox: asyncio.Queue[tuple[str, object, bool]] = asyncio.Queue()
        self._wake_timer: asyncio.TimerHandle | None = None
        self._hold_timer: tuple[float, asyncio.TimerHandle] | None = None  # (mission s, handle)
        self.last_pass_s = -math.inf  # monotonic start of the last dispatch pass
        # Changes of state the store could not write yet (disk full): applied in memory, written
        # (and published) in order once it can. `_unwritten` is each task's state as we see it.
        self.unwritten: dict[str, StoredTask] = {}
        self.unwritten_log: list[tuple[str, TaskState, str | None, str | None, float]] = []
        th = config.thresholds
        self.freshness = FreshnessRules(th.battery_max_age_s, th.position_max_age_s)
        self.costs = spec_costs(config.vehicle_spec)
        # The parts, each one concern; they reach the daemon only through `DaemonHost`.
        self.view = FleetView(self)
        self.jobs = JobRunner(self)
        self.intake = Intake(self, open_count=len(self.store.open_tasks()))
        self.dispatcher = Dispatcher(self)
        # The policy's micro level, if it has one, flies every job's leg (scheduler/micro_exec.py).
        self.micro_exec = MicroExecutor.for_daemon(self)

    # ---- what tests, benchmarks and the demo read ----

    @property
    def intake_counts(self) -> dict[str, int]:
        return self.intake.counts

    @property
    def intake_batch_max(self) -> int:
        return self.intake.batch_max

    @intake_batch_max.setter
    def intake_batch_max(self, value: int) -> None:
        self.intake.batch_max = value

    def snapshot(self, now: float) -> FleetSnapshot:
        """The policies' view of the fleet now (what the dispatcher hands the policy)."""
        return self.view.snapshot(now, self.open_tasks(), self.dispatcher.is_free)

    async def dispatch_once(self) -> None:
        await self.dispatcher.dispatch_once()

    def wake(self) -> None:
        """Wake the dispatcher now."""
        self.wake_event.set()

    # ---- clock ----

    def mission_now(self) -> float:
        offset_s, mono0 = self._clock_anchor
        return (offset_s + time.monotonic() - mono0) * self.config.time_scale

    def wall_seconds(self, mission_s: float) -> float:
        return mission_s / self.config.time_scale

    # ---- readings (scheduler/freshness.py) ----

    def capacity_wh(self, tv: TrackedVehicle) -> float:
        return usable_capacity_wh(self.config.vehicle_spec.battery, tv.entry.state_of_health)

    def soc_estimate(self, tv: TrackedVehicle) -> float:
        """The vehicle's state of charge now (0–1): its last report less what it drew since."""
        s = tv.state
        if s is None:
            return math.nan
        return estimated_soc(
            s,
            time.monotonic(),
            self.config.time_scale,
            capacity_wh=self.capacity_wh(tv),
            battery=self.config.vehicle_spec.battery,
            hover_drain_w=self.costs.hover_w,
        )

    def stale_reason(self, tv: TrackedVehicle) -> str | None:
        s = tv.state
        if s is None:
            return "not heard yet"
        return stale_reason(s, time.monotonic(), self.config.time_scale, self.freshness)

    def failsafe(self, tv: TrackedVehicle) -> VehicleFailsafe:
        return tv.failsafe if tv.failsafe is not None else self._assumed_failsafe()

    def _assumed_failsafe(self) -> VehicleFailsafe:
        """PX4's failsafe as the config has it, for a vehicle whose parameters are not known."""
        th = self.config.thresholds
        return VehicleFailsafe(
            th.battery_critical_pct, th.failsafe_critical_pct, th.failsafe_emergency_pct, 3, "config"
        )

    def planning_soc(self, tv: TrackedVehicle) -> float:
        """The charge the policy is shown: the estimate, lowered by however far the vehicle's own
        return threshold (BAT_CRIT_THR) sits above `battery_reserve_pct − 1` — every policy keeps
        that reserve on arrival (greedy's and the solvers' 8 %), and it must stay at least a
        point above the level at which PX4 turns the vehicle home by itself."""
        soc = self.soc_estimate(tv)
        floor_pct = self.failsafe(tv).critical_pct + PLANNING_MARGIN_PCT
        shift_pct = max(0.0, floor_pct - self.config.thresholds.battery_reserve_pct)
        return max(0.0, soc - shift_pct / 100.0) if not math.isnan(soc) else soc

    # ---- lifecycle ----

    async def __aenter__(self) -> Daemon:
        try:
            await self._start()
        except BaseException:
            # Whatever failed (a refused login, a MAVLink port taken): nothing left open, and the
            # store's lock released for the next daemon.
            await self._stack.aclose()
            self.store.close()
            raise
        return self

    async def _start(self) -> None:
        self.bus.subscribe(self.topics.submit, self.intake.on_submit)
        self.bus.subscribe(self.topics.cancel, self.intake.on_cancel)
        await self._stack.enter_async_context(self.bus)
        try:
            await self.bus.wait_connected(timeout_s=5.0)
        except BusAuthError:
            raise
        except BusError as err:  # the broker is not up yet: the bus keeps trying
            log.warning(
                "MQTT broker not reachable yet (%s); carrying on, reconnecting in the background", err
            )
        for url, entries in self._links_by_url().items():
            key = next((e.signing_key_bytes() for e in entries if e.signing_key_bytes() is not None), None)
            link = mb.connect(
                url, signing_key=key, heartbeat_timeout_s=self.config.thresholds.heartbeat_timeout_s
            )
            self._links[url] = await self._stack.enter_async_context(link)
        self._group = await self._stack.enter_async_context(asyncio.TaskGroup())
        for tv in self.vehicles.values():
            self.spawn(self._attach(tv), f"attach-{tv.id}")
        self._publisher_task = self._group.create_task(self._publisher(), name="publisher")
        self.spawn(self.intake.writer(), "intake")
        self.spawn(self.dispatcher.loop(), "dispatcher")
        self.spawn(self.dispatcher.watchdog(), "watchdog")

    async def __aexit__(self, *exc: object) -> None:
        self.stopped.set()
        self.wake()
        if self._hold_timer is not None:
            self._hold_timer[1].cancel()
        # Vehicles keep flying their missions and the store keeps the tasks: a restart
        # picks them up. Stop our own loops, let the publisher send what is queued.
        log.info("stopping: vehicles keep their missions, the store keeps the tasks")
        for task in self._tasks:
            task.cancel()
        self._outbox.put_nowait(("", None, False))
        try:
            await self._drain_outbox()
            await self._await_cancelled()
            await self._stack.aclose()
        finally:
            self.store.close()
        log.info("stopped")

    async def _await_cancelled(self) -> None:
        """Wait `EXIT_TASKS_S` for the cancelled loops and jobs to end; name (with where each
        one waits) and cancel again whatever has not, so a stop is bounded and says why."""
        tasks = [t for t in self._tasks if not t.done()]
        if not tasks:
            return
        _, pending = await asyncio.wait(tasks, timeout=EXIT_TASKS_S)
        for task in pending:
            where = "; ".join(f"{f.f_code.co_filename}:{f.f_lineno}" for f in task.get_stack(limit=3))
            log.warning(
                "stopping: task %s still running after %g s (at %s)", task.get_name(), EXIT_TASKS_S, where
            )
            task.cancel()

    async def _drain_outbox(self) -> None:
        """Give the publisher `EXIT_DRAIN_S` to send what is queued, then stop it: a broker
        that does not acknowledge must not keep the daemon from exiting. What is left unsent
        was committed to the store first; subscribers see it on the task's next change."""
        publisher = getattr(self, "_publisher_task", None)
        if publisher is None or publisher.done():
            return
        done, _ = await asyncio.wait({publisher}, timeout=EXIT_DRAIN_S)
        if not done:
            log.warning(
                "stopping: status messages not acknowledged within %g s (%d still queued)",
                EXIT_DRAIN_S,
                self._outbox.qsize(),
            )
            publisher.cancel()

    def stop(self) -> None:
        self.stopped.set()
        self.wake()

    async def wait_stopped(self) -> None:
        await self.stopped.wait()

    def post(self, topic: str, msg: object, retain: bool = False) -> None:
        self._outbox.put_nowait((topic, msg, retain))

    async def _publisher(self) -> None:
        while True:
            batch = [await self._outbox.get()]
            while not self._outbox.empty() and len(batch) < PUBLISH_BATCH:
                batch.append(self._outbox.get_nowait())
            # Handed to the bus in order (gather starts them in order; each is queued before its
            # first await), acknowledged together: a burst of answers is not one round trip each.
            await asyncio.gather(
                *(self.bus.publish(t, m, retain=r) for t, m, r in batch if m is not None)  # type: ignore[arg-type]
            )
            if any(m is None for _, m, _ in batch) and self.stopped.is_set():
                return

    def _links_by_url(self) -> dict[str, list[VehicleEntry]]:
        out: dict[str, list[VehicleEntry]] = {}
        for e in self.config.vehicles:
            out.setdefault(e.url, []).append(e)
        return out

    # ---- vehicles ----

    async def _attach(self, tv: TrackedVehicle) -> None:
        link = self._links[tv.entry.url]
        while not self.stopped.is_set():
            try:
                tv.vehicle = await link.vehicle(tv.entry.system_id, timeout_s=5.0)
                break
            except mb.VehicleNotFoundError:
                log.warning("vehicle %s (system %d) not heard yet", tv.id, tv.entry.system_id)
        if tv.vehicle is None:
            return
        log.info("vehicle %s attached", tv.id)
        tv.failsafe = await self._read_failsafe(tv.vehicle)
        self._check_failsafe(tv, tv.failsafe)
        try:
            await self._recover(tv)
        except Exception:  # the vehicle must still be served: log it, carry on without recovery
            log.exception("vehicle %s: recovery after a restart failed", tv.id)
        finally:
            tv.recovering = False
        self.wake()
        self.spawn(self._wake_when_ready(tv.vehicle), f"ready-{tv.id}")
        async for event in tv.vehicle.events():
            if event.kind is mb.EventKind.LINK_REGAINED and tv.reason == "link lost":
                tv.reason = None
            if event.kind is mb.EventKind.MISSION_COMPLETE and (tv.job is None or tv.job.kind == "serve"):
                # A served task's end. A charge flight's end is not: the charge job ends later,
                # when the pack is full enough (stamped when that job ends).
                tv.last_event_s = event.time_s
            if event.kind in _WAKING_EVENTS:
                self.wake()
            if self.stopped.is_set():
                return

    async def _read_failsafe(self, vehicle: mb.Vehicle) -> VehicleFailsafe:
        """The vehicle's battery failsafe from its parameters; the config's figures when it does
        not answer (a vehicle that is not PX4, a lossy link)."""
        th = self.config.thresholds
        try:
            async with asyncio.timeout(FAILSAFE_PARAMS_TIMEOUT_S):
                low = await vehicle.get_param("BAT_LOW_THR")
                crit = await vehicle.get_param("BAT_CRIT_THR")
                emerg = await vehicle.get_param("BAT_EMERGEN_THR")
                action = await vehicle.get_param("COM_LOW_BAT_ACT")
        except (mb.BridgeError, TimeoutError) as err:
            log.warning(
                "vehicle %d: battery failsafe parameters not read (%s); assuming return at %g %% and "
                "landing at %g %% (thresholds.failsafe_*)",
                vehicle.system_id, err or "no answer", th.failsafe_critical_pct, th.failsafe_emergency_pct,
            )  # fmt: skip
            return self._assumed_failsafe()
        return VehicleFailsafe(low * 100.0, crit * 100.0, emerg * 100.0, int(action), "vehicle")

    def _check_failsafe(self, tv: TrackedVehicle, fs: VehicleFailsafe) -> None:
        th = self.config.thresholds
        log.info(
            "vehicle %s: battery failsafe (%s) low %.0f %%, return %.0f %%, land %.0f %%, action %d",
            tv.id, fs.source, fs.low_pct, fs.critical_pct, fs.emergency_pct, fs.action,
        )  # fmt: skip
        if th.battery_critical_pct <= fs.critical_pct:
            log.warning(
                "vehicle %s: the daemon sends vehicles to charge at %g %% (thresholds.battery_critical_pct), "
                "at or below the vehicle's own return threshold %.0f %%: PX4 will act first",
                tv.id, th.battery_critical_pct, fs.critical_pct,
            )  # fmt: skip

    async def _recover(self, tv: TrackedVehicle) -> None:
        """After a restart: keep following a task this vehicle is still flying, finish one it
        completed while we were away, fly again one it had not started, release any other."""
        vehicle = tv.vehicle
        if vehicle is None:
            return
        mine = [t for t in self.open_tasks() if t.vehicle_id == tv.id and t.state != TaskState.ACCEPTED]
        if not mine:
            return
        task, others = mine[0], mine[1:]
        for other in others:  # one vehicle flies one task: any other it held goes back
            self.release(other, "its vehicle had another task when the daemon restarted")
        try:
            items = await vehicle.download_mission()
        except mb.BridgeError as err:
            self.release(task, f"could not read the vehicle's mission after a restart: {err}")
            return
        if not mission_serves(items, task):
            self.release(task, "the vehicle is not flying this task any more")
            return
        await self._wait_fresh_state(vehicle)
        state = vehicle.state
        if state.mission_state == MISSION_STATE_COMPLETE:
            self._finish_while_away(tv, task)
            return
        if state.mission_state != MISSION_STATE_ACTIVE or not state.armed:
            # Uploaded but not started (killed in between), paused, or landed: fly it afresh.
            log.info("vehicle %s: task %s was not under way after a restart; starting it", tv.id, task.id)
            self.start_job(tv, Job("serve", task_id=task.id))
            return
        log.info("vehicle %s: resuming task %s after a restart", tv.id, task.id)
        self.start_job(tv, Job("serve", task_id=task.id), resume=True)

    def _finish_while_away(self, tv: TrackedVehicle, task: StoredTask) -> None:
        """The vehicle completed this task's mission while the daemon was down: completed if the
        service ended by the deadline, as far as the store's history can tell, else failed."""
        now = self.mission_now()
        arrived_s = next(
            (
                e.mission_s
                for e in reversed(self.store.history(task.id))
                if e.state is TaskState.IN_PROGRESS and e.vehicle_id == tv.id
            ),
            None,
        )
        if now <= task.deadline_s:
            on_time, why = True, "completed while the daemon was down"
        elif arrived_s is not None and arrived_s + task.service_s <= task.deadline_s:
            on_time, why = True, "completed while the daemon was down, before its deadline"
        elif arrived_s is not None:
            on_time, why = False, "service ended after the deadline, while the daemon was down"
        else:
            on_time, why = (
                False,
                (
                    "its mission ended while the daemon was down and past the deadline; when it ended, "
                    "and so whether on time, is not known"
                ),
            )
        if task.state is TaskState.ASSIGNED:  # the store's path to completed goes through in_progress
            task = self.set_state(task, TaskState.IN_PROGRESS, tv.id, "reached while the daemon was down")
        self.set_state(task, TaskState.COMPLETED if on_time else TaskState.FAILED, tv.id, why)

    async def _wake_when_ready(self, vehicle: mb.Vehicle) -> None:
        """Wake the dispatcher once the vehicle's position and battery are known (`_is_free`
        needs both; the battery comes at 1 Hz): the wake-up at attach may come before, and
        telemetry alone wakes nothing, so the vehicle would wait for the watchdog."""
        with contextlib.suppress(TimeoutError):
            await vehicle.wait_until(
                lambda s: not math.isnan(s.lat_deg) and not math.isnan(s.battery_remaining_pct), 30.0
            )
            self.wake()

    async def _wait_fresh_state(self, vehicle: mb.Vehicle) -> None:
        with contextlib.suppress(TimeoutError):
            await vehicle.wait_until(lambda s: s.mission_total > 0 and not math.isnan(s.lat_deg), 3.0)

    # ---- MQTT intake ----

    def wake_soon(self) -> None:
        """Wake the dispatcher for new tasks: at once, unless a pass ran in the last
        INTAKE_WAKE_S; then at the end of that interval. A flood of submissions costs one
        dispatch pass per interval, not one per burst (a pass with free vehicles reads every
        open task); a lone submission is dispatched at once."""
        if self._wake_timer is not None:
            return
        wait_s = self.last_pass_s + INTAKE_WAKE_S - time.monotonic()
        if wait_s <= 0:
            self.wake()
        else:
            self._wake_timer = asyncio.get_running_loop().call_later(wait_s, self._timed_wake)

    def wake_at(self, until_s: float, now_s: float) -> None:
        """Wake the dispatcher at mission time `until_s` (a Hold's end), as the simulator asks
        a holding vehicle again then: the watchdog alone would ask it up to `watchdog_s` wall
        seconds late, many mission minutes at a demo's speedup. The earliest asked for wins."""
        if not math.isfinite(until_s) or until_s <= now_s:
            return
        if self._hold_timer is not None:
            if self._hold_timer[0] <= until_s:
                return
            self._hold_timer[1].cancel()

        def wake() -> None:
            self._hold_timer = None
            self.wake()

        handle = asyncio.get_running_loop().call_later(self.wall_seconds(until_s - now_s), wake)
        self._hold_timer = (until_s, handle)

    def _timed_wake(self) -> None:
        self._wake_timer = None
        self.wake()

    # ---- status ----

    def set_state(
        self, task: StoredTask, state: TaskState, vehicle_id: str | None, reason: str | None
    ) -> StoredTask:
        """Move `task` (as the caller last saw it) to `state`: written, then published."""
        current = self.get_task(task.id) or task
        if current.state != task.state:
            # Two paths raced for one task (e.g. a deadline and a job ending): the first won.
            log.info("task %s: %s → %s dropped, it is %s by now", task.id, task.state, state, current.state)
            return current
        mission_s = self.mission_now()
        if task.id not in self.unwritten:
            try:
                updated = self.store.transition(
                    task.id, state, vehicle_id=vehicle_id, reason=reason, mission_s=mission_s
                )
            except InvalidTransitionError as err:  # not a race (checked above): a bug, say so
                log.error("refused change of state: %s", err)
                return current
            except StoreWriteError as err:
                log.error("task %s: cannot record %s yet, kept in memory: %s", task.id, state, err)
            else:
                self.intake.open_count -= state in TERMINAL
                self.publish_status(updated)
                return updated
        return self._keep_unwritten(current, state, vehicle_id, reason, mission_s)

    def _keep_unwritten(
        self,
        current: StoredTask,
        state: TaskState,
        vehicle_id: str | None,
        reason: str | None,
        mission_s: float,
    ) -> StoredTask:
        if state not in ALLOWED_TRANSITIONS[current.state]:
            log.error("refused change of state: task %s: %s → %s", current.id, current.state, state)
            return current
        vehicle = None if state is TaskState.ACCEPTED else (vehicle_id or current.vehicle_id)
        updated = replace(current, state=state, vehicle_id=vehicle, reason=reason)
        self.intake.open_count -= state in TERMINAL
        self.unwritten[current.id] = updated
        self.unwritten_log.append((current.id, state, vehicle_id, reason, mission_s))
        return updated

    def write_unwritten(self) -> None:
        """Write, in order, the changes of state the store refused before; publish each once written."""
        while self.unwritten_log:
            task_id, state, vehicle_id, reason, mission_s = self.unwritten_log[0]
            try:
                updated = self.store.transition(
                    task_id, state, vehicle_id=vehicle_id, reason=reason, mission_s=mission_s
                )
            except StoreWriteError:
                return  # still full: the next dispatch pass tries again
            except StoreError as err:
                log.error("dropping an unwritable change of state: %s", err)
                updated = None
            self.unwritten_log.pop(0)
            if not any(entry[0] == task_id for entry in self.unwritten_log):
                self.unwritten.pop(task_id, None)
            if updated is not None:
                self.publish_status(updated)
        log.debug("every change of state is in the store")

    def get_task(self, task_id: str) -> StoredTask | None:
        """The task as the daemon sees it: the store's, or a change not written yet."""
        return self.unwritten.get(task_id) or self.store.get(task_id)

    def open_tasks(self) -> list[StoredTask]:
        # A task still in the intake may be committed but not yet answered `accepted`: not
        # open before that answer is out, so its `assigned` cannot overtake it.
        pending = self.intake.pending
        tasks = [self.unwritten.get(t.id, t) for t in self.store.open_tasks() if t.id not in pending]
        return [t for t in tasks if t.state not in TERMINAL]

    def publish_status(self, task: StoredTask, note: str | None = None) -> None:
        msg = TaskStatusMsg(
            id=task.id,
            state=task.state.value,
            vehicle=task.vehicle_id,
            reason=note or task.reason,
            at=time.time(),
            mission_s=self.mission_now(),
        )
        self.post(self.topics.status(task.id), msg)

    def release(self, task: StoredTask, reason: str) -> None:
        current = self.get_task(task.id)
        if current is not None and current.state in (TaskState.ASSIGNED, TaskState.IN_PROGRESS):
            self.set_state(current, TaskState.ACCEPTED, None, reason)

    def publish_vehicle(self, tv: TrackedVehicle) -> None:
        s = tv.state
        if s is None:
            return
        soc_pct = self.soc_estimate(tv) * 100.0
        battery_age_s = age_s(s.battery_at_s, time.monotonic(), self.config.time_scale)
        stale = battery_stale(s, time.monotonic(), self.config.time_scale, self.freshness)
        key = (s.armed, s.mode, s.landed_state, s.link_up, tv.in_service, tv.job.task_id if tv.job else None,
               round(s.lat_deg, 5), round(s.lon_deg, 5), round(soc_pct, 0), stale)  # fmt: skip
        if key == tv.published:
            return
        tv.published = key
        msg = VehicleStateMsg(
            id=tv.id,
            system_id=tv.entry.system_id,
            lat=s.lat_deg if not math.isnan(s.lat_deg) else 0.0,
            lon=s.lon_deg if not math.isnan(s.lon_deg) else 0.0,
            rel_alt_m=s.rel_alt_m if not math.isnan(s.rel_alt_m) else 0.0,
            soc_pct=min(100.0, max(0.0, soc_pct)) if not math.isnan(soc_pct) else 0.0,
            battery_age_s=battery_age_s if math.isfinite(battery_age_s) else None,
            mode=s.mode,
            armed=s.armed,
            landed_state=s.landed_state.value,
            task=tv.job.task_id if tv.job else None,
            link_up=s.link_up,
            in_service=tv.in_service,
            reason=tv.reason,
            at=time.time(),
        )
        self.post(self.topics.vehicle_state(tv.id), msg, retain=True)

    # ---- dispatch ----

    def decision(
        self,
        tv: TrackedVehicle,
        action: Literal["serve", "charge", "hold"],
        task: str | None,
        station: str | None,
        why: str,
    ) -> None:
        self.decisions += 1
        msg = DecisionMsg(
            at=time.time(),
            mission_s=self.mission_now(),
            vehicle=tv.id,
            action=action,
            task=task,
            station=station,
            reason=why,
        )
        self.post(self.topics.events, msg)

    # ---- snapshot ----

    # ---- jobs ----

    def spawn(self, coro: Coroutine[Any, Any, None], name: str) -> asyncio.Task[None]:
        if self._group is None or self.stopped.is_set():
            coro.close()
            raise RuntimeError("daemon is not running")
        task = self._group.create_task(coro, name=name)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    def start_job(
        self, tv: TrackedVehicle, job: Job, *, speed: SpeedLevel = SpeedLevel.CRUISE, resume: bool = False
    ) -> None:
        tv.job = job
        job.task = self.spawn(self.jobs.run(tv, job, speed, resume), f"job-{tv.id}")
        if self.micro_exec is not None:
            self.micro_exec.follow(tv, job)

    def cancel_job(self, tv: TrackedVehicle, release_reason: str | None = None) -> None:
        job = tv.job
        if job is None:
            return
        tv.job = None
        if job.task is not None and job.task is not asyncio.current_task():
            job.task.cancel()
        if release_reason is not None and job.task_id is not None:
            task = self.get_task(job.task_id)
            if task is not None:
                self.release(task, release_reason)


_WAKING_EVENTS = frozenset(
    {
        mb.EventKind.MISSION_ITEM_REACHED,
        mb.EventKind.MISSION_COMPLETE,
        mb.EventKind.LANDED,
        mb.EventKind.IN_AIR,
        mb.EventKind.BATTERY_LOW,
        mb.EventKind.BATTERY_CRITICAL,
        mb.EventKind.LINK_LOST,
        mb.EventKind.LINK_REGAINED,
        mb.EventKind.DISARMED,
        mb.EventKind.CONFLICT,
    }
)
