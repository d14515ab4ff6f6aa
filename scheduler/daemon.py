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
from collections import Counter
from collections.abc import Callable, Coroutine, Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np

import mavlink_bridge as mb
from mock_vehicle.physics.battery import usable_capacity_wh
from policies.estimates import leg_durations_s, spec_costs
from policies.interface import (
    Charge,
    FleetArrays,
    FleetSnapshot,
    Hold,
    MacroAction,
    Policy,
    Serve,
    SpeedLevel,
    StationView,
    TaskView,
    VehicleStatus,
    VehicleView,
)
from policies.micro import MAX_HOVERS_PER_LEG, MICRO_HOVER_S
from policies.registry import load as load_policy
from scheduler.bus import BusAuthError, BusError, MqttBus
from scheduler.config import DaemonConfig, VehicleEntry
from scheduler.freshness import FreshnessRules, age_s, estimated_soc, stale_reason
from scheduler.micro_exec import MicroExecutor, fleet_wind
from scheduler.mqtt_api import (
    DecisionMsg,
    PayloadError,
    TaskRejectedMsg,
    TaskStatusMsg,
    TaskSubmit,
    Topics,
    VehicleStateMsg,
    parse_cancel,
    parse_submit,
)
from scheduler.store import (
    ALLOWED_TRANSITIONS,
    InvalidTransitionError,
    NewTask,
    StoredTask,
    StoreError,
    StoreWriteError,
    TaskState,
    TaskStore,
)
from scheduler.supervisor import (
    OverrideKind,
    StationFacts,
    VehicleFacts,
    arrival_soc,
    is_transient,
    retry_backoff_s,
    safety_override,
)

log = logging.getLogger(__name__)

NEAR_M = 8.0  # within this of a target, a vehicle is there
CRUISE_ALT_M = 30.0
INTAKE_BATCH_MAX = 500  # submissions per store transaction
PUBLISH_BATCH = 64  # statuses handed to the bus at once
EXIT_DRAIN_S = 5.0  # what the publisher gets to send its queue on exit
EXIT_TASKS_S = 3.0  # what cancelled loops and jobs get to finish on exit
INTAKE_WAKE_S = 0.25  # new tasks reach the dispatcher within this (vehicle events: at once)
MISSION_STATE_NO_MISSION = 1
MISSION_STATE_NOT_STARTED = 2
MISSION_STATE_ACTIVE = 3
MISSION_STATE_COMPLETE = 5
TERMINAL = {TaskState.COMPLETED, TaskState.FAILED, TaskState.EXPIRED, TaskState.CANCELLED}


class JobAborted(Exception):  # noqa: N818 - control flow inside a job
    """A job that cannot go on; its task fails (`fail_task`) or goes back to the pool."""

    def __init__(self, reason: str, fail_task: bool = False, vehicle_fault: bool = False) -> None:
        super().__init__(reason)
        self.reason = reason
        self.fail_task = fail_task
        # The vehicle's own doing (it claimed what it was not seen to do, or made no progress):
        # counted as a refusal, so a vehicle that keeps at it is put out of service.
        self.vehicle_fault = vehicle_fault


@dataclass
class Job:
    kind: Literal["serve", "charge"]
    task_id: str | None = None
    station_id: str | None = None
    target_soc: float = 0.95
    task: asyncio.Task[None] | None = None


@dataclass(frozen=True)
class VehicleFailsafe:
    """A vehicle's own battery failsafe (PX4: BAT_LOW_THR, BAT_CRIT_THR, BAT_EMERGEN_THR,
    COM_LOW_BAT_ACT), in %, and where the figures came from ("vehicle" or "config")."""

    low_pct: float
    critical_pct: float
    emergency_pct: float
    action: int
    source: str


FAILSAFE_PARAMS_TIMEOUT_S = 5.0
# The policies' reserve on arrival is kept at least this far above a vehicle's BAT_CRIT_THR.
PLANNING_MARGIN_PCT = 1.0
# A mission that ended before the vehicle was reported at the task: wait this long (wall s) for
# reports at least POSITION_SETTLE_WALL_S newer than the last one (it may still be braking).
END_POSITION_WAIT_S = 2.0
POSITION_SETTLE_WALL_S = 0.3
# A service seen for its time less this (mission s) still counts (position reports come in steps).
SERVICE_TOLERANCE_S = 2.0  # wall seconds for the four parameter reads at attach


@dataclass
class TrackedVehicle:
    entry: VehicleEntry
    vehicle: mb.Vehicle | None = None
    job: Job | None = None
    in_service: bool = True
    reason: str | None = None
    failures: int = 0  # refused commands or uploads in a row
    timeouts: int = 0  # unanswered ones in a row (see supervisor.is_transient)
    retry_after_s: float = 0.0  # monotonic: not dispatched before (backing off after a timeout)
    published: tuple[object, ...] = field(default_factory=tuple)
    last_event_s: float | None = None  # monotonic time of the last event that ended a job
    recovering: bool = True  # until we know what it was doing before a restart: not free
    failsafe: VehicleFailsafe | None = None  # its battery failsafe, read at attach

    @property
    def id(self) -> str:
        return self.entry.id

    @property
    def state(self) -> mb.VehicleState | None:
        return self.vehicle.state if self.vehicle is not None else None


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
        self._station_of: dict[str, tuple[mb.VehicleState, str | None]] = {}  # see _at_station
        self.stations = {s.id: (s, *config.to_local(s.lat_deg, s.lon_deg)) for s in config.stations}
        self._wake = asyncio.Event()
        self._stopped = asyncio.Event()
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
        # Checked submissions waiting for the store's next transaction, by id (in arrival order).
        self._intake: dict[str, NewTask] = {}
        self._intake_ready = asyncio.Event()
        self._wake_timer: asyncio.TimerHandle | None = None
        self._hold_timer: tuple[float, asyncio.TimerHandle] | None = None  # (mission s, handle)
        self._last_pass_s = -math.inf  # monotonic start of the last dispatch pass
        self.intake_batch_max = INTAKE_BATCH_MAX  # 1: a transaction per submission (benchmark baseline)
        self._open_count = len(self.store.open_tasks())
        # Changes of state the store could not write yet (disk full): applied in memory, written
        # (and published) in order once it can. `_unwritten` is each task's state as we see it.
        self._unwritten: dict[str, StoredTask] = {}
        self._unwritten_log: list[tuple[str, TaskState, str | None, str | None, float]] = []
        self.intake_counts: dict[str, int] = {"accepted": 0, "duplicate": 0, "rejected": 0, "overloaded": 0}
        # The policy's micro level, if it has one, flies every job's leg (scheduler/micro_exec.py).
        self.micro_exec = MicroExecutor.for_daemon(self)
        th = config.thresholds
        self.freshness = FreshnessRules(th.battery_max_age_s, th.position_max_age_s)
        self._costs = spec_costs(config.vehicle_spec)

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
            hover_drain_w=self._costs.hover_w,
        )

    def stale_reason(self, tv: TrackedVehicle) -> str | None:
        s = tv.state
        if s is None:
            return "not heard yet"
        return stale_reason(s, time.monotonic(), self.config.time_scale, self.freshness)

    def _failsafe(self, tv: TrackedVehicle) -> VehicleFailsafe:
        if tv.failsafe is not None:
            return tv.failsafe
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
        floor_pct = self._failsafe(tv).critical_pct + PLANNING_MARGIN_PCT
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
        self.bus.subscribe(self.topics.submit, self._on_submit)
        self.bus.subscribe(self.topics.cancel, self._on_cancel)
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
            self._spawn(self._attach(tv), f"attach-{tv.id}")
        self._publisher_task = self._group.create_task(self._publisher(), name="publisher")
        self._spawn(self._intake_writer(), "intake")
        self._spawn(self._dispatch_loop(), "dispatcher")
        self._spawn(self._watchdog(), "watchdog")

    async def __aexit__(self, *exc: object) -> None:
        self._stopped.set()
        self._wake.set()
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
        self._stopped.set()
        self._wake.set()

    async def wait_stopped(self) -> None:
        await self._stopped.wait()

    def _post(self, topic: str, msg: object, retain: bool = False) -> None:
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
            if any(m is None for _, m, _ in batch) and self._stopped.is_set():
                return

    def _links_by_url(self) -> dict[str, list[VehicleEntry]]:
        out: dict[str, list[VehicleEntry]] = {}
        for e in self.config.vehicles:
            out.setdefault(e.url, []).append(e)
        return out

    # ---- vehicles ----

    async def _attach(self, tv: TrackedVehicle) -> None:
        link = self._links[tv.entry.url]
        while not self._stopped.is_set():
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
        self._wake.set()
        self._spawn(self._wake_when_ready(tv.vehicle), f"ready-{tv.id}")
        async for event in tv.vehicle.events():
            if event.kind is mb.EventKind.LINK_REGAINED and tv.reason == "link lost":
                tv.reason = None
            if event.kind is mb.EventKind.MISSION_COMPLETE and (tv.job is None or tv.job.kind == "serve"):
                # A served task's end. A charge flight's end is not: the charge job ends later,
                # when the pack is full enough (stamped when that job ends).
                tv.last_event_s = event.time_s
            if event.kind in _WAKING_EVENTS:
                self._wake.set()
            if self._stopped.is_set():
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
            return VehicleFailsafe(
                th.battery_critical_pct, th.failsafe_critical_pct, th.failsafe_emergency_pct, 3, "config"
            )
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
        mine = [t for t in self._open_tasks() if t.vehicle_id == tv.id and t.state != TaskState.ACCEPTED]
        if not mine:
            return
        task, others = mine[0], mine[1:]
        for other in others:  # one vehicle flies one task: any other it held goes back
            self._release(other, "its vehicle had another task when the daemon restarted")
        try:
            items = await vehicle.download_mission()
        except mb.BridgeError as err:
            self._release(task, f"could not read the vehicle's mission after a restart: {err}")
            return
        if not _mission_serves(items, task):
            self._release(task, "the vehicle is not flying this task any more")
            return
        await self._wait_fresh_state(vehicle)
        state = vehicle.state
        if state.mission_state == MISSION_STATE_COMPLETE:
            self._finish_while_away(tv, task)
            return
        if state.mission_state != MISSION_STATE_ACTIVE or not state.armed:
            # Uploaded but not started (killed in between), paused, or landed: fly it afresh.
            log.info("vehicle %s: task %s was not under way after a restart; starting it", tv.id, task.id)
            self._start_job(tv, Job("serve", task_id=task.id))
            return
        log.info("vehicle %s: resuming task %s after a restart", tv.id, task.id)
        self._start_job(tv, Job("serve", task_id=task.id), resume=True)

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
            task = self._set_state(task, TaskState.IN_PROGRESS, tv.id, "reached while the daemon was down")
        self._set_state(task, TaskState.COMPLETED if on_time else TaskState.FAILED, tv.id, why)

    async def _wake_when_ready(self, vehicle: mb.Vehicle) -> None:
        """Wake the dispatcher once the vehicle's position and battery are known (`_is_free`
        needs both; the battery comes at 1 Hz): the wake-up at attach may come before, and
        telemetry alone wakes nothing, so the vehicle would wait for the watchdog."""
        with contextlib.suppress(TimeoutError):
            await vehicle.wait_until(
                lambda s: not math.isnan(s.lat_deg) and not math.isnan(s.battery_remaining_pct), 30.0
            )
            self._wake.set()

    async def _wait_fresh_state(self, vehicle: mb.Vehicle) -> None:
        with contextlib.suppress(TimeoutError):
            await vehicle.wait_until(lambda s: s.mission_total > 0 and not math.isnan(s.lat_deg), 3.0)

    # ---- MQTT intake ----

    async def _on_submit(self, topic: str, payload: bytes) -> None:
        now = self.mission_now()
        try:
            req = parse_submit(payload)
        except PayloadError as err:
            note = f"; this resubmission: {err.reason}"
            if err.task_id is None or not self._answer_known(err.task_id, note):
                self._reject(err.task_id, err.reason, topic)
            return
        if req.id in self._intake:  # answered when the burst it waits in is committed
            self.intake_counts["duplicate"] += 1
            return
        reason = self._refusal(req, now)
        if reason is not None:
            if not self._answer_known(req.id):  # a stored id hears its status, not this refusal
                if reason.startswith("overloaded:"):
                    self.intake_counts["overloaded"] += 1  # refusals sent, not a full fleet's known ids
                self._reject(req.id, reason)
            return
        # New, or stored before: the writer tells (a stored id is answered with its status).
        deadline_s = self._deadline_s(req, now)
        east, north = self.config.to_local(req.lat, req.lon)
        self._intake[req.id] = NewTask(
            req.id, req.lat, req.lon, req.alt, east, north, now, deadline_s, req.service_s, req.priority
        )
        self._intake_ready.set()

    def _answer_known(self, task_id: str, note: str = "") -> bool:
        """Answer a submission of an id we already have with its status; False for a new id."""
        if task_id in self._intake:  # answered when the burst it waits in is committed
            self.intake_counts["duplicate"] += 1
            return True
        existing = self._get(task_id)
        if existing is None:
            return False
        self.intake_counts["duplicate"] += 1
        self._publish_status(existing, note=f"duplicate submission; the task was stored before{note}")
        return True

    def _deadline_s(self, req: TaskSubmit, now: float) -> float:
        if req.deadline is not None:  # absolute: as far ahead of now as the client's clock says
            return now + (req.deadline - time.time()) * self.config.time_scale
        return now + float(req.deadline_in_s or 0.0)

    def _refusal(self, req: TaskSubmit, now: float) -> str | None:
        """Why a new, well-formed submission cannot be taken, or None."""
        if not self.config.contains(req.lat, req.lon):
            return f"({req.lat}, {req.lon}) is outside the operating area"
        deadline_s = self._deadline_s(req, now)
        if not math.isfinite(deadline_s):
            return "the deadline is not a finite time"
        if deadline_s <= now:
            return "the deadline is in the past"
        if deadline_s < now + req.service_s:
            return "the deadline leaves less time than the service takes"
        cfg = self.config
        if len(self._intake) >= cfg.max_pending_submissions:
            return f"overloaded: {len(self._intake)} submissions wait for the store; submit again later"
        if self._open_count + len(self._intake) >= cfg.max_open_tasks:
            return f"overloaded: the fleet has {cfg.max_open_tasks} open tasks, its limit; submit again later"
        return None

    async def _intake_writer(self) -> None:
        """Commit what waits in the intake, a burst per transaction (off the loop), then answer."""
        while True:
            await self._intake_ready.wait()
            self._intake_ready.clear()
            while self._intake:
                batch = list(self._intake.values())[: self.intake_batch_max]
                try:
                    results = await asyncio.to_thread(
                        self.store.submit_many, batch, mission_s=self.mission_now()
                    )
                except Exception as err:  # whatever it is, every submitter hears why
                    why = err.reason if isinstance(err, StoreWriteError) else str(err)
                    log.error("task store refused %d submissions: %s", len(batch), err)
                    for task in batch:
                        del self._intake[task.id]
                        self._reject(task.id, f"the task store cannot take new work now ({why})")
                    continue
                for stored, created in results:
                    self._intake.pop(stored.id, None)
                    if created:
                        self._open_count += 1
                        self.intake_counts["accepted"] += 1
                        self._publish_status(stored)
                    else:
                        self.intake_counts["duplicate"] += 1
                        self._publish_status(
                            self._get(stored.id) or stored,
                            note="duplicate submission; the task was stored before",
                        )
                self._wake_soon()

    def _wake_soon(self) -> None:
        """Wake the dispatcher for new tasks: at once, unless a pass ran in the last
        INTAKE_WAKE_S; then at the end of that interval. A flood of submissions costs one
        dispatch pass per interval, not one per burst (a pass with free vehicles reads every
        open task); a lone submission is dispatched at once."""
        if self._wake_timer is not None:
            return
        wait_s = self._last_pass_s + INTAKE_WAKE_S - time.monotonic()
        if wait_s <= 0:
            self._wake.set()
        else:
            self._wake_timer = asyncio.get_running_loop().call_later(wait_s, self._timed_wake)

    def _wake_at(self, until_s: float, now_s: float) -> None:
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
            self._wake.set()

        handle = asyncio.get_running_loop().call_later(self.wall_seconds(until_s - now_s), wake)
        self._hold_timer = (until_s, handle)

    def _timed_wake(self) -> None:
        self._wake_timer = None
        self._wake.set()

    def _reject(self, task_id: str | None, reason: str, source_topic: str = "") -> None:
        log.info("rejected %s: %s", task_id or "<unreadable>", reason)
        self.intake_counts["rejected"] += 1
        if task_id:
            msg: object = TaskStatusMsg(
                id=task_id,
                state="rejected",
                vehicle=None,
                reason=reason,
                at=time.time(),
                mission_s=self.mission_now(),
            )
            self._post(self.topics.status(task_id), msg)
        else:
            msg = TaskRejectedMsg(
                source_topic=source_topic, reason=reason, at=time.time(), mission_s=self.mission_now()
            )
            self._post(self.topics.rejected, msg)

    async def _on_cancel(self, topic: str, payload: bytes) -> None:
        try:
            req = parse_cancel(payload)
        except PayloadError as err:
            self._reject(err.task_id, err.reason, topic)
            return
        with contextlib.suppress(TimeoutError):  # a cancel right behind its submit: let it land
            async with asyncio.timeout(5.0):
                while req.id in self._intake:
                    await asyncio.sleep(0.01)
        task = self._get(req.id)
        if task is None:
            self._reject(req.id, "no such task")
            return
        if task.state in TERMINAL:
            self._publish_status(task, note="already finished")
            return
        tv = self.vehicles.get(task.vehicle_id or "")
        if tv is not None and tv.job is not None and tv.job.task_id == task.id:
            self._cancel_job(tv)
            if tv.vehicle is not None and tv.vehicle.state.in_air:
                self._spawn(self._hold(tv), f"hold-{tv.id}")
        self._set_state(task, TaskState.CANCELLED, None, "cancelled by the operator")
        self._wake.set()

    # ---- status ----

    def _set_state(
        self, task: StoredTask, state: TaskState, vehicle_id: str | None, reason: str | None
    ) -> StoredTask:
        """Move `task` (as the caller last saw it) to `state`: written, then published."""
        current = self._get(task.id) or task
        if current.state != task.state:
            # Two paths raced for one task (e.g. a deadline and a job ending): the first won.
            log.info("task %s: %s → %s dropped, it is %s by now", task.id, task.state, state, current.state)
            return current
        mission_s = self.mission_now()
        if task.id not in self._unwritten:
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
                self._open_count -= state in TERMINAL
                self._publish_status(updated)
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
        self._open_count -= state in TERMINAL
        self._unwritten[current.id] = updated
        self._unwritten_log.append((current.id, state, vehicle_id, reason, mission_s))
        return updated

    def _write_unwritten(self) -> None:
        """Write, in order, the changes of state the store refused before; publish each once written."""
        while self._unwritten_log:
            task_id, state, vehicle_id, reason, mission_s = self._unwritten_log[0]
            try:
                updated = self.store.transition(
                    task_id, state, vehicle_id=vehicle_id, reason=reason, mission_s=mission_s
                )
            except StoreWriteError:
                return  # still full: the next dispatch pass tries again
            except StoreError as err:
                log.error("dropping an unwritable change of state: %s", err)
                updated = None
            self._unwritten_log.pop(0)
            if not any(entry[0] == task_id for entry in self._unwritten_log):
                self._unwritten.pop(task_id, None)
            if updated is not None:
                self._publish_status(updated)
        log.debug("every change of state is in the store")

    def _get(self, task_id: str) -> StoredTask | None:
        """The task as the daemon sees it: the store's, or a change not written yet."""
        return self._unwritten.get(task_id) or self.store.get(task_id)

    def _open_tasks(self) -> list[StoredTask]:
        # A task still in the intake may be committed but not yet answered `accepted`: not
        # open before that answer is out, so its `assigned` cannot overtake it.
        tasks = [self._unwritten.get(t.id, t) for t in self.store.open_tasks() if t.id not in self._intake]
        return [t for t in tasks if t.state not in TERMINAL]

    def _publish_status(self, task: StoredTask, note: str | None = None) -> None:
        msg = TaskStatusMsg(
            id=task.id,
            state=task.state.value,
            vehicle=task.vehicle_id,
            reason=note or task.reason,
            at=time.time(),
            mission_s=self.mission_now(),
        )
        self._post(self.topics.status(task.id), msg)

    def _release(self, task: StoredTask, reason: str) -> None:
        current = self._get(task.id)
        if current is not None and current.state in (TaskState.ASSIGNED, TaskState.IN_PROGRESS):
            self._set_state(current, TaskState.ACCEPTED, None, reason)

    def _publish_vehicle(self, tv: TrackedVehicle) -> None:
        s = tv.state
        if s is None:
            return
        soc_pct = self.soc_estimate(tv) * 100.0
        battery_age_s = age_s(s.battery_at_s, time.monotonic(), self.config.time_scale)
        stale = battery_age_s > self.freshness.battery_max_age_s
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
        self._post(self.topics.vehicle_state(tv.id), msg, retain=True)

    # ---- dispatch ----

    async def _watchdog(self) -> None:
        while not self._stopped.is_set():
            await asyncio.sleep(self.config.watchdog_s)
            self._wake.set()

    async def _dispatch_loop(self) -> None:
        while not self._stopped.is_set():
            await self._wake.wait()
            self._wake.clear()
            if self._stopped.is_set():
                return
            try:
                await self.dispatch_once()
            except Exception:
                log.exception("dispatch failed; trying again at the next wake-up")

    async def dispatch_once(self) -> None:
        self._last_pass_s = time.monotonic()
        now = self.mission_now()
        if self._unwritten_log:
            self._write_unwritten()
        self._expire(now)
        self._supervise()
        for tv in self.vehicles.values():
            self._publish_vehicle(tv)
        free = [tv for tv in self.vehicles.values() if self._is_free(tv)]
        if not free:
            return
        snapshot = self.snapshot(now)
        actions: Mapping[str, MacroAction] = self.policy.decide(snapshot)
        taken: set[str] = set()
        for tv in free:
            action = actions.get(tv.id, Hold())
            if isinstance(action, Hold):
                tv.last_event_s = None  # idle by choice: not a reaction to time
                if action.until_s is not None:
                    self._wake_at(action.until_s, now)
            if isinstance(action, Serve):
                if action.task_id in taken:
                    continue
                task = self._get(action.task_id)
                if task is None or task.state != TaskState.ACCEPTED:
                    continue
                taken.add(action.task_id)
                self._set_state(task, TaskState.ASSIGNED, tv.id, None)
                self._start_job(tv, Job("serve", task_id=task.id, station_id=None), speed=action.speed)
                self._decision(tv, "serve", task.id, None, "policy")
            elif isinstance(action, Charge):
                self._start_job(tv, Job("charge", station_id=action.station_id, target_soc=action.target_soc))
                self._decision(tv, "charge", None, action.station_id, "policy")

    def _is_free(self, tv: TrackedVehicle) -> bool:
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
            and self.stale_reason(tv) is None
        )

    def _expire(self, now: float) -> None:
        if not self._intake:  # while a burst is being committed, the store already counts it
            self._open_count = self.store.open_count()
        for due in self.store.open_tasks(due_by_s=now):  # only those past their deadline: cheap
            task = self._unwritten.get(due.id, due)
            if task.state in TERMINAL or task.id in self._intake:
                continue
            if task.state == TaskState.ACCEPTED:
                self._set_state(task, TaskState.EXPIRED, None, "nobody could take it before its deadline")
            else:
                tv = self.vehicles.get(task.vehicle_id or "")
                if tv is not None and tv.job is not None and tv.job.task_id == task.id:
                    self._cancel_job(tv)
                    self._spawn(self._hold(tv), f"hold-{tv.id}")
                self._set_state(
                    task, TaskState.FAILED, task.vehicle_id, "deadline passed before the service ended"
                )

    def _vehicle_facts(
        self, tv: TrackedVehicle, s: mb.VehicleState, wind: tuple[float, float]
    ) -> VehicleFacts:
        """What the supervisor rules on: the estimated charge, the age of the battery reading,
        and the charge on arrival at the station the vehicle reaches with the most left."""
        east, north = self._local(s)
        soc = self.soc_estimate(tv)
        arrival_pct, arrival_id = math.nan, None
        charge_id, charge_arrival_pct = None, math.nan
        if s.in_air and self.stations and not math.isnan(east) and not math.isnan(soc):
            ids = list(self.stations)
            left = arrival_soc(
                soc, east, north,
                np.array([self.stations[i][1] for i in ids]), np.array([self.stations[i][2] for i in ids]),
                self._costs, self.capacity_wh(tv), *wind, self.config.thresholds.reach_energy_margin,
            )  # fmt: skip
            best = int(np.argmax(left))
            arrival_pct, arrival_id = float(left[best]) * 100.0, ids[best]
            if tv.job is not None and tv.job.kind == "charge" and tv.job.station_id in ids:
                charge_id = tv.job.station_id
                charge_arrival_pct = float(left[ids.index(charge_id)]) * 100.0
        battery_age_s = age_s(s.battery_at_s, time.monotonic(), self.config.time_scale)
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
            at_station=not s.in_air and self._at_station(tv) is not None,
            consecutive_timeouts=tv.timeouts,
            battery_stale=battery_age_s > self.freshness.battery_max_age_s,
            arrival_pct=arrival_pct,
            arrival_station_id=arrival_id,
            failsafe_critical_pct=self._failsafe(tv).critical_pct,
            charge_station_id=charge_id,
            charge_arrival_pct=charge_arrival_pct,
        )

    def _supervise(self) -> None:
        stations = self._station_facts()
        th = self.config.thresholds
        wind_e, wind_n, _ = fleet_wind(tv.state for tv in self.vehicles.values())
        for tv in self.vehicles.values():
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
                self._cancel_job(tv, release_reason=f"vehicle out of service: {ruling.reason}")
                tv.in_service = False
                tv.reason = ruling.reason
                log.warning("vehicle %s out of service: %s", tv.id, ruling.reason)
            elif ruling.kind is OverrideKind.RELEASE:
                if tv.job is not None:
                    self._cancel_job(tv, release_reason=f"vehicle {tv.id}: {ruling.reason}")
                tv.reason = ruling.reason
            elif ruling.kind is OverrideKind.CHARGE and ruling.station_id is not None:
                self._cancel_job(tv, release_reason=f"vehicle {tv.id}: {ruling.reason}")
                self._start_job(tv, Job("charge", station_id=ruling.station_id))
                self._decision(tv, "charge", None, ruling.station_id, f"safety: {ruling.reason}")

    def _station_facts(self) -> list[StationFacts]:
        busy = Counter(self._at_station(tv) for tv in self.vehicles.values() if self._charging(tv))
        return [
            StationFacts(sid, east, north, st.pads - busy[sid])
            for sid, (st, east, north) in self.stations.items()
        ]

    def _decision(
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
        self._post(self.topics.events, msg)

    # ---- snapshot ----

    def _local(self, s: mb.VehicleState) -> tuple[float, float]:
        if math.isnan(s.lat_deg):
            return (math.nan, math.nan)
        return self.config.to_local(s.lat_deg, s.lon_deg)

    def _at_station(self, tv: TrackedVehicle) -> str | None:
        s = tv.state
        if s is None or s.in_air or math.isnan(s.lat_deg):
            return None
        # Asked for every vehicle once per station in each pass (the supervisor's and the
        # snapshot's pad counts): with 50 vehicles that was most of the event loop's time.
        # A VehicleState is replaced whole on every update, so the answer holds while it does.
        cached = self._station_of.get(tv.id)
        if cached is not None and cached[0] is s:
            return cached[1]
        east, north = self._local(s)
        found = next(
            (
                sid
                for sid, (_, se, sn) in self.stations.items()
                if math.hypot(se - east, sn - north) <= NEAR_M
            ),
            None,
        )
        self._station_of[tv.id] = (s, found)
        return found

    def _charging(self, tv: TrackedVehicle) -> bool:
        s = tv.state
        return s is not None and s.battery_charge_state == 7  # MAV_BATTERY_CHARGE_STATE_CHARGING

    def snapshot(self, now: float) -> FleetSnapshot:
        spec = self.config.vehicle_spec
        open_tasks = self._open_tasks()
        # Over its task (`in_progress`) a vehicle serves: the policies' estimates of when it
        # frees up, and AH-SMDP's status channel, read SERVING as the simulator reports it.
        serving = {t.vehicle_id for t in open_tasks if t.state == TaskState.IN_PROGRESS}
        views = []
        for tv in self.vehicles.values():
            s = tv.state
            if s is None:
                continue
            east, north = self._local(s)
            if not s.link_up:
                status = VehicleStatus.LOST
            elif tv.job is not None and tv.job.kind == "charge":
                status = VehicleStatus.CHARGING if self._charging(tv) else VehicleStatus.CRUISING
            elif tv.job is not None:
                status = VehicleStatus.SERVING if tv.id in serving else VehicleStatus.CRUISING
            elif self._charging(tv):
                status = VehicleStatus.CHARGING
            else:
                status = VehicleStatus.HOLDING if s.in_air else VehicleStatus.LANDED
            views.append(
                VehicleView(
                    tv.id,
                    east,
                    north,
                    0.0 if not s.in_air else (s.rel_alt_m if not math.isnan(s.rel_alt_m) else 0.0),
                    soc if not math.isnan(soc := self.planning_soc(tv)) else 0.0,
                    tv.entry.state_of_health,
                    usable_capacity_wh(spec.battery, tv.entry.state_of_health),
                    status,
                    self._is_free(tv),
                    tv.job.task_id if tv.job else None,
                    self._at_station(tv),
                    s.vel_east_m_s if not math.isnan(s.vel_east_m_s) else 0.0,
                    s.vel_north_m_s if not math.isnan(s.vel_north_m_s) else 0.0,
                )  # fmt: skip
            )
        tasks = tuple(
            TaskView(
                t.id, t.east_m, t.north_m, t.release_s, t.deadline_s, t.service_s, t.priority, t.vehicle_id
            )
            for t in open_tasks
        )
        facts = {f.id: f for f in self._station_facts()}
        stations = tuple(
            StationView(
                sid,
                east,
                north,
                st.pads,
                st.pads - facts[sid].pads_free,
                0,
                st.charge_power_w,
                st.swap_time_s,
                0.8,
            )
            for sid, (st, east, north) in self.stations.items()
        )
        wind = fleet_wind(tv.state for tv in self.vehicles.values())  # PX4's estimates (WIND_COV)
        return FleetSnapshot(now, FleetArrays.from_views(views), tasks, stations, spec, *wind)

    # ---- jobs ----

    def _spawn(self, coro: Coroutine[Any, Any, None], name: str) -> asyncio.Task[None]:
        if self._group is None or self._stopped.is_set():
            coro.close()
            raise RuntimeError("daemon is not running")
        task = self._group.create_task(coro, name=name)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    def _start_job(
        self, tv: TrackedVehicle, job: Job, *, speed: SpeedLevel = SpeedLevel.CRUISE, resume: bool = False
    ) -> None:
        tv.job = job
        job.task = self._spawn(self._run_job(tv, job, speed, resume), f"job-{tv.id}")
        if self.micro_exec is not None:
            self.micro_exec.follow(tv, job)

    def _cancel_job(self, tv: TrackedVehicle, release_reason: str | None = None) -> None:
        job = tv.job
        if job is None:
            return
        tv.job = None
        if job.task is not None and job.task is not asyncio.current_task():
            job.task.cancel()
        if release_reason is not None and job.task_id is not None:
            task = self._get(job.task_id)
            if task is not None:
                self._release(task, release_reason)

    def _count_failure(self, tv: TrackedVehicle, err: mb.BridgeError) -> None:
        """A refusal counts toward out of service at once; an unanswered command pauses the
        vehicle (backing off) and counts toward a longer limit (supervisor.is_transient)."""
        if is_transient(err):
            tv.timeouts += 1
            pause_s = retry_backoff_s(tv.timeouts, self.config.thresholds.command_retry_backoff_s)
            tv.retry_after_s = time.monotonic() + pause_s
            asyncio.get_running_loop().call_later(pause_s, self._wake.set)
            log.warning(
                "vehicle %s: %s (unanswered %d in a row; retry in %g s)", tv.id, err, tv.timeouts, pause_s
            )
        else:
            tv.failures += 1
            log.warning("vehicle %s: %s (refused %d in a row)", tv.id, err, tv.failures)

    async def _run_job(self, tv: TrackedVehicle, job: Job, speed: SpeedLevel, resume: bool) -> None:
        vehicle = tv.vehicle
        if vehicle is None:
            tv.job = None
            return
        try:
            if job.kind == "serve":
                await self._serve(tv, vehicle, job, speed, resume)
            else:
                await self._charge(tv, vehicle, job)
            tv.failures = tv.timeouts = 0
        except asyncio.CancelledError:
            raise
        except JobAborted as err:
            log.info("vehicle %s: job aborted: %s", tv.id, err.reason)
            if err.vehicle_fault:
                tv.failures += 1
                log.warning("vehicle %s: %s (faults %d in a row)", tv.id, err.reason, tv.failures)
            task = self._held_by(job.task_id, tv) if job.task_id is not None else None
            if task is not None and err.fail_task and task.state not in TERMINAL:
                self._set_state(task, TaskState.FAILED, tv.id, err.reason)
                self._spawn(self._hold(tv), f"hold-{tv.id}")
            elif task is not None:
                self._release(task, err.reason)
        except mb.BridgeError as err:
            self._count_failure(tv, err)
            task = self._held_by(job.task_id, tv) if job.task_id is not None else None
            if task is not None:
                self._release(task, f"vehicle {tv.id}: {err}")
        except Exception:  # a bug must not take the daemon down: log it, free the task
            log.exception("vehicle %s: job failed", tv.id)
            task = self._held_by(job.task_id, tv) if job.task_id is not None else None
            if task is not None:
                self._release(task, f"vehicle {tv.id}: internal error")
        finally:
            if job.kind == "charge":
                tv.last_event_s = time.monotonic()
            if tv.job is job:
                tv.job = None
            self._wake.set()

    def _task_target(self, task: StoredTask) -> tuple[float, float, float]:
        return task.lat_deg, task.lon_deg, task.alt_m

    async def _serve(
        self, tv: TrackedVehicle, v: mb.Vehicle, job: Job, speed: SpeedLevel, resume: bool
    ) -> None:
        task = self._get(job.task_id or "")
        if task is None:
            raise JobAborted("task vanished")
        lat, lon, alt = self._task_target(task)
        if not resume:
            items: list[mb.MissionItem] = []
            spec = self.config.vehicle_spec
            if speed is SpeedLevel.FAST:
                items.append(mb.ChangeSpeed(spec.max_airspeed_m_s))
            items.append(mb.Waypoint(lat, lon, alt, hold_s=task.service_s, acceptance_radius_m=2.0))
            self._upload_started(tv)
            await v.upload_mission(items)
            watch = MissionWatch(expected=len(items), boot_count=v.state.boot_count)
            self._check_take_off(v.state)
            if not v.state.armed:
                await v.arm()
            await v.start_mission()
            started_at_s = time.monotonic()
        else:
            watch = MissionWatch(boot_count=v.state.boot_count)
            started_at_s = -math.inf
        # A MISSION_CURRENT heard before our start may still say the last mission is complete.
        ended = _mission_ended_since(started_at_s)
        # After a restart, the time since the store last heard of the task counts as service
        # if the vehicle is over it when the service is watched (before this job writes anything).
        credit_s = self._served_before_restart(tv, task) if resume else 0.0
        await self._fly_to_task(tv, v, task, watch, ended)
        current = self._held_by(task.id, tv)
        if current is not None and current.state == TaskState.ASSIGNED:
            self._set_state(current, TaskState.IN_PROGRESS, tv.id, None)
        served_s = await self._watch_service(v, task, watch, ended, credit_s)
        current = self._held_by(task.id, tv)
        if current is not None and current.state == TaskState.IN_PROGRESS:
            if self.mission_now() <= task.deadline_s + 1e-6:
                note = f"seen over the task for {served_s:.0f} s of {task.service_s:.0f} s"
                self._set_state(current, TaskState.COMPLETED, tv.id, note)
            else:
                self._set_state(current, TaskState.FAILED, tv.id, "service ended after the deadline")

    def _over(self, task: StoredTask) -> Callable[[mb.VehicleState], bool]:
        """Whether a state shows the vehicle in the air within `NEAR_M` of the task."""
        east, north = task.east_m, task.north_m

        def over(s: mb.VehicleState) -> bool:
            if math.isnan(s.lat_deg) or not s.in_air:
                return False
            e, n = self.config.to_local(s.lat_deg, s.lon_deg)
            return math.hypot(e - east, n - north) <= NEAR_M

        return over

    def _reached(self, task: StoredTask) -> Callable[[mb.VehicleState], bool]:
        """Whether the vehicle has been seen at the task: a position report within `NEAR_M`, or
        the straight flight between two consecutive reports in the air passing within it (at
        a high time scale, or for a task with no service time, a vehicle flying through its
        waypoint may be reported on either side of it only)."""
        east, north = task.east_m, task.north_m
        last: tuple[float, float] | None = None
        seen = False  # once seen, seen

        def reached(s: mb.VehicleState) -> bool:
            nonlocal last, seen
            if seen:
                return True
            if math.isnan(s.lat_deg) or not s.in_air:
                last = None
                return False
            e, n = self.config.to_local(s.lat_deg, s.lon_deg)
            prev, last = last, (e, n)
            seen = math.hypot(e - east, n - north) <= NEAR_M or (
                prev is not None and _segment_distance_m(prev, (e, n), (east, north)) <= NEAR_M
            )
            return seen

        return reached

    def _leg_budget_s(self, v: mb.Vehicle, task: StoredTask) -> float:
        """Mission seconds the vehicle gets to be seen over its task before the task is taken
        from it (no progress): `progress_timeout_factor` × its expected leg (climb, the way at
        cruise in the mean wind, the micro level's hovers) + `progress_timeout_slack_s`."""
        th, c = self.config.thresholds, self._costs
        east, north = self._local(v.state)
        if math.isnan(east):
            return math.inf
        we, wn, _ = fleet_wind(tv.state for tv in self.vehicles.values())
        dur_s, _ = leg_durations_s(
            np.array([east]), np.array([north]), np.array([task.east_m]), np.array([task.north_m]),
            c.cruise_airspeed_m_s, we, wn,
        )  # fmt: skip
        expected_s = float(dur_s[0]) + c.cruise_alt_m / c.climb_rate_m_s + MAX_HOVERS_PER_LEG * MICRO_HOVER_S
        return th.progress_timeout_factor * expected_s + th.progress_timeout_slack_s

    async def _fly_to_task(
        self,
        tv: TrackedVehicle,
        v: mb.Vehicle,
        task: StoredTask,
        watch: MissionWatch,
        ended: Callable[[mb.VehicleState], bool],
    ) -> None:
        """Until the vehicle is seen over the task. A mission that ends (MISSION_CURRENT:
        complete) without the vehicle seen there is not a completion: the vehicle's word is not
        enough (the task goes back to the pool, counted against the vehicle)."""
        over = self._reached(task)
        came_down = _came_down()
        until_deadline_s = task.deadline_s - self.mission_now()
        budget_s = self._leg_budget_s(v, task)
        try:
            await v.wait_until(
                lambda s: watch.off_mission(s) is not None
                or over(s)
                or ended(s)
                or not s.link_up
                or came_down(s),
                max(self.wall_seconds(min(until_deadline_s, budget_s)), 0.1),
            )
        except TimeoutError:
            if budget_s < until_deadline_s:
                raise JobAborted(
                    f"no progress: not over the task {budget_s:.0f} s after the start "
                    f"(thresholds.progress_timeout_*)",
                    vehicle_fault=True,
                ) from None
            raise JobAborted("deadline passed on the way", fail_task=True) from None
        self._check_flying(v, watch, came_down)
        if not over(v.state) and ended(v.state):
            # MISSION_CURRENT may overtake the position report from the waypoint (no service
            # time): PX4 holds where the mission ended, so the next reports show where that is.
            heard_s = v.state.position_at_s
            with contextlib.suppress(TimeoutError):
                await v.wait_until(
                    lambda s: over(s) or s.position_at_s > heard_s + POSITION_SETTLE_WALL_S,
                    END_POSITION_WAIT_S,
                )
        if not over(v.state):  # the mission ended with the vehicle never seen at the task
            raise JobAborted(
                f"the vehicle reported its mission complete without being seen within {NEAR_M:g} m of "
                "the task",
                vehicle_fault=True,
            )

    def _served_before_restart(self, tv: TrackedVehicle, task: StoredTask) -> float:
        """The service a resumed job is credited with, if its vehicle is over the task when the
        daemon is back: the mission seconds since the store's last record of the task (its
        arrival, or its assignment when the vehicle arrived while the daemon was down). The one
        place the daemon takes on trust what it did not see: what the vehicle did in the dark."""
        history = self.store.history(task.id)
        mine = [e.mission_s for e in history if e.vehicle_id == tv.id and e.mission_s is not None]
        return max(0.0, self.mission_now() - mine[-1]) if mine else 0.0

    async def _watch_service(
        self,
        v: mb.Vehicle,
        task: StoredTask,
        watch: MissionWatch,
        ended: Callable[[mb.VehicleState], bool],
        credit_s: float = 0.0,
    ) -> float:
        """Until the mission moves on past the task; the mission seconds the vehicle was seen
        over it. Less than the service time (less one report's gap) is no completion."""
        seen = ServiceWatch(self._over(task))
        if credit_s > 0.0 and seen.over(v.state):
            seen.served_s = credit_s
        came_down = _came_down()
        deadline_wall = self.wall_seconds(task.deadline_s - self.mission_now())
        try:
            await v.wait_until(
                lambda s: seen.see(s)
                or watch.off_mission(s) is not None
                or ended(s)
                or not s.link_up
                or came_down(s),
                max(deadline_wall, 0.1),
            )
        except TimeoutError:
            raise JobAborted("deadline passed during the service", fail_task=True) from None
        self._check_flying(v, watch, came_down)
        if ended(v.state):
            # PX4 holds where the mission ended: the next report says whether it was still there.
            heard_ms = v.state.position_boot_ms
            with contextlib.suppress(TimeoutError):
                await v.wait_until(
                    lambda s: seen.see(s) or s.position_boot_ms != heard_ms, END_POSITION_WAIT_S
                )
            seen.see(v.state)
        if seen.served_s + seen.tolerance_s < task.service_s:
            raise JobAborted(
                f"the mission moved on after {seen.served_s:.0f} s seen over the task, of its "
                f"{task.service_s:.0f} s of service",
                vehicle_fault=True,
            )
        return seen.served_s

    @staticmethod
    def _check_flying(
        v: mb.Vehicle, watch: MissionWatch, came_down: Callable[[mb.VehicleState], bool] | None = None
    ) -> None:
        """Raise `JobAborted` (the task goes back to the pool) unless the vehicle is still on
        our mission with its link up, and (`came_down`) has not come down short of it."""
        if not v.state.link_up:
            raise JobAborted("link lost")
        why = watch.off_mission(v.state)
        if why is not None:
            raise JobAborted(why)
        if came_down is not None and came_down(v.state) and v.state.mission_state != MISSION_STATE_COMPLETE:
            raise JobAborted("the vehicle came down short of the task (a failsafe, or an operator's return)")

    async def _charge(self, tv: TrackedVehicle, v: mb.Vehicle, job: Job) -> None:
        st, east, north = self.stations[job.station_id or ""]
        if self._at_station(tv) != st.id:
            self._upload_started(tv)
            await v.upload_mission(
                [
                    mb.Waypoint(st.lat_deg, st.lon_deg, CRUISE_ALT_M, acceptance_radius_m=1.0),
                    mb.Land(st.lat_deg, st.lon_deg),
                ]
            )
            self._check_take_off(v.state)
            if not v.state.armed:
                await v.arm()
            await v.start_mission()
            await v.wait_until(_flight_over(), 3600.0)
            if not v.state.link_up:
                raise JobAborted("link lost")
            if self._at_station(tv) != st.id:
                raise JobAborted(f"landed away from {st.id} (the vehicle's own failsafe?)")
        target_pct = job.target_soc * 100.0 - 1.0
        # Charging happens on the pad by itself; wait until it is enough, or the pad gives up.
        await v.wait_until(
            lambda s: s.battery_remaining_pct >= target_pct or s.in_air or not s.link_up or (
                s.battery_charge_state != 7 and s.battery_remaining_pct >= 98.0
            ),
            self.wall_seconds(6 * 3600.0),
        )  # fmt: skip

    def _check_take_off(self, s: mb.VehicleState) -> None:
        """Refuse to start a mission from the ground on a pack at or below the critical level.
        PX4's own failsafe may have landed the vehicle while its job's upload was under way (a
        loaded machine: seconds), still armed for a moment after touchdown; starting the
        mission then takes it up again on a pack it cannot land with. The supervisor then
        rules on it (charge where it sits, or out of service)."""
        pct, critical = s.battery_remaining_pct, self.config.thresholds.battery_critical_pct
        if not s.in_air and not math.isnan(pct) and pct <= critical:  # on the ground: the report holds
            raise JobAborted(f"battery critical ({pct:.0f} %) on the ground: not taking off")

    def _held_by(self, task_id: str, tv: TrackedVehicle) -> StoredTask | None:
        """The task if this vehicle still holds it (it may have been released and handed on)."""
        task = self._get(task_id)
        if task is None or task.vehicle_id != tv.id or task.state in TERMINAL or tv.job is None:
            return None
        return task

    def _upload_started(self, tv: TrackedVehicle) -> None:
        """Record how long after the vehicle's last event its next mission went up (benchmarks)."""
        if tv.last_event_s is not None:
            self.reaction_s.append(time.monotonic() - tv.last_event_s)
            tv.last_event_s = None

    async def _hold(self, tv: TrackedVehicle) -> None:
        if tv.vehicle is None:
            return
        with contextlib.suppress(mb.BridgeError):
            await tv.vehicle.hold()


@dataclass
class ServiceWatch:
    """The seconds a vehicle was seen over its task, on the vehicle's own clock (the
    time_boot_ms of its position reports, which also runs at the mock's time scale): the time
    between consecutive reports that both show it there. `tolerance_s` allows for the gap
    before the first report over it (the largest gap seen, at least `SERVICE_TOLERANCE_S`)."""

    over: Callable[[mb.VehicleState], bool]
    served_s: float = 0.0
    largest_gap_s: float = 0.0
    _last_ms: int = -1
    _last_over: bool = False

    def see(self, s: mb.VehicleState) -> bool:
        """Take in a state (always False: a `wait_until` predicate's side channel)."""
        at_ms = s.position_boot_ms
        if at_ms < 0 or at_ms == self._last_ms:
            return False
        now_over = self.over(s)
        if self._last_ms >= 0 and at_ms > self._last_ms:
            gap_s = (at_ms - self._last_ms) / 1000.0
            if now_over and self._last_over:
                self.served_s += gap_s
            if now_over or self._last_over:
                self.largest_gap_s = max(self.largest_gap_s, gap_s)
        self._last_ms, self._last_over = at_ms, now_over
        return False

    @property
    def tolerance_s(self) -> float:
        return max(SERVICE_TOLERANCE_S, self.largest_gap_s)


@dataclass
class MissionWatch:
    """Whether a vehicle still flies the mission we gave it. Once its MISSION_CURRENT shows our
    mission (`expected` items, the count we uploaded; for a mission found after a restart, the
    first count seen), a different count (replaced from another ground station, cleared by a
    reboot) means it is not ours any more, and so does a mission back at not-started after we
    saw it under way (PX4 keeps the mission over a reboot but starts it over, disarmed); and
    any reboot the bridge saw (the autopilot's clock went back), also one that kept the same
    item count."""

    expected: int | None = None
    confirmed: bool = False
    under_way: bool = False
    boot_count: int | None = None  # the vehicle's boot count when the watch began

    def off_mission(self, s: mb.VehicleState) -> str | None:
        if self.boot_count is None:
            self.boot_count = s.boot_count
        elif s.boot_count != self.boot_count:
            return "the vehicle rebooted (its clock went back) while flying our mission"
        if not self.confirmed:
            # Telemetry from before our upload may still show the old mission: wait for ours.
            if s.mission_total > 0 and s.mission_total == (self.expected or s.mission_total):
                self.expected, self.confirmed = s.mission_total, True
            return None
        if s.mission_total != self.expected:
            return (
                f"the vehicle's mission changed under it ({s.mission_total} items, ours had "
                f"{self.expected}): replaced elsewhere, or the vehicle rebooted"
            )
        if s.mission_state == MISSION_STATE_ACTIVE:
            self.under_way = True
        elif self.under_way and s.mission_state in (MISSION_STATE_NO_MISSION, MISSION_STATE_NOT_STARTED):
            return "the vehicle's mission was reset (the vehicle rebooted?)"
        return None


def _flight_over() -> Callable[[mb.VehicleState], bool]:
    """A `wait_until` predicate for a flight to a pad: true once the vehicle, having been in
    the air, is down and disarmed, or its link is lost. It need not have completed our mission:
    PX4's battery failsafe (COM_LOW_BAT_ACT) pauses it and returns the vehicle home, and a
    charge job that waited for the mission's end would hold it there for good."""
    came_down = _came_down()

    def over(s: mb.VehicleState) -> bool:
        landed = not s.in_air and not s.armed
        return not s.link_up or came_down(s) or (landed and s.mission_state == MISSION_STATE_COMPLETE)

    return over


def _segment_distance_m(a: tuple[float, float], b: tuple[float, float], p: tuple[float, float]) -> float:
    """The distance from p to the segment a–b (local metres)."""
    ax, ay = a
    dx, dy = b[0] - ax, b[1] - ay
    length2 = dx * dx + dy * dy
    t = 0.0 if length2 == 0.0 else max(0.0, min(1.0, ((p[0] - ax) * dx + (p[1] - ay) * dy) / length2))
    return math.hypot(ax + t * dx - p[0], ay + t * dy - p[1])


def _mission_ended_since(started_at_s: float) -> Callable[[mb.VehicleState], bool]:
    """True once MISSION_CURRENT, received after `started_at_s` (monotonic), says complete."""

    def ended(s: mb.VehicleState) -> bool:
        return s.mission_state == MISSION_STATE_COMPLETE and s.mission_at_s >= started_at_s

    return ended


def _came_down() -> Callable[[mb.VehicleState], bool]:
    """A `wait_until` predicate for a serve job: true once the vehicle, having been in the air,
    is down and disarmed. PX4's battery failsafe or an operator's RTL or LAND pauses our
    mission and brings it down short of the task; a job that waited for the mission's end or
    the deadline would hold the vehicle, landed, and its task until then."""
    flown = False

    def down(s: mb.VehicleState) -> bool:
        nonlocal flown
        flown = flown or s.in_air
        return flown and not s.in_air and not s.armed

    return down


def _mission_serves(items: list[mb.MissionItem], task: StoredTask) -> bool:
    for it in items:
        if (
            isinstance(it, mb.Waypoint)
            and abs(it.lat_deg - task.lat_deg) < 2e-6
            and abs(it.lon_deg - task.lon_deg) < 2e-6
        ):
            return True
    return False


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
    }
)
