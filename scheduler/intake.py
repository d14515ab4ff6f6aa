"""Task intake over MQTT: a submission parsed and checked on the event loop, batched into one
store transaction by a writer in a worker thread, and only then answered `accepted`; a
cancellation applied to the task wherever it is (docs/daemon.md, "Task intake")."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time

from scheduler.host import DaemonHost
from scheduler.mqtt_api import (
    PayloadError,
    TaskRejectedMsg,
    TaskStatusMsg,
    TaskSubmit,
    parse_cancel,
    parse_submit,
)
from scheduler.records import TERMINAL
from scheduler.store import NewTask, StoreWriteError, TaskState

log = logging.getLogger(__name__)

INTAKE_BATCH_MAX = 500  # submissions per store transaction


class Intake:
    def __init__(self, host: DaemonHost, open_count: int) -> None:
        self.host = host
        # Checked submissions waiting for the store's next transaction, by id (in arrival order).
        self.pending: dict[str, NewTask] = {}
        self.ready = asyncio.Event()
        self.open_count = open_count
        self.batch_max = INTAKE_BATCH_MAX  # 1: a transaction per submission (benchmark baseline)
        self.counts: dict[str, int] = {"accepted": 0, "duplicate": 0, "rejected": 0, "overloaded": 0}

    async def on_submit(self, topic: str, payload: bytes) -> None:
        now = self.host.mission_now()
        try:
            req = parse_submit(payload)
        except PayloadError as err:
            note = f"; this resubmission: {err.reason}"
            if err.task_id is None or not self._answer_known(err.task_id, note):
                self.reject(err.task_id, err.reason, topic)
            return
        if req.id in self.pending:  # answered when the burst it waits in is committed
            self.counts["duplicate"] += 1
            return
        reason = self._refusal(req, now)
        if reason is not None:
            if not self._answer_known(req.id):  # a stored id hears its status, not this refusal
                if reason.startswith("overloaded:"):
                    self.counts["overloaded"] += 1  # refusals sent, not a full fleet's known ids
                self.reject(req.id, reason)
            return
        # New, or stored before: the writer tells (a stored id is answered with its status).
        deadline_s = self._deadline_s(req, now)
        east, north = self.host.config.to_local(req.lat, req.lon)
        self.pending[req.id] = NewTask(
            req.id, req.lat, req.lon, req.alt, east, north, now, deadline_s, req.service_s, req.priority
        )
        self.ready.set()

    def _answer_known(self, task_id: str, note: str = "") -> bool:
        """Answer a submission of an id we already have with its status; False for a new id."""
        if task_id in self.pending:  # answered when the burst it waits in is committed
            self.counts["duplicate"] += 1
            return True
        existing = self.host.get_task(task_id)
        if existing is None:
            return False
        self.counts["duplicate"] += 1
        self.host.publish_status(existing, note=f"duplicate submission; the task was stored before{note}")
        return True

    def _deadline_s(self, req: TaskSubmit, now: float) -> float:
        if req.deadline is not None:  # absolute: as far ahead of now as the client's clock says
            return now + (req.deadline - time.time()) * self.host.config.time_scale
        return now + float(req.deadline_in_s or 0.0)

    def _refusal(self, req: TaskSubmit, now: float) -> str | None:
        """Why a new, well-formed submission cannot be taken, or None."""
        if not self.host.config.contains(req.lat, req.lon):
            return f"({req.lat}, {req.lon}) is outside the operating area"
        deadline_s = self._deadline_s(req, now)
        if not math.isfinite(deadline_s):
            return "the deadline is not a finite time"
        if deadline_s <= now:
            return "the deadline is in the past"
        if deadline_s < now + req.service_s:
            return "the deadline leaves less time than the service takes"
        cfg = self.host.config
        if len(self.pending) >= cfg.max_pending_submissions:
            return f"overloaded: {len(self.pending)} submissions wait for the store; submit again later"
        if self.open_count + len(self.pending) >= cfg.max_open_tasks:
            return f"overloaded: the fleet has {cfg.max_open_tasks} open tasks, its limit; submit again later"
        return None

    async def writer(self) -> None:
        """Commit what waits in the intake, a burst per transaction (off the loop), then answer."""
        while True:
            await self.ready.wait()
            self.ready.clear()
            while self.pending:
                batch = list(self.pending.values())[: self.batch_max]
                try:
                    results = await asyncio.to_thread(
                        self.host.store.submit_many, batch, mission_s=self.host.mission_now()
                    )
                except Exception as err:  # whatever it is, every submitter hears why
                    why = err.reason if isinstance(err, StoreWriteError) else str(err)
                    log.error("task store refused %d submissions: %s", len(batch), err)
                    for task in batch:
                        del self.pending[task.id]
                        self.reject(task.id, f"the task store cannot take new work now ({why})")
                    continue
                for stored, created in results:
                    self.pending.pop(stored.id, None)
                    if created:
                        self.open_count += 1
                        self.counts["accepted"] += 1
                        self.host.publish_status(stored)
                    else:
                        self.counts["duplicate"] += 1
                        self.host.publish_status(
                            self.host.get_task(stored.id) or stored,
                            note="duplicate submission; the task was stored before",
                        )
                self.host.wake_soon()

    def reject(self, task_id: str | None, reason: str, source_topic: str = "") -> None:
        log.info("rejected %s: %s", task_id or "<unreadable>", reason)
        self.counts["rejected"] += 1
        if task_id:
            msg: object = TaskStatusMsg(
                id=task_id,
                state="rejected",
                vehicle=None,
                reason=reason,
                at=time.time(),
                mission_s=self.host.mission_now(),
            )
            self.host.post(self.host.topics.status(task_id), msg)
        else:
            msg = TaskRejectedMsg(
                source_topic=source_topic, reason=reason, at=time.time(), mission_s=self.host.mission_now()
            )
            self.host.post(self.host.topics.rejected, msg)

    async def on_cancel(self, topic: str, payload: bytes) -> None:
        try:
            req = parse_cancel(payload)
        except PayloadError as err:
            self.reject(err.task_id, err.reason, topic)
            return
        with contextlib.suppress(TimeoutError):  # a cancel right behind its submit: let it land
            async with asyncio.timeout(5.0):
                while req.id in self.pending:
                    await asyncio.sleep(0.01)
        task = self.host.get_task(req.id)
        if task is None:
            self.reject(req.id, "no such task")
            return
        if task.state in TERMINAL:
            self.host.publish_status(task, note="already finished")
            return
        tv = self.host.vehicles.get(task.vehicle_id or "")
        if tv is not None and tv.job is not None and tv.job.task_id == task.id:
            self.host.cancel_job(tv)
            if tv.vehicle is not None and tv.vehicle.state.in_air:
                self.host.spawn(self.host.jobs.hold(tv), f"hold-{tv.id}")
        self.host.set_state(task, TaskState.CANCELLED, None, "cancelled by the operator")
        self.host.wake()
