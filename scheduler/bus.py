"""`MqttBus`: the daemon's one MQTT connection, kept up for as long as the bus is open.

    bus = MqttBus("localhost", 1883, client_id="uavsched-demo")
    bus.subscribe("uavsched/demo/tasks/submit", on_submit)
    async with bus:
        await bus.publish("uavsched/demo/events", decision)

Entering the bus starts two background tasks in a `TaskGroup` the bus owns.
The connection loop connects, subscribes (QoS 1) to every registered filter,
sends the queued publishes, and after any loss of the connection reconnects
with jittered exponential backoff and subscribes again. The dispatcher hands
incoming messages to their handlers one at a time, in arrival order; it lives
across connections, so a message the client has acknowledged is handled even if
the connection drops right after, and a handler is never cancelled by a
reconnect. The session is persistent (MQTT 3.1.1, clean_session off, fixed
client id), so QoS 1 messages sent to the daemon's subscriptions while it was
away are delivered when it is back; a reconnect that finds the session gone
(taken over under the same id with a clean session, or a broker without
persistence) is logged as an error and counted (`counters.sessions_lost`).

`publish` never fails because the broker is away: the message waits in a
bounded queue (the oldest are dropped, and counted, when it is full) and is
sent, in order, once the bus is connected again. Refused credentials are not
retried: `BusAuthError` comes out of the `async with` block.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import os
import random
from collections import deque
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from contextlib import asynccontextmanager, suppress
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Final, Literal, Self

import aiomqtt
import paho.mqtt.client as mqtt
from aiomqtt.exceptions import MqttConnectError
from paho.mqtt.properties import Properties
from paho.mqtt.reasoncodes import ReasonCode
from pydantic import BaseModel

log = logging.getLogger(__name__)

Handler = Callable[[str, bytes], Awaitable[None]]
"""An incoming-message handler: `async def handler(topic: str, payload: bytes) -> None`."""

DEFAULT_MAX_QUEUED: Final = 10_000
SEND_WINDOW: Final = 64  # publishes awaiting their acknowledgement at once
DISCONNECT_TIMEOUT_S: Final = 2.0  # the broker's goodbye waited for on close

# CONNACK codes that no retry can fix: 3.1.1's 4 and 5, and their MQTT 5 reason codes
# (bad user name or password, not authorized, banned, bad authentication method).
_AUTH_REFUSALS: Final = frozenset({4, 5, 134, 135, 138, 140})


class BusError(Exception):
    """Base of the errors of the MQTT bus."""


class BusAuthError(BusError):
    """The broker refused the credentials; `reason` is the broker's reason."""

    def __init__(self, reason: str) -> None:
        super().__init__(f"the broker refused the connection: {reason}")
        self.reason = reason


class BusTimeout(BusError, TimeoutError):  # noqa: N818 - like mavlink_bridge.CommandTimeout
    """Something the bus waited for did not happen in time."""


class BusClosedError(BusError):
    """The bus was used after it was closed."""


@asynccontextmanager
async def time_limit(seconds: float | None, error: Callable[[], BaseException]) -> AsyncIterator[None]:
    """Run the block within `seconds` (None: no limit); on expiry raise `error()` instead of
    `TimeoutError`. The one timeout helper of the bus and its users."""
    if seconds is None:
        yield
        return
    scope = asyncio.timeout(seconds)
    try:
        async with scope:
            yield
    except TimeoutError:
        if scope.expired():
            raise error() from None
        raise


@dataclass
class BusCounters:
    """Running totals since the bus was created."""

    messages_in: int = 0
    handler_errors: int = 0
    publishes_sent: int = 0
    publishes_queued: int = 0
    """Publishes that had to wait for a later connection."""
    publishes_dropped: int = 0
    """Queued publishes dropped, oldest first, because the queue was full."""
    connects: int = 0
    reconnects: int = 0
    """Connections made after the first one."""
    connect_failures: int = 0
    sessions_lost: int = 0
    """Reconnects of a persistent session that found the broker without it: what was queued for
    the bus meanwhile is gone (another client took the client id with a clean session, or the
    broker restarted without persistence)."""


@dataclass(eq=False)
class _Outgoing:
    topic: str
    payload: bytes
    qos: int
    retain: bool
    waiter: asyncio.Future[bool] | None = None
    counted_queued: bool = False

    def resolve(self, sent: bool) -> None:
        if self.waiter is not None and not self.waiter.done():
            self.waiter.set_result(sent)


@dataclass(eq=False)
class _Link:
    """One live connection."""

    client: aiomqtt.Client
    lost: asyncio.Event = field(default_factory=asyncio.Event)
    why: str = ""

    def lose(self, why: str) -> None:
        if not self.lost.is_set():
            self.why = why
            self.lost.set()


def _payload_bytes(payload: object) -> bytes:
    if isinstance(payload, bytes):
        return payload
    if isinstance(payload, bytearray):
        return bytes(payload)
    if payload is None:
        return b""
    return str(payload).encode()


def _path_or_none(path: str | os.PathLike[str] | None) -> str | None:
    return None if path is None else os.fspath(path)


def _refusal_code(exc: MqttConnectError) -> int | None:
    rc = exc.rc
    if isinstance(rc, ReasonCode):
        return int(rc.value)
    return rc


class MqttBus:
    """The daemon's MQTT connection: reconnecting, resubscribing, queueing publishes while away.

    `client_id` must be fixed and unique per daemon: the broker keeps the
    session (subscriptions, QoS 1 messages for it) under that id. Anyone who
    connects with the same id takes that session over, so a persistent session
    opened without credentials (no `username`, no client certificate) is logged
    as a warning at the first connection, saying what to set. Set
    `persistent_session=False` for short-lived clients (e.g. the `submit` command).
    TLS (`tls`, implied by any `tls_*` file): the broker is verified against
    `tls_ca_file` (None: the system's CAs); `tls_cert_file` and `tls_key_file`
    are a client certificate for brokers that require one.
    `io_timeout_s` bounds each connect, subscribe and publish acknowledgement;
    on expiry the connection is treated as lost.
    """

    def __init__(
        self,
        host: str,
        port: int = 1883,
        *,
        client_id: str,
        username: str | None = None,
        password: str | None = None,
        tls_ca_file: str | os.PathLike[str] | None = None,
        tls: bool = False,
        tls_cert_file: str | os.PathLike[str] | None = None,
        tls_key_file: str | os.PathLike[str] | None = None,
        keepalive_s: int = 10,
        reconnect_min_s: float = 0.5,
        reconnect_max_s: float = 10.0,
        persistent_session: bool = True,
        max_queued: int = DEFAULT_MAX_QUEUED,
        io_timeout_s: float = 10.0,
        drain_on_exit_s: float = 2.0,
    ) -> None:
        if not client_id:
            raise ValueError("client_id must not be empty")
        if not 0 < reconnect_min_s <= reconnect_max_s:
            raise ValueError("need 0 < reconnect_min_s <= reconnect_max_s")
        if keepalive_s < 1:
            raise ValueError("keepalive_s must be at least 1")
        if max_queued < 1:
            raise ValueError("max_queued must be at least 1")
        if io_timeout_s <= 0 or drain_on_exit_s < 0:
            raise ValueError("io_timeout_s must be > 0 and drain_on_exit_s >= 0")
        if (tls_cert_file is None) != (tls_key_file is None):
            raise ValueError("a client certificate needs both tls_cert_file and tls_key_file")
        self.host = host
        self.port = port
        self.client_id = client_id
        self._username = username
        self._password = password
        self._client_cert = tls_cert_file is not None
        self._tls = (
            aiomqtt.TLSParameters(
                ca_certs=_path_or_none(tls_ca_file),
                certfile=_path_or_none(tls_cert_file),
                keyfile=_path_or_none(tls_key_file),
            )
            if (tls or tls_ca_file is not None or tls_cert_file is not None)
            else None
        )
        self._keepalive_s = keepalive_s
        self._reconnect_min_s = reconnect_min_s
        self._reconnect_max_s = reconnect_max_s
        self._persistent = persistent_session
        self._max_queued = max_queued
        self._io_timeout_s = io_timeout_s
        self._drain_on_exit_s = drain_on_exit_s

        self.counters = BusCounters()
        self._handlers: list[tuple[aiomqtt.Wildcard, Handler]] = []
        self._filters: dict[str, None] = {}  # ordered set of registered filters
        self._outbox: deque[_Outgoing] = deque()
        self._outbox_ready = asyncio.Event()
        self._link: _Link | None = None
        self._changed = asyncio.Condition()
        self._fatal: BusError | None = None
        self._last_error: str | None = None
        self._phase: Literal["new", "open", "closed"] = "new"
        self._group: asyncio.TaskGroup | None = None
        self._tasks: list[asyncio.Task[None]] = []
        # Incoming messages, across connections: a message the client has acknowledged is
        # dispatched even if the connection drops right after.
        self._inbox: asyncio.Queue[aiomqtt.Message] = asyncio.Queue()

    # --- state ------------------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        """True while connected and subscribed."""
        return self._link is not None

    @property
    def pending(self) -> int:
        """Publishes waiting to be sent (or waiting for their acknowledgement)."""
        return len(self._outbox)

    @property
    def backlog(self) -> int:
        """Messages received (and so acknowledged to the broker) that wait for their handler."""
        return self._inbox.qsize()

    @property
    def last_error(self) -> str | None:
        """Why the last connection failed or was lost, if it did."""
        return self._last_error

    async def wait_connected(self, timeout_s: float | None = 10.0) -> None:
        """Return once connected and subscribed; `BusTimeout` after `timeout_s` (None: wait on),
        `BusAuthError` if the broker refused the credentials."""
        self._raise_if_finished()

        def timed_out() -> BusTimeout:
            why = f" (last error: {self._last_error})" if self._last_error else ""
            return BusTimeout(f"not connected to {self.host}:{self.port} within {timeout_s:g} s{why}")

        async with time_limit(timeout_s, timed_out), self._changed:
            await self._changed.wait_for(
                lambda: self._link is not None or self._fatal is not None or self._phase == "closed"
            )
        self._raise_if_finished()

    def _raise_if_finished(self) -> None:
        if self._fatal is not None:
            raise self._fatal
        if self._phase == "closed":
            raise BusClosedError("the bus is closed")

    async def _notify(self) -> None:
        async with self._changed:
            self._changed.notify_all()

    # --- subscribing and publishing ----------------------------------------------------------

    def subscribe(self, topic_filter: str, handler: Handler) -> None:
        """Call `handler(topic, payload)` for every message matching `topic_filter` (QoS 1).

        Usually called before entering the bus; called while connected, the broker is asked
        at once (in the background). Subscriptions are renewed on every connection. Handlers
        run one at a time in arrival order; one that raises is logged and counted. A filter
        the broker refuses (e.g. by its ACL) is logged as an error. `ValueError` for a
        malformed filter.
        """
        wildcard = aiomqtt.Wildcard(topic_filter)  # ValueError for a malformed filter
        self._handlers.append((wildcard, handler))
        if topic_filter in self._filters:
            return
        self._filters[topic_filter] = None
        link = self._link
        if link is not None and self._group is not None:
            self._tasks.append(
                self._group.create_task(
                    self._subscribe_live(link, topic_filter), name=f"subscribe:{topic_filter}"
                )
            )
        # else: subscribed when the connection comes up

    async def _subscribe_live(self, link: _Link, topic_filter: str) -> None:
        try:
            codes = await link.client.subscribe(topic_filter, qos=1)
        except aiomqtt.MqttError as exc:
            link.lose(f"subscribe failed: {exc}")  # subscribed again on the next connection
            return
        _check_granted([topic_filter], codes)

    async def publish(
        self, topic: str, payload: bytes | BaseModel, *, qos: int = 1, retain: bool = False
    ) -> bool:
        """Publish `payload` (a model is sent as its JSON).

        Connected: returns True once the broker has it (QoS 1: acknowledged). Not connected
        (or the connection drops first): the message is queued, to be sent in order after
        the next connect, and this returns False. Never raises for the broker's absence;
        `ValueError` for a topic with wildcards, `BusClosedError` after the bus closed.
        """
        if self._phase == "closed":
            raise BusClosedError("the bus is closed")
        if qos not in (0, 1, 2):
            raise ValueError(f"qos must be 0, 1 or 2, not {qos}")
        aiomqtt.Topic(topic)  # ValueError for wildcards or an empty topic
        data = payload.model_dump_json().encode() if isinstance(payload, BaseModel) else bytes(payload)
        item = _Outgoing(topic, data, qos, retain)
        if len(self._outbox) >= self._max_queued:
            dropped = self._outbox.popleft()
            dropped.resolve(False)
            self.counters.publishes_dropped += 1
            if self.counters.publishes_dropped == 1 or self.counters.publishes_dropped % 1000 == 0:
                log.warning(
                    "MQTT publish queue full (%d): dropped the oldest (%d dropped so far)",
                    self._max_queued,
                    self.counters.publishes_dropped,
                )
        self._outbox.append(item)
        self._outbox_ready.set()
        if self._link is None:
            self._count_queued(item)
            return False
        item.waiter = asyncio.get_running_loop().create_future()
        return await item.waiter

    def _count_queued(self, item: _Outgoing) -> None:
        if not item.counted_queued:
            item.counted_queued = True
            self.counters.publishes_queued += 1

    # --- the context manager -----------------------------------------------------------------

    async def __aenter__(self) -> Self:
        if self._phase != "new":
            raise BusError("an MqttBus can be entered only once")
        self._phase = "open"
        self._group = asyncio.TaskGroup()
        await self._group.__aenter__()
        self._tasks = [
            self._group.create_task(self._run(), name=f"mqtt-bus:{self.client_id}"),
            self._group.create_task(self._dispatch_loop(), name=f"mqtt-dispatch:{self.client_id}"),
        ]
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._group is None:
            raise BusError("__aexit__ without __aenter__")
        if exc_type is None and self._link is not None and self._outbox:
            await self._drain()
        for task in self._tasks:
            task.cancel()
        try:
            # Only a cancellation of the body goes to the group (it may be the group's own doing,
            # after the runner failed); an error of the body propagates as itself, not wrapped.
            if exc_type is not None and issubclass(exc_type, asyncio.CancelledError):
                await self._group.__aexit__(exc_type, exc, tb)
            else:
                await self._group.__aexit__(None, None, None)
        except BaseExceptionGroup as group:
            # Hand our own fatal error (refused credentials) to the caller as itself, also when
            # the body had already re-raised it from wait_connected.
            fatal = self._fatal
            if fatal is not None and all(e is fatal for e in group.exceptions):
                raise fatal from None
            raise
        finally:
            self._phase = "closed"
            self._link = None
            for item in self._outbox:
                item.resolve(False)
            if self._outbox:
                log.warning("MQTT bus closed with %d publishes unsent", len(self._outbox))
            await self._notify()

    async def _drain(self) -> None:
        """Wait (up to drain_on_exit_s) for the queued publishes to go out."""
        last = self._outbox[-1]
        if last.waiter is None:
            last.waiter = asyncio.get_running_loop().create_future()
        with suppress(BusTimeout):
            async with time_limit(self._drain_on_exit_s, lambda: BusTimeout("drain")):
                await asyncio.shield(last.waiter)

    # --- the connection loop -----------------------------------------------------------------

    async def _run(self) -> None:
        failures = 0
        while True:
            try:
                await self._connect_and_serve()
                failures = 0
            except BusAuthError as exc:
                log.error("MQTT %s:%d: %s; not retrying", self.host, self.port, exc)
                self._fatal = exc
                await self._notify()
                raise
            except aiomqtt.MqttError as exc:
                self.counters.connect_failures += 1
                self._last_error = str(exc)
                log.log(
                    logging.WARNING if failures == 0 else logging.DEBUG,
                    "MQTT %s:%d unreachable: %s",
                    self.host,
                    self.port,
                    exc,
                )
            delay = self._backoff(failures)
            failures += 1
            await asyncio.sleep(delay)

    def _backoff(self, failures: int) -> float:
        """min·2ⁿ capped at max, jittered down by up to half, never below min."""
        ceiling = min(self._reconnect_max_s, self._reconnect_min_s * 2.0 ** min(failures, 30))
        return max(self._reconnect_min_s, ceiling * random.uniform(0.5, 1.0))

    def _client(self) -> _Client:
        # A fresh client per connection: paho keeps no half-sent state between connections,
        # our outbox is the only queue.
        client = _Client(
            self.host,
            self.port,
            queue_type=_forward_to(self._inbox),
            identifier=self.client_id,
            username=self._username,
            password=self._password,
            protocol=aiomqtt.ProtocolVersion.V311,
            clean_session=not self._persistent,
            keepalive=self._keepalive_s,
            timeout=self._io_timeout_s,
            tls_params=self._tls,
            # paho's own limit is 20: without this, 44 of a send window would wait inside paho.
            max_inflight_messages=SEND_WINDOW,
        )
        client.pending_calls_threshold = 2 * SEND_WINDOW  # a full send window is normal, not a warning
        return client

    async def _connect_and_serve(self) -> None:
        client = self._client()
        try:
            await client.__aenter__()
        except MqttConnectError as exc:
            code = _refusal_code(exc)
            if code in _AUTH_REFUSALS:
                raise BusAuthError(f"{exc.rc} (code {code})") from None
            raise
        try:
            self._check_session(client)
            await self._subscribe_all(client)
            link = _Link(client)
            self._link = link
            self.counters.connects += 1
            if self.counters.connects > 1:
                self.counters.reconnects += 1
            self._last_error = None
            log.info("MQTT connected to %s:%d as %s", self.host, self.port, self.client_id)
            if self.counters.connects == 1:
                self._warn_if_anonymous()
            await self._notify()
            async with asyncio.TaskGroup() as group:
                watcher = group.create_task(self._watch(link))
                sender = group.create_task(self._send(link))
                await link.lost.wait()
                self._on_link_down()  # publishers waiting on this link get False now
                watcher.cancel()
                sender.cancel()
            self._last_error = link.why
            log.warning("MQTT connection to %s:%d lost: %s", self.host, self.port, link.why)
        finally:
            self._on_link_down()
            # aiomqtt waits up to its I/O timeout (10 s) for the broker's goodbye; a stopping
            # daemon waits DISCONNECT_TIMEOUT_S, then drops the connection.
            with suppress(aiomqtt.MqttError, TimeoutError):
                async with asyncio.timeout(DISCONNECT_TIMEOUT_S):
                    await client.__aexit__(None, None, None)

    def _warn_if_anonymous(self) -> None:
        # The client id is kept fixed so the broker keeps the session (see the class docstring);
        # without credentials that fixed id is all that holds it, and an anonymous broker lets
        # anyone connect with it: say so once, at start-up, with what to set.
        if self._persistent and self._username is None and not self._client_cert:
            log.warning(
                "MQTT %s:%d: connected as %r without credentials (no mqtt.username, no client "
                "certificate): any client that connects with this id takes over this session and "
                "the submissions queued for it, and anyone may submit, cancel or forge statuses; "
                "set mqtt.username and mqtt.password_file (or UAVSCHED_MQTT__PASSWORD), or "
                "mqtt.cert_file and mqtt.key_file, on a broker that refuses anonymous clients "
                '(docs/operations.md, "MQTT authorisation")',
                self.host,
                self.port,
                self.client_id,
            )

    def _check_session(self, client: _Client) -> None:
        # Within one run a persistent session must still be there on a reconnect; if it is not,
        # say so: the messages the broker held for it are lost (and someone may be using our id).
        if self._persistent and self.counters.connects > 0 and client.session_present is False:
            self.counters.sessions_lost += 1
            log.error(
                "MQTT %s:%d: the broker had no session for client id %r on reconnect: messages "
                "queued for it while away are lost (another client used this id with a clean "
                "session, or the broker restarted without persistence)",
                self.host,
                self.port,
                self.client_id,
            )

    def _on_link_down(self) -> None:
        self._link = None
        for item in self._outbox:
            item.resolve(False)
            self._count_queued(item)

    async def _subscribe_all(self, client: aiomqtt.Client) -> None:
        done: set[str] = set()
        while todo := [f for f in self._filters if f not in done]:
            _check_granted(todo, await client.subscribe([(f, 1) for f in todo]))
            done.update(todo)

    async def _watch(self, link: _Link) -> None:
        # The client's queue forwards every message to the inbox, so this iterator never
        # yields: it only ends, with MqttError, when the connection is lost.
        try:
            async for _ in link.client.messages:
                pass
        except aiomqtt.MqttError as exc:
            link.lose(f"disconnected ({exc.__cause__ or exc})")

    async def _dispatch_loop(self) -> None:
        while True:
            message = await self._inbox.get()
            self.counters.messages_in += 1
            await self._dispatch(str(message.topic), _payload_bytes(message.payload), message.topic)

    async def _dispatch(self, topic: str, payload: bytes, parsed: aiomqtt.Topic) -> None:
        matched = False
        for wildcard, handler in list(self._handlers):
            if not parsed.matches(wildcard):
                continue
            matched = True
            try:
                await handler(topic, payload)
            except Exception:
                self.counters.handler_errors += 1
                log.exception("MQTT handler %r failed on %s", handler, topic)
        if not matched:
            log.debug("MQTT message on %s matches no handler", topic)

    async def _send(self, link: _Link) -> None:
        while True:
            while not self._outbox:
                self._outbox_ready.clear()
                await self._outbox_ready.wait()
            # Up to SEND_WINDOW in flight at once, written in order (one round trip per message
            # would cap a burst of answers at the loop's round-trip rate); each stays queued until
            # the broker has it, so a loss mid-window resends (QoS 1: at least once).
            window = list(itertools.islice(self._outbox, SEND_WINDOW))
            try:
                await asyncio.gather(
                    *(link.client.publish(i.topic, i.payload, qos=i.qos, retain=i.retain) for i in window)
                )
            except aiomqtt.MqttError as exc:
                link.lose(f"publish failed: {exc}")
                return
            for item in window:
                if self._outbox and self._outbox[0] is item:
                    self._outbox.popleft()
                self.counters.publishes_sent += 1
                item.resolve(True)


class _Client(aiomqtt.Client):
    """aiomqtt's client, keeping CONNACK's session-present flag (aiomqtt drops it)."""

    session_present: bool | None = None

    def _on_connect(
        self,
        client: mqtt.Client,
        userdata: Any,
        flags: mqtt.ConnectFlags,
        reason_code: ReasonCode,
        properties: Properties | None = None,
    ) -> None:
        self.session_present = bool(flags.session_present)
        super()._on_connect(client, userdata, flags, reason_code, properties)


def _forward_to(inbox: asyncio.Queue[aiomqtt.Message]) -> type[asyncio.Queue[aiomqtt.Message]]:
    """A queue class for aiomqtt.Client whose instances hand every message to `inbox`."""

    class _Forwarding(asyncio.Queue[aiomqtt.Message]):
        def put_nowait(self, item: aiomqtt.Message) -> None:
            inbox.put_nowait(item)

    return _Forwarding


def _check_granted(filters: list[str], codes: Sequence[int | ReasonCode]) -> None:
    for topic_filter, code in zip(filters, codes, strict=False):
        value = code.value if isinstance(code, ReasonCode) else code
        if int(value) >= 0x80:
            log.error("MQTT broker refused the subscription to %r", topic_filter)
