"""MqttBus and submit_task against a real broker (the testing kit's `mqtt_broker` fixture, one per test)."""

from __future__ import annotations

import asyncio
import re
import time
import uuid
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any

import aiomqtt
import pytest

from scheduler.bus import BusAuthError, BusClosedError, BusError, BusTimeout, MqttBus
from scheduler.mqtt_api import TaskStatusMsg, TaskSubmit, Topics, parse_submit
from scheduler.submit import SubmitTimeout, submit_task
from uavsched_testing import MqttBroker, free_port

HOST = "127.0.0.1"
WAIT_S = 5.0
USERS = {"daemon": "s3cret", "operator": "hunter2"}


@pytest.fixture
def broker(mqtt_broker: MqttBroker) -> MqttBroker:
    """The plugin's broker (its `mqtt_broker` marker picks users and persistence), by a shorter name."""
    return mqtt_broker


def cid(role: str) -> str:
    return f"test-{role}-{uuid.uuid4().hex[:8]}"


def make_bus(port: int, role: str, *, client_id: str | None = None, **kwargs: Any) -> MqttBus:
    """A bus that retries fast (tests restart brokers)."""
    return MqttBus(
        HOST, port, client_id=client_id or cid(role), reconnect_min_s=0.05, reconnect_max_s=0.5, **kwargs
    )


class Inbox:
    """A handler that records what it gets."""

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []
        self._changed = asyncio.Event()

    async def handler(self, topic: str, payload: bytes) -> None:
        self.items.append((topic, payload))
        self._changed.set()

    async def wait_for(self, count: int, timeout_s: float = WAIT_S) -> list[tuple[str, bytes]]:
        async with asyncio.timeout(timeout_s):
            while len(self.items) < count:
                self._changed.clear()
                await self._changed.wait()
        return self.items

    @property
    def payloads(self) -> list[bytes]:
        return [p for _, p in self.items]


async def until(condition: Callable[[], bool], timeout_s: float = WAIT_S) -> None:
    async with asyncio.timeout(timeout_s):
        while not condition():
            await asyncio.sleep(0.01)


async def publish_from_another_client(port: int, topic: str, payload: bytes) -> None:
    async with aiomqtt.Client(HOST, port, identifier=cid("other")) as other:
        await other.publish(topic, payload, qos=1)


# --- the bus -------------------------------------------------------------------------------------


async def test_round_trip_qos1(broker: MqttBroker) -> None:
    inbox = Inbox()
    sub, pub = make_bus(broker.port, "sub"), make_bus(broker.port, "pub")
    sub.subscribe("uavsched/demo/tasks/+/status", inbox.handler)
    async with sub, pub:
        await sub.wait_connected(WAIT_S)
        await pub.wait_connected(WAIT_S)
        status = TaskStatusMsg(id="t-1", state="accepted", at=time.time())
        assert await pub.publish(Topics("demo").status("t-1"), status) is True
        assert await pub.publish("uavsched/demo/tasks/t-2/status", b"raw bytes") is True
        items = await inbox.wait_for(2)
    assert items[0][0] == "uavsched/demo/tasks/t-1/status"
    assert TaskStatusMsg.model_validate_json(items[0][1]) == status
    assert items[1] == ("uavsched/demo/tasks/t-2/status", b"raw bytes")
    assert sub.counters.messages_in == 2
    assert pub.counters.publishes_sent == 2
    assert pub.counters.publishes_queued == 0


async def test_publishes_while_broker_is_down_are_queued_and_sent_in_order(broker: MqttBroker) -> None:
    inbox = Inbox()
    sub, pub = make_bus(broker.port, "sub"), make_bus(broker.port, "pub", max_queued=3)
    sub.subscribe("q/#", inbox.handler)
    async with sub, pub:
        await sub.wait_connected(WAIT_S)
        await pub.wait_connected(WAIT_S)
        await broker.stop()
        await until(lambda: not pub.connected and not sub.connected)
        results = [await pub.publish(f"q/{i}", f"m{i}".encode()) for i in range(4)]
        assert results == [False] * 4  # never raises, says it was queued
        assert (pub.pending, pub.counters.publishes_queued, pub.counters.publishes_dropped) == (3, 4, 1)
        await broker.start()
        await inbox.wait_for(3)
        # A later publish on the same connection arrives after any duplicate of m1..m3 would.
        await pub.wait_connected(WAIT_S)
        assert await pub.publish("q/end", b"end") is True
        await inbox.wait_for(4)
        assert pub.pending == 0
    # m0 was dropped (queue of 3); the rest arrive once each, in order. The subscriber's
    # persistent session (saved by the broker on stop) keeps them even if it reconnects last.
    assert inbox.payloads == [b"m1", b"m2", b"m3", b"end"]
    assert pub.counters.reconnects == 1
    assert (sub.counters.sessions_lost, pub.counters.sessions_lost) == (0, 0)  # kept over the restart


@pytest.mark.mqtt_broker(persistence=False)
async def test_reconnects_and_resubscribes_after_restart(broker: MqttBroker) -> None:
    # No persistence: the restarted broker knows no sessions, only resubscribing brings messages.
    inbox = Inbox()
    bus = make_bus(broker.port, "daemon")
    bus.subscribe("uavsched/demo/tasks/submit", inbox.handler)
    async with bus:
        await bus.wait_connected(WAIT_S)
        await broker.stop()
        await until(lambda: not bus.connected)
        with pytest.raises(BusTimeout):
            await bus.wait_connected(0.1)
        await broker.start()
        await bus.wait_connected(WAIT_S)
        await publish_from_another_client(broker.port, "uavsched/demo/tasks/submit", b"after restart")
        await inbox.wait_for(1)
    assert inbox.payloads == [b"after restart"]
    assert bus.counters.reconnects == 1
    assert bus.counters.sessions_lost == 1  # the broker forgot it, and the bus said so
    assert bus.last_error is None


# mosquitto: amqtt does not drop the first client when a second connects with its id.
@pytest.mark.mqtt_broker("mosquitto")
async def test_a_session_taken_over_with_a_clean_session_is_reported(broker: MqttBroker) -> None:
    bus = make_bus(broker.port, "daemon")
    bus.subscribe("uavsched/demo/tasks/submit", Inbox().handler)
    async with bus:
        await bus.wait_connected(WAIT_S)
        # Another client with the bus's id and a clean session: the broker drops the bus and
        # throws its session away, queued messages and all.
        async with aiomqtt.Client(HOST, broker.port, identifier=bus.client_id, clean_session=True):
            await until(lambda: bus.counters.reconnects >= 1 or not bus.connected)
        await until(lambda: bus.counters.sessions_lost >= 1)
        await bus.wait_connected(WAIT_S)
    assert bus.counters.sessions_lost >= 1


async def test_subscribe_while_connected(broker: MqttBroker) -> None:
    async with aiomqtt.Client(HOST, broker.port, identifier=cid("other")) as other:
        await other.publish("late/1", b"retained", qos=1, retain=True)
    inbox = Inbox()
    async with make_bus(broker.port, "daemon") as bus:
        await bus.wait_connected(WAIT_S)
        bus.subscribe("late/+", inbox.handler)  # asks the broker now: the retained message comes
        await inbox.wait_for(1)
        with pytest.raises(ValueError):  # noqa: PT011 - aiomqtt's message
            bus.subscribe("bad/#/filter", inbox.handler)
    assert inbox.items == [("late/1", b"retained")]


async def test_failing_handler_does_not_stop_delivery(broker: MqttBroker) -> None:
    inbox, also = Inbox(), Inbox()

    async def flaky(topic: str, payload: bytes) -> None:
        if payload == b"boom":
            raise RuntimeError("handler bug")
        await inbox.handler(topic, payload)

    sub, pub = make_bus(broker.port, "sub"), make_bus(broker.port, "pub")
    sub.subscribe("h/#", flaky)
    sub.subscribe("h/#", also.handler)  # a second handler on the same filter
    async with sub, pub:
        await sub.wait_connected(WAIT_S)
        for body in (b"one", b"boom", b"two"):
            await pub.publish("h/x", body)
        await inbox.wait_for(2)
        await also.wait_for(3)
    assert inbox.payloads == [b"one", b"two"]
    assert also.payloads == [b"one", b"boom", b"two"]
    assert sub.counters.handler_errors == 1
    assert sub.connected is False  # closed


async def test_a_busy_handler_keeps_its_messages_across_a_reconnect(broker: MqttBroker) -> None:
    # Messages the client has acknowledged are handled even though the connection drops while
    # the handler is still busy with the first one, and the handler is not cancelled.
    release = asyncio.Event()
    inbox = Inbox()

    async def slow(topic: str, payload: bytes) -> None:
        await release.wait()
        await inbox.handler(topic, payload)

    bus = make_bus(broker.port, "daemon")
    bus.subscribe("busy/#", slow)
    async with bus:
        await bus.wait_connected(WAIT_S)
        async with aiomqtt.Client(HOST, broker.port, identifier=cid("other")) as other:
            for body in (b"a", b"b", b"c"):
                await other.publish("busy/x", body, qos=1)
        # a is in its handler; b and c are received (acknowledged to the broker) and wait for it.
        await until(lambda: bus.counters.messages_in == 1 and bus.backlog == 2)
        await broker.stop()
        await until(lambda: not bus.connected)
        release.set()
        handled_offline = [p for _, p in await inbox.wait_for(3)]
        await broker.start()
        await bus.wait_connected(WAIT_S)
    # All three were handled from what the bus held, with the broker down.
    assert handled_offline == [b"a", b"b", b"c"]
    # QoS 1 is at least once: a broker stopped before an acknowledgement reached it sends that
    # message again after the restart, so a redelivered b or c may follow; nothing else may.
    assert inbox.payloads[:3] == [b"a", b"b", b"c"]
    assert set(inbox.payloads[3:]) <= {b"b", b"c"}
    assert bus.counters.handler_errors == 0


async def test_persistent_session_gets_what_was_sent_while_away(broker: MqttBroker) -> None:
    client_id = cid("daemon")
    first = make_bus(broker.port, "daemon", client_id=client_id)
    first.subscribe("tasks/submit", Inbox().handler)
    async with first:
        await first.wait_connected(WAIT_S)
    await publish_from_another_client(broker.port, "tasks/submit", b"while away")
    inbox = Inbox()
    again = make_bus(broker.port, "daemon", client_id=client_id)
    again.subscribe("tasks/submit", inbox.handler)
    async with again:
        await inbox.wait_for(1)
    assert inbox.payloads == [b"while away"]


async def test_wait_connected_times_out_without_a_broker() -> None:
    port = free_port()
    async with make_bus(port, "lonely") as bus:
        with pytest.raises(BusTimeout, match=f"not connected to {HOST}:{port} within 0.3 s") as info:
            await bus.wait_connected(0.3)
        assert isinstance(info.value, TimeoutError)
        assert bus.counters.connect_failures >= 1
        assert await bus.publish("a/b", b"later") is False
    with pytest.raises(BusClosedError):
        await bus.publish("a/b", b"too late")
    with pytest.raises(BusError, match="only once"):
        await bus.__aenter__()


@pytest.mark.mqtt_broker(users=USERS)
async def test_username_and_password(broker: MqttBroker) -> None:
    inbox = Inbox()
    sub = make_bus(broker.port, "sub", username="daemon", password="s3cret")
    pub = make_bus(broker.port, "pub", username="operator", password="hunter2")
    sub.subscribe("auth/#", inbox.handler)
    async with sub, pub:
        await sub.wait_connected(WAIT_S)
        await pub.publish("auth/ok", b"yes")
        await inbox.wait_for(1)

    # Refused at once, not retried: a retried refusal would count as a connect failure and end
    # in BusTimeout (or SubmitTimeout) rather than BusAuthError.
    bad = make_bus(broker.port, "intruder", username="daemon", password="wrong")
    with pytest.raises(BusAuthError) as info:
        async with bad:
            await bad.wait_connected(WAIT_S)
    assert "Not authorized" in info.value.reason
    assert (bad.counters.connects, bad.counters.connect_failures) == (0, 0)
    anonymous = make_bus(broker.port, "anonymous")
    with pytest.raises(BusAuthError):  # anonymous, and not waiting for the connection
        async with anonymous:
            await asyncio.sleep(10 * WAIT_S)  # cut short by the refusal
    assert (anonymous.counters.connects, anonymous.counters.connect_failures) == (0, 0)
    with pytest.raises(BusAuthError):
        await submit_task(
            HOST, broker.port, "demo", TASK, username="operator", password="wrong", timeout_s=WAIT_S
        )


# --- submit_task ---------------------------------------------------------------------------------

TASK = TaskSubmit(id="survey-17", lat=47.3977, lon=8.5456, deadline_in_s=900.0)


@asynccontextmanager
async def fake_daemon(port: int, fleet: str, *, ignore_first: int = 0) -> AsyncIterator[list[TaskSubmit]]:
    """Answers each submit with `accepted`, except the first `ignore_first` (as if lost)."""
    topics = Topics(fleet)
    seen: list[TaskSubmit] = []
    bus = make_bus(port, "fake-daemon")

    async def on_submit(topic: str, payload: bytes) -> None:
        task = parse_submit(payload)
        seen.append(task)
        if len(seen) > ignore_first:
            status = TaskStatusMsg(id=task.id, state="accepted", at=time.time(), mission_s=12.5)
            await bus.publish(topics.status(task.id), status)

    bus.subscribe(topics.submit, on_submit)
    async with bus:
        await bus.wait_connected(WAIT_S)
        yield seen


async def test_submit_returns_the_daemons_status(broker: MqttBroker) -> None:
    async with fake_daemon(broker.port, "demo") as seen:
        status = await submit_task(HOST, broker.port, "demo", TASK, timeout_s=5.0)
    assert (status.id, status.state, status.mission_s) == ("survey-17", "accepted", 12.5)
    assert seen == [TASK]


async def test_submit_resends_until_answered(broker: MqttBroker) -> None:
    async with fake_daemon(broker.port, "demo", ignore_first=1) as seen:
        status = await submit_task(HOST, broker.port, "demo", TASK, timeout_s=5.0, retry_every_s=0.3)
    assert status.state == "accepted"
    assert seen == [TASK, TASK]


async def test_submit_times_out_when_nobody_answers(broker: MqttBroker) -> None:
    start = time.monotonic()
    async with fake_daemon(broker.port, "demo", ignore_first=1_000) as seen:
        with pytest.raises(SubmitTimeout) as info:
            await submit_task(HOST, broker.port, "demo", TASK, timeout_s=1.0, retry_every_s=0.3)
        elapsed_s = time.monotonic() - start
        match = re.fullmatch(
            r"no status for task 'survey-17' within 1 s \(submitted (\d+) times\); "
            r"is the daemon of fleet 'demo' running\?",
            str(info.value),
        )
        assert match is not None, str(info.value)
        sent = int(match.group(1))
        # It resent while it waited, and says how often: every submit it counts reached the daemon
        # (one more may have, if the timeout cut its acknowledgement short).
        await until(lambda: len(seen) >= sent)
        assert sent <= len(seen) <= sent + 1
    assert sent >= 2
    assert elapsed_s >= 1.0  # it did wait the whole timeout
    assert issubclass(SubmitTimeout, TimeoutError)
    assert issubclass(SubmitTimeout, BusError)


async def test_submit_times_out_when_the_broker_is_unreachable() -> None:
    with pytest.raises(SubmitTimeout, match="could not reach the MQTT broker"):
        await submit_task(HOST, free_port(), "demo", TASK, timeout_s=0.5)
