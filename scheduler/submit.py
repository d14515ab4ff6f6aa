"""Submit one task to a running daemon over MQTT and wait for its answer (`uavsched submit`)."""

from __future__ import annotations

import asyncio
import logging
import os
import secrets
from typing import TYPE_CHECKING

from pydantic import ValidationError

from scheduler.bus import BusTimeout, MqttBus, time_limit
from scheduler.mqtt_api import TaskStatusMsg, TaskSubmit, Topics

if TYPE_CHECKING:
    from scheduler.config import MqttConfig

log = logging.getLogger(__name__)


# How long `submit` waits for a first connection before saying that no broker is there: a broker
# on loopback or a LAN answers in milliseconds; a few seconds cover a slow link's TLS handshake.
CONNECT_TIMEOUT_S = 3.0

START_A_BROKER = (
    "start one: `uavsched broker` (for trying, on this machine), or mosquitto "
    "(`mosquitto -c examples/mosquitto/dev.conf` for development; docs/operations.md for a fleet)"
)


class SubmitTimeout(BusTimeout):
    """No status came back for the task in time (or the broker could not be reached)."""


class NoBrokerError(SubmitTimeout):
    """No MQTT broker answered at the address within the connect timeout; the message says how to
    start one."""


async def submit_task(
    host: str,
    port: int,
    fleet_id: str,
    task: TaskSubmit,
    *,
    username: str | None = None,
    password: str | None = None,
    timeout_s: float = 10.0,
    retry_every_s: float = 2.0,
    connect_timeout_s: float = CONNECT_TIMEOUT_S,
    tls: bool = False,
    tls_ca_file: str | os.PathLike[str] | None = None,
    tls_cert_file: str | os.PathLike[str] | None = None,
    tls_key_file: str | os.PathLike[str] | None = None,
) -> TaskStatusMsg:
    """Publish `task` on the fleet's `tasks/submit` (QoS 1) and return the first status the
    daemon publishes for it (`accepted`, `rejected`, or a later state).

    The status topic is subscribed before the first submit; the submit is sent again every
    `retry_every_s` seconds of connected time until an answer comes (the daemon answers a
    repeated id with the task's current status). `NoBrokerError` when no broker accepted the
    connection within `connect_timeout_s` (capped by `timeout_s`); `SubmitTimeout` (a
    `TimeoutError` and a `BusError`) after `timeout_s` without an answer; `BusAuthError` at
    once for refused credentials.
    """
    # One function on purpose (~90 lines, a third of them signature and docstring): its three
    # nested callbacks share the bus, the answer's future and the count of submits sent.
    if timeout_s <= 0 or retry_every_s <= 0 or connect_timeout_s <= 0:
        raise ValueError("timeout_s, retry_every_s and connect_timeout_s must be > 0")
    topics = Topics(fleet_id)
    status_topic = topics.status(task.id)
    answer: asyncio.Future[TaskStatusMsg] = asyncio.get_running_loop().create_future()
    sent = 0

    async def on_status(topic: str, payload: bytes) -> None:
        try:
            status = TaskStatusMsg.model_validate_json(payload)
        except ValidationError as exc:
            log.warning(
                "ignoring an invalid status on %s: %s", topic, exc.errors(include_url=False)[0]["msg"]
            )
            return
        if status.id == task.id and not answer.done():
            answer.set_result(status)

    bus = MqttBus(
        host,
        port,
        client_id=f"uavsched-submit-{secrets.token_hex(6)}",
        username=username,
        password=password,
        tls=tls,
        tls_ca_file=tls_ca_file,
        tls_cert_file=tls_cert_file,
        tls_key_file=tls_key_file,
        persistent_session=False,
        reconnect_min_s=0.2,
        reconnect_max_s=max(0.2, min(2.0, timeout_s / 4)),
        io_timeout_s=max(1.0, min(10.0, timeout_s)),
        drain_on_exit_s=0.0,
    )

    def timed_out() -> SubmitTimeout:
        if sent == 0:
            why = f" (last error: {bus.last_error})" if bus.last_error else ""
            return SubmitTimeout(
                f"could not reach the MQTT broker at {host}:{port} within {timeout_s:g} s{why}"
            )
        return SubmitTimeout(
            f"no status for task {task.id!r} within {timeout_s:g} s "
            f"(submitted {sent} time{'s' if sent != 1 else ''}); is the daemon of fleet {fleet_id!r} running?"
        )

    def no_broker() -> NoBrokerError:
        why = f" ({bus.last_error})" if bus.last_error else ""
        return NoBrokerError(
            f"could not reach the MQTT broker at {host}:{port} within {first_wait_s:g} s{why}: no broker "
            f"answered there; {START_A_BROKER}"
        )

    first_wait_s = min(connect_timeout_s, timeout_s)
    bus.subscribe(status_topic, on_status)
    async with bus, time_limit(timeout_s, timed_out):
        async with time_limit(first_wait_s, no_broker):
            await bus.wait_connected(None)
        while True:
            await bus.wait_connected(None)
            await bus.publish(topics.submit, task, qos=1)
            sent += 1
            await asyncio.wait([answer], timeout=retry_every_s)
            if answer.done():
                return answer.result()


async def submit_with(
    mq: MqttConfig,
    fleet_id: str,
    task: TaskSubmit,
    *,
    timeout_s: float = 10.0,
    connect_timeout_s: float = CONNECT_TIMEOUT_S,
) -> TaskStatusMsg:
    """`submit_task` with the broker, login and TLS settings of `mq` (a config's `mqtt`)."""
    return await submit_task(
        mq.host,
        mq.port,
        fleet_id,
        task,
        username=mq.username,
        password=mq.password_value(),
        timeout_s=timeout_s,
        connect_timeout_s=connect_timeout_s,
        tls=mq.tls,
        tls_ca_file=mq.ca_file,
        tls_cert_file=mq.cert_file,
        tls_key_file=mq.key_file,
    )
