"""What the daemon says on MQTT, recorded for assertions: task statuses, rejections, vehicle states.

async with watch_statuses(broker) as log:
    ...                                               # submit tasks
    final = await log.wait_terminal(["t1", "t2"], timeout_s=60)
    assert final == {"t1": "completed", "t2": "completed"}
    check_sequence(log.states("t1"))                  # accepted → assigned → … in a valid order
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import secrets
from collections.abc import AsyncIterator, Callable, Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Final

import aiomqtt

from uavsched_testing.waiting import wait_until

if TYPE_CHECKING:
    from uavsched_testing.brokers import MqttBroker

TERMINAL: Final = frozenset({"completed", "failed", "expired", "cancelled"})
"""States after which a stored task's status never changes."""

SETTLED: Final = TERMINAL | {"rejected"}
"""What `StatusLog.wait_terminal` waits for: a terminal state, or a submit answered `rejected`
(not stored, so not terminal: the same id may be submitted again and accepted)."""

VALID_NEXT: Final[Mapping[str | None, frozenset[str]]] = {
    None: frozenset({"accepted"}),
    "accepted": frozenset({"assigned", "expired", "cancelled"}),
    "assigned": frozenset({"in_progress", "accepted", "failed", "expired", "cancelled"}),
    "in_progress": frozenset({"completed", "failed", "accepted", "expired", "cancelled"}),
}
"""The task lifecycle of docs/daemon.md: which state may follow which (None: the first)."""


def check_sequence(states: Sequence[str]) -> None:
    """Raise AssertionError unless `states` is a valid life of one stored task: it starts
    with `accepted`, each step is allowed, nothing follows a terminal state (not even the
    same one again). A non-terminal state repeated in a row is allowed (the daemon answers a
    repeated submit with the task's current status)."""
    prev: str | None = None
    for s in states:
        if prev in TERMINAL:
            raise AssertionError(f"status {s!r} after the terminal {prev!r} in {list(states)}")
        if s != prev and s not in VALID_NEXT.get(prev, frozenset()):
            raise AssertionError(f"{prev} -> {s} is not a valid step in {list(states)}")
        prev = s


@dataclass
class StatusLog:
    """Every message seen on the watched fleets' status topics, in arrival order.

    `by_task` maps a task id to its status messages (dicts, as published), `rejected`
    lists the `tasks/rejected` messages (payloads without a readable id), `vehicles`
    keeps the latest retained state of each vehicle by id. `client` is the watcher's
    MQTT connection, free for the test to publish on (raw payloads, cancellations).
    """

    by_task: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    rejected: list[dict[str, Any]] = field(default_factory=list)
    vehicles: dict[str, dict[str, Any]] = field(default_factory=dict)
    client: aiomqtt.Client | None = None
    _changed: asyncio.Event = field(default_factory=asyncio.Event, repr=False)

    def states(self, task_id: str) -> list[str]:
        return [str(m["state"]) for m in self.by_task.get(task_id, [])]

    def last(self, task_id: str) -> str | None:
        s = self.states(task_id)
        return s[-1] if s else None

    def record(self, topic: str, body: dict[str, Any]) -> None:
        """Take one message (the watcher calls this; tests may too, to replay messages)."""
        if topic.endswith("/tasks/rejected"):
            self.rejected.append(body)
        elif "/vehicles/" in topic:
            self.vehicles[str(body.get("id"))] = body
        else:
            self.by_task.setdefault(str(body.get("id")), []).append(body)
        self._changed.set()

    async def wait_for(
        self, predicate: Callable[[], object], timeout_s: float, what: str | None = None
    ) -> None:
        """Wait until `predicate()` holds, re-checked as each message arrives."""

        async def changes() -> None:
            # Messages arrive on this loop: nothing can slip in between clear() and the check.
            while True:
                self._changed.clear()
                if predicate():
                    return
                await self._changed.wait()

        try:
            await asyncio.wait_for(changes(), timeout_s)
        except TimeoutError:
            # wait_until words the timeout like every other wait of the kit (it fails at once now).
            await wait_until(predicate, 1e-9, what=what, detail=self.summary)

    async def wait_state(self, task_id: str, states: str | Collection[str], timeout_s: float) -> str:
        """Wait until the task's latest status is one of `states`; return it."""
        wanted = {states} if isinstance(states, str) else set(states)
        await self.wait_for(
            lambda: self.last(task_id) in wanted,
            timeout_s,
            what=f"task {task_id!r} in {sorted(wanted)} (now {self.last(task_id)!r})",
        )
        last = self.last(task_id)
        assert last is not None
        return last

    async def wait_terminal(self, task_ids: Iterable[str], timeout_s: float) -> dict[str, str]:
        """Wait until every task is settled (terminal, or its submit `rejected`); return
        {task id: final state}. On timeout, `WaitTimeout` says where each task stands.
        """
        ids = list(task_ids)

        def open_tasks() -> list[str]:
            return [i for i in ids if self.last(i) not in SETTLED]

        await self.wait_for(lambda: not open_tasks(), timeout_s, what=f"all of {ids} terminal")
        return {i: str(self.last(i)) for i in ids}

    def summary(self) -> str:
        """Where every task stands, for failure messages."""
        tasks = ", ".join(f"{i}: {'→'.join(self.states(i))}" for i in self.by_task) or "no task statuses"
        return f"{tasks}; {len(self.rejected)} rejected without an id"


@contextlib.asynccontextmanager
async def watch_statuses(
    broker: MqttBroker,
    fleet_id: str = "+",
    *,
    username: str | None = None,
    password: str | None = None,
) -> AsyncIterator[StatusLog]:
    """Subscribe (QoS 1) to `uavsched/<fleet_id>/tasks/+/status`, `tasks/rejected` and
    `vehicles/+/state` on `broker` (`+`: every fleet) and record what comes, until the block ends.

    The subscriptions are in place when the block starts. Credentials default to the
    broker's first user when it has users.
    """
    if username is None and broker.users:
        username, password = next(iter(broker.users.items()))
    log = StatusLog()
    prefix = f"uavsched/{fleet_id}"
    async with aiomqtt.Client(
        broker.host,
        broker.port,
        identifier=f"uavsched-watch-{secrets.token_hex(4)}",
        username=username,
        password=password,
    ) as client:
        for topic in (f"{prefix}/tasks/+/status", f"{prefix}/tasks/rejected", f"{prefix}/vehicles/+/state"):
            await client.subscribe(topic, qos=1)
        log.client = client

        async def read() -> None:
            async for msg in client.messages:
                try:
                    body = json.loads(bytes(msg.payload))
                except (TypeError, ValueError):
                    continue  # not the daemon's: someone else publishing on these topics
                if isinstance(body, dict):
                    log.record(str(msg.topic), body)

        reader = asyncio.create_task(read(), name="uavsched-status-watch")
        try:
            yield log
        finally:
            reader.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await reader
            log.client = None
