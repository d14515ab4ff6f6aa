"""The embedded amqtt broker: what the daemon and its clients rely on, through MqttBus and aiomqtt."""

from __future__ import annotations

import asyncio
import socket
from typing import Final

import aiomqtt
import pytest
from aiomqtt.exceptions import MqttConnectError
from mqtt_support import collecting

from scheduler.bus import BusAuthError, MqttBus
from scheduler.embedded_broker import EmbeddedBroker, EmbeddedBrokerError

HOST = "127.0.0.1"


class Inbox:
    """Messages a bus handler received, with a way to wait for them."""

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []
        self._changed = asyncio.Event()

    async def handler(self, topic: str, payload: bytes) -> None:
        self.items.append((topic, payload))
        self._changed.set()

    async def wait_for(self, count: int, timeout_s: float = 5.0) -> list[tuple[str, bytes]]:
        async with asyncio.timeout(timeout_s):
            while len(self.items) < count:
                self._changed.clear()
                await self._changed.wait()
        return self.items


def bus(
    broker: EmbeddedBroker, client_id: str, username: str | None = None, password: str | None = None
) -> MqttBus:
    return MqttBus(
        broker.host,
        broker.port,
        client_id=client_id,
        username=username,
        password=password,
        reconnect_min_s=0.05,
        reconnect_max_s=0.2,
    )


SENTINEL: Final = b"sentinel"


async def until_sentinel(
    client: aiomqtt.Client, got: list[aiomqtt.Message], topic: str, timeout_s: float = 5.0
) -> list[bytes]:
    """Publish a sentinel on `topic` (which `client` is subscribed to) and wait for it to come back.

    The broker sends a client its messages in order on one connection, so whatever it had for
    `client` before the sentinel (a duplicate, a stray retained message) has arrived by then:
    the payloads before the sentinel are all there is, without waiting for a time that only
    probably suffices."""
    await client.publish(topic, SENTINEL, qos=1)
    async with asyncio.timeout(timeout_s):
        while not any(m.payload == SENTINEL for m in got):
            await asyncio.sleep(0.01)
    payloads = [m.payload for m in got]
    return [p for p in payloads[: payloads.index(SENTINEL)] if isinstance(p, bytes)]


async def test_port_zero_picks_a_free_port_and_gives_it_back() -> None:
    async with EmbeddedBroker() as broker:
        assert broker.host == HOST
        assert broker.port > 0
        assert broker.url == f"mqtt://{HOST}:{broker.port}"
        assert broker.running
        port = broker.port
    assert not broker.running
    # The port is free again and no amqtt task outlives the broker.
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((HOST, port))
    await asyncio.sleep(0)
    assert [t for t in asyncio.all_tasks() if t is not asyncio.current_task()] == []


async def test_a_taken_port_is_a_clear_error() -> None:
    async with EmbeddedBroker() as first:
        with pytest.raises(EmbeddedBrokerError, match=str(first.port)):
            async with EmbeddedBroker(port=first.port):
                pass


async def test_qos1_round_trip_through_mqtt_bus() -> None:
    async with EmbeddedBroker() as broker:
        inbox = Inbox()
        sub, pub = bus(broker, "eb-sub"), bus(broker, "eb-pub")
        sub.subscribe("uavsched/t/tasks/+/status", inbox.handler)
        async with sub, pub:
            await sub.wait_connected()
            await pub.wait_connected()
            for i in range(20):
                assert await pub.publish(f"uavsched/t/tasks/k{i}/status", f"m{i}".encode(), qos=1)
            got = await inbox.wait_for(20)
    assert [p for _, p in got] == [f"m{i}".encode() for i in range(20)]  # all of them, in order


async def test_qos1_with_aiomqtt_directly() -> None:
    async with EmbeddedBroker() as broker, aiomqtt.Client(HOST, broker.port, identifier="eb-a") as client:
        await client.subscribe("a/#", qos=1)
        async with collecting(client) as got:
            await client.publish("a/b", b"hello", qos=1)
            async with asyncio.timeout(5.0):
                while not got:
                    await asyncio.sleep(0.01)
    assert str(got[0].topic) == "a/b"
    assert got[0].payload == b"hello"
    assert got[0].qos == 1


async def test_retained_messages_go_to_later_subscribers_and_only_to_them() -> None:
    async with EmbeddedBroker() as broker:
        async with aiomqtt.Client(HOST, broker.port, identifier="eb-pub") as pub:
            await pub.publish("uavsched/t/vehicles/uav0/state", b'{"soc": 80}', qos=1, retain=True)
            await pub.publish("uavsched/t/vehicles/uav0/state", b'{"soc": 79}', qos=1, retain=True)
        async with aiomqtt.Client(HOST, broker.port, identifier="eb-late") as late:
            await late.subscribe("uavsched/t/vehicles/+/state", qos=1)
            async with collecting(late) as got:
                before = await until_sentinel(late, got, "uavsched/t/vehicles/sentinel/state")
            # A client subscribed to something else hears nothing of it (amqtt alone would send
            # every retained message matching any client's filter on connect).
            async with aiomqtt.Client(HOST, broker.port, identifier="eb-other") as other:
                await other.subscribe("elsewhere/#", qos=1)
                async with collecting(other) as other_got:
                    other_before = await until_sentinel(other, other_got, "elsewhere/sentinel")
    assert before == [b'{"soc": 79}']  # the newest one, once
    assert got[0].retain
    assert other_before == []


async def test_persistent_session_gets_what_was_sent_while_away() -> None:
    async with EmbeddedBroker() as broker:
        inbox = Inbox()
        first = bus(broker, "eb-daemon")
        first.subscribe("uavsched/t/tasks/submit", inbox.handler)
        async with first:
            await first.wait_connected()
        async with aiomqtt.Client(HOST, broker.port, identifier="eb-op") as op:
            await op.publish("uavsched/t/tasks/submit", b"while away", qos=1)
        again = bus(broker, "eb-daemon")
        again.subscribe("uavsched/t/tasks/submit", inbox.handler)
        async with again:
            await inbox.wait_for(1)
            await again.wait_connected()
            # A later message on the same session comes after any redelivery of the first.
            assert await again.publish("uavsched/t/tasks/submit", SENTINEL)
            got = await inbox.wait_for(2)
    assert got == [("uavsched/t/tasks/submit", b"while away"), ("uavsched/t/tasks/submit", SENTINEL)]


async def test_persistent_session_with_aiomqtt_and_a_clean_one_forgets() -> None:
    async with EmbeddedBroker() as broker:
        for identifier, clean in (("eb-keep", False), ("eb-forget", True)):
            async with aiomqtt.Client(HOST, broker.port, identifier=identifier, clean_session=clean) as c:
                await c.subscribe("q/#", qos=1)
        async with aiomqtt.Client(HOST, broker.port, identifier="eb-op") as op:
            await op.publish("q/1", b"queued", qos=1)
        received: dict[str, list[bytes]] = {}
        for identifier, clean in (("eb-keep", False), ("eb-forget", True)):
            client = aiomqtt.Client(HOST, broker.port, identifier=identifier, clean_session=clean)
            async with client as c, collecting(c) as got:
                # The clean session has no subscription left: it needs one to hear the sentinel.
                await c.subscribe("q/#", qos=1)
                received[identifier] = await until_sentinel(c, got, "q/sentinel")
    assert received == {"eb-keep": [b"queued"], "eb-forget": []}


async def test_stop_and_start_is_an_outage_clients_ride_out() -> None:
    async with EmbeddedBroker() as broker:
        port = broker.port
        inbox = Inbox()
        sub, pub = bus(broker, "eb-sub"), bus(broker, "eb-pub")
        sub.subscribe("o/#", inbox.handler)
        async with sub, pub:
            await sub.wait_connected()
            await pub.wait_connected()
            await broker.stop()
            assert not broker.running
            async with asyncio.timeout(5.0):
                while sub.connected or pub.connected:
                    await asyncio.sleep(0.01)
            assert not await pub.publish("o/1", b"sent while down", qos=1)  # queued, not lost
            await broker.start()
            assert broker.running
            assert broker.port == port
            await sub.wait_connected()
            got = await inbox.wait_for(1)
        assert got == [("o/1", b"sent while down")]
        assert sub.counters.reconnects == 1


async def test_sessions_survive_stop_and_start() -> None:
    async with EmbeddedBroker() as broker:
        inbox = Inbox()
        first = bus(broker, "eb-daemon")
        first.subscribe("s/#", inbox.handler)
        async with first:
            await first.wait_connected()
        await broker.stop()
        await broker.start()
        async with aiomqtt.Client(HOST, broker.port, identifier="eb-op") as op:
            await op.publish("s/1", b"after restart", qos=1)
        # Published while the client was away and after the restart: only the kept session's
        # subscription can have routed it.
        again = bus(broker, "eb-daemon")
        again.subscribe("s/#", inbox.handler)
        async with again:
            got = await inbox.wait_for(1)
        assert got == [("s/1", b"after restart")]


async def test_users_need_the_right_password() -> None:
    async with EmbeddedBroker(users={"daemon": "s3cret"}) as broker:
        good = bus(broker, "eb-good", username="daemon", password="s3cret")
        async with good:
            await good.wait_connected()
        with pytest.raises(BusAuthError):
            async with bus(broker, "eb-bad", username="daemon", password="wrong") as bad:
                await bad.wait_connected()
        with pytest.raises(MqttConnectError):
            async with aiomqtt.Client(HOST, broker.port, identifier="eb-anon"):
                pass
