"""`EmbeddedBroker`: an MQTT 3.1.1 broker (amqtt) inside this process, on a loopback port.

    async with EmbeddedBroker() as broker:          # port 0: a free port is chosen
        bus = MqttBus(broker.host, broker.port, client_id="uavsched-demo")
        ...                                          # or aiomqtt.Client(broker.host, broker.port)

`uavsched demo` runs on it, and the tests fall back to it where mosquitto is
not installed. What the daemon relies on works as with mosquitto: QoS 1 both
ways, retained messages, and persistent sessions (clean_session off: the
broker keeps a client's subscriptions while it is away and queues the QoS 1
messages for it, delivered when it comes back). With `users`, clients must
give a user name and password (CONNACK 5, "not authorized", otherwise).

`stop()` and `start()` take the broker off the network and back on the same
port without leaving the context manager: every client connection is dropped
(as when mosquitto is restarted), while the sessions, their subscriptions,
their queued messages and the retained messages stay in memory, as mosquitto
with persistence keeps them. Nothing is written to disk.

amqtt logs every connection at INFO; its loggers are set to WARNING here so
that a demo or a test log shows our own lines.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import itertools
import logging
import os
import socket
from collections.abc import Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import Any, ClassVar, Final, Self

from amqtt.broker import Broker, Server  # type: ignore[import-untyped]
from amqtt.plugins import manager as amqtt_manager  # type: ignore[import-untyped]
from amqtt.plugins.base import BaseAuthPlugin  # type: ignore[import-untyped]

log = logging.getLogger(__name__)

LISTENER: Final = "default"
_KEEPALIVE_GRACE_S: Final = 10
# amqtt keeps one plugin manager per namespace in a module-level dict; a namespace per broker
# keeps brokers of one process (parallel tests) apart, and lets us drop ours on exit.
_NAMESPACE_PREFIX: Final = "uavsched.embedded_broker"
_instances = itertools.count(1)


def quiet_amqtt_logging(level: int = logging.WARNING) -> None:
    """Set amqtt's loggers (and `transitions`, which it uses for its state machines) to `level`."""
    for name in ("amqtt", "transitions", _NAMESPACE_PREFIX):
        logging.getLogger(name).setLevel(level)


class EmbeddedBrokerError(RuntimeError):
    """The broker could not start (e.g. the port is taken) or was used in the wrong state."""


class _AuthPlugin(BaseAuthPlugin):  # type: ignore[misc]  # amqtt is untyped
    """Lets every client in (or, with users, those with the right password) as a *named* session.

    amqtt's own AnonymousAuthPlugin marks every session anonymous, and amqtt drops an anonymous
    session when its client disconnects and queues nothing for it: persistent sessions would not
    work. This plugin never marks a session anonymous.
    """

    # amqtt builds the plugin from this dataclass and the config mapping; the users come from
    # `EmbeddedBroker` through a class-level registry keyed by the broker's namespace instead,
    # so that passwords never sit in a config structure amqtt might log.
    users_by_namespace: ClassVar[dict[str, dict[str, str]]] = {}

    @dataclass
    class Config:
        namespace: str = ""

    async def authenticate(self, *, session: Any) -> bool:
        users = self.users_by_namespace.get(self.config.namespace)
        if users is None:
            return True
        username = session.username
        expected = users.get(username) if isinstance(username, str) else None
        given = session.password if isinstance(session.password, str) else ""
        return expected is not None and hmac.compare_digest(expected.encode(), given.encode())


_RESUMING: Final = "uavsched.connecting"


class _Broker(Broker):  # type: ignore[misc]  # amqtt is untyped
    """amqtt's broker, less one deviation from MQTT 3.1.1 that tests would see.

    On every CONNECT amqtt sends the client each retained message that matches *any* client's
    subscription filter (a fresh client gets other clients' retained messages; a resumed session
    gets them all again). MQTT sends retained messages only in answer to a SUBSCRIBE, as
    mosquitto does. The connect path runs `_publish_session_retained_messages` (the session's
    own queued messages, kept) just before those sends and `_client_message_loop` just after,
    so the session is flagged in between and the sends are skipped.
    """

    async def _publish_session_retained_messages(self, session: Any) -> None:
        session.attributes[_RESUMING] = True
        await super()._publish_session_retained_messages(session)

    async def _client_message_loop(self, session: Any, handler: Any) -> None:
        session.attributes.pop(_RESUMING, None)
        await super()._client_message_loop(session, handler)

    async def _publish_retained_messages_for_subscription(self, subscription: Any, session: Any) -> None:
        if session.attributes.get(_RESUMING):
            return
        await super()._publish_retained_messages_for_subscription(subscription, session)


class EmbeddedBroker:
    """An amqtt broker on `host:port` (port 0: a free port), as an async context manager.

    `host`, `port` (the real one once entered) and `url` (`mqtt://host:port`) say where it is.
    `users` (name → password) turns authentication on. Raises `EmbeddedBrokerError` on entry
    when it cannot listen.
    """

    def __init__(
        self, host: str = "127.0.0.1", port: int = 0, *, users: Mapping[str, str] | None = None
    ) -> None:
        if not 0 <= port <= 65535:
            raise ValueError(f"port must be 0–65535, got {port}")
        self.host = host
        self.port = port
        self.users = dict(users or {})
        self._namespace = f"{_NAMESPACE_PREFIX}.{os.getpid()}.{next(_instances)}"
        self._broker: Any = None
        self._listening = False

    @property
    def url(self) -> str:
        return f"mqtt://{self.host}:{self.port}"

    @property
    def running(self) -> bool:
        """Whether it accepts connections now (entered and not `stop()`ped)."""
        return self._listening

    def __repr__(self) -> str:
        return f"EmbeddedBroker({self.url}, {'running' if self._listening else 'not running'})"

    # ---- the context manager -------------------------------------------------------------------

    async def __aenter__(self) -> Self:
        if self._broker is not None:
            raise EmbeddedBrokerError("an EmbeddedBroker can be entered only once")
        quiet_amqtt_logging()
        if self.users:
            _AuthPlugin.users_by_namespace[self._namespace] = self.users
        config = {
            "listeners": {LISTENER: {"type": "tcp", "bind": f"{self._bind_host()}:{self.port}"}},
            # No $SYS publisher, no packet logger: only authentication.
            "plugins": {f"{__name__}._AuthPlugin": {"namespace": self._namespace}},
            # amqtt drops a client silent for exactly its keep-alive, which races with the client's
            # own PINGREQ at that same interval; MQTT allows 1.5 × keep-alive, mosquitto waits so long.
            "timeout_disconnect_delay": _KEEPALIVE_GRACE_S,
        }
        broker = _Broker(config, plugin_namespace=self._namespace)
        self._broker = broker
        try:
            await broker.start()
        except Exception as exc:
            self._forget()
            raise EmbeddedBrokerError(
                f"cannot start the MQTT broker on {self.host}:{self.port}: {_cause(exc)}"
            ) from exc
        self.port = self._bound_port()
        self._listening = True
        log.debug("embedded MQTT broker listening on %s", self.url)
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        broker = self._broker
        if broker is None:
            return
        try:
            # Shield: a cancelled caller (Ctrl-C) must still get the port and the tasks back.
            await asyncio.shield(self._shutdown(broker))
        finally:
            self._listening = False
            self._forget()

    async def _shutdown(self, broker: Any) -> None:
        if not self._listening:
            # stop()ped: shutdown() would close the listener again; give it a fresh one to close.
            await self._listen()
        await broker.shutdown()

    def _forget(self) -> None:
        _AuthPlugin.users_by_namespace.pop(self._namespace, None)
        amqtt_manager.plugins_manager.pop(self._namespace, None)

    # ---- stop and start (an outage) ------------------------------------------------------------

    async def stop(self) -> None:
        """Close the listener and drop every client connection; sessions and retained messages stay."""
        if self._broker is None:
            raise EmbeddedBrokerError("the broker is not entered")
        if not self._listening:
            return
        self._listening = False
        server = self._broker._servers.get(LISTENER)
        if server is not None and server.instance is not None:
            server.instance.close()
        # Drop the connections the way a dead broker does: the sockets go, no DISCONNECT is sent.
        # amqtt then runs its own abnormal-disconnect path (wills, session kept if not clean).
        for session, handler in list(self._broker._sessions.values()):
            writer = getattr(handler, "writer", None)
            if session.transitions.is_connected() and writer is not None:
                with contextlib.suppress(Exception):
                    await writer.close()
        if server is not None and server.instance is not None:
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(server.instance.wait_closed(), 5.0)
        await self._settle()

    async def start(self) -> None:
        """Listen again on the same port after `stop()`."""
        if self._broker is None:
            raise EmbeddedBrokerError("the broker is not entered")
        if self._listening:
            return
        await self._listen()
        self._listening = True

    async def _listen(self) -> None:
        broker = self._broker
        try:
            instance = await broker._create_server_instance(
                LISTENER, broker.listeners_config[LISTENER].type, self.host, self.port, None
            )
        except OSError as exc:
            raise EmbeddedBrokerError(f"cannot listen on {self.host}:{self.port} again: {exc}") from exc
        broker._servers[LISTENER] = Server(LISTENER, instance, 0)

    async def _settle(self, timeout_s: float = 2.0) -> None:
        """Wait until no session counts as connected (amqtt handles the drops in its own tasks)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while loop.time() < deadline:
            if not any(s.transitions.is_connected() for s, _ in self._broker._sessions.values()):
                return
            await asyncio.sleep(0.01)

    # ---- helpers --------------------------------------------------------------------------------

    def _bind_host(self) -> str:
        return f"[{self.host}]" if ":" in self.host else self.host

    def _bound_port(self) -> int:
        server = self._broker._servers[LISTENER]
        for sock in server.instance.sockets:
            if sock.family in (socket.AF_INET, socket.AF_INET6):
                port: int = sock.getsockname()[1]
                return port
        raise EmbeddedBrokerError("the broker has no TCP socket")  # unreachable for a tcp listener


def _cause(exc: BaseException) -> str:
    """The innermost reason (amqtt wraps an OSError in BrokerError)."""
    while exc.__cause__ is not None:
        exc = exc.__cause__
    return str(exc)
