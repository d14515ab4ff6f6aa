"""MQTT authorisation with the shipped mosquitto set-up (examples/mosquitto/): users, the ACL, client
ids bound to users, TLS with client certificates — against a real mosquitto running that very
config file (ports and directories moved by `MosquittoBroker.from_config`).

A refused publish is silent in MQTT 3.1.1 (the broker still acknowledges it), so "nobody got it"
is shown with a positive signal, not a pause: once the forger has its PUBACK the broker has
handled the forged message (queued it to every subscriber, or dropped it); a legitimate message
published after that reaches the same subscriber behind anything forged. The broker's log says
why ("Denied PUBLISH from <user>").
"""

from __future__ import annotations

import asyncio
import sys
import time
import uuid
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import aiomqtt
import pytest
from mqtt_support import collecting

from scheduler.bus import MqttBus
from scheduler.mqtt_api import TaskStatusMsg, TaskSubmit, Topics, parse_submit
from scheduler.submit import submit_task
from uavsched_testing.brokers import MosquittoBroker, MosquittoHandle
from uavsched_testing.certs import Pki, make_pki
from uavsched_testing.fleet import FleetHandle
from uavsched_testing.plugin import DaemonFactory

EXAMPLES = Path(__file__).resolve().parent.parent / "examples" / "mosquitto"
HOST = "127.0.0.1"
WAIT_S = 10.0
PLAIN, TLS_PASSWORD, TLS_CERT = 1883, 8883, 8884  # the shipped config's listeners

# The ACL's users; the daemon of a fleet comes first (the testing kit's daemon logs in as the first).
USERS = {
    "uavsched-demo": "daemon-pw",
    "dispatch-demo": "dispatch-pw",
    "observer-demo": "observer-pw",
    "uavsched-north": "north-pw",
    "dispatch-north": "dispatch-north-pw",
}
DEMO, NORTH = Topics("demo"), Topics("north")


@dataclass
class Shipped:
    broker: MosquittoBroker
    pki: Pki
    rogue: Pki  # another CA, same names: must not get in

    def port(self, listener: int) -> int:
        return self.broker.ports[listener]

    def tls(self, cert_for: str | None = None, *, pki: Pki | None = None) -> aiomqtt.TLSParameters:
        own = pki or self.pki
        cert = own.clients[cert_for] if cert_for is not None else None
        return aiomqtt.TLSParameters(
            ca_certs=str(self.pki.ca_file),
            certfile=None if cert is None else str(cert.cert_file),
            keyfile=None if cert is None else str(cert.key_file),
        )

    def client(self, user: str | None, *, listener: int = PLAIN, **kwargs: Any) -> aiomqtt.Client:
        """An aiomqtt client logged in as `user` (a password user; None: anonymous)."""
        kwargs.setdefault("identifier", f"{user}-{uuid.uuid4().hex[:6]}")
        return aiomqtt.Client(
            HOST,
            self.port(listener),
            username=user,
            password=USERS.get(user or ""),
            **kwargs,
        )

    def denied(self, user: str, topic: str) -> bool:
        """Whether the broker logged refusing a publish by `user` on `topic`."""
        return any(
            f"Denied PUBLISH from {user} (" in line and f"'{topic}'" in line
            for line in self.broker.log_text().splitlines()
        )


@pytest.fixture
async def shipped(tmp_path: Path) -> AsyncIterator[Shipped]:
    """mosquitto running examples/mosquitto/mosquitto.conf with its ACL, the users above, and a
    fresh CA whose server certificate is for 127.0.0.1. Fails (does not skip) without mosquitto:
    `make test` installs it."""
    pki = make_pki(tmp_path / "pki", clients=("uavsched-demo", "dispatch-demo"))
    rogue = make_pki(tmp_path / "rogue", clients=("uavsched-demo",), ca_name="someone else's CA")
    files = {
        "acl": EXAMPLES / "acl",
        "certs/ca.crt": pki.ca_file,
        "certs/server.crt": pki.server.cert_file,
        "certs/server.key": pki.server.key_file,
    }
    broker = await asyncio.to_thread(MosquittoBroker.from_config, EXAMPLES / "mosquitto.conf", USERS, files)
    try:
        await asyncio.to_thread(broker.start)
        yield Shipped(broker, pki, rogue)
    finally:
        await asyncio.to_thread(broker.close)


async def until(condition: Callable[[], bool], what: str, timeout_s: float = WAIT_S) -> None:
    try:
        async with asyncio.timeout(timeout_s):
            while not condition():
                await asyncio.sleep(0.01)
    except TimeoutError:
        raise AssertionError(f"not within {timeout_s:g} s: {what}") from None


async def payloads_up_to(got: list[aiomqtt.Message], sentinel: bytes) -> list[bytes]:
    """Wait for `sentinel` among the received payloads; everything received before it."""
    await until(lambda: any(m.payload == sentinel for m in got), f"the sentinel {sentinel!r}")
    payloads = [m.payload for m in got]
    return [p for p in payloads[: payloads.index(sentinel)] if isinstance(p, bytes)]


def state_msg(vehicle: str, battery_pct: float) -> bytes:
    """A vehicle-state payload (the broker does not read it; the daemon's clients would)."""
    return f'{{"id": "{vehicle}", "battery_pct": {battery_pct}}}'.encode()


# ---- the ACL ---------------------------------------------------------------------------------------


async def test_a_forged_status_from_a_submitter_is_refused(shipped: Shipped) -> None:
    forged_topic = DEMO.status("t-1")
    async with (
        shipped.client("observer-demo") as observer,
        collecting(observer, DEMO.status_filter) as seen,
        shipped.client("dispatch-demo") as forger,
        shipped.client("uavsched-demo") as daemon,
    ):
        await forger.publish(forged_topic, b'{"id": "t-1", "state": "completed"}', qos=1)
        # Acknowledged: the broker has dealt with it. The daemon's own status comes after it.
        await daemon.publish(DEMO.status("t-2"), b"genuine", qos=1)
        before = await payloads_up_to(seen, b"genuine")
    assert before == []
    assert shipped.denied("dispatch-demo", forged_topic)


async def test_a_retained_vehicle_state_forged_by_a_submitter_is_not_kept(shipped: Shipped) -> None:
    forged_topic = DEMO.vehicle_state("uav0")
    async with shipped.client("dispatch-demo") as forger:
        await forger.publish(forged_topic, state_msg("uav0", 3.0), qos=1, retain=True)
    assert shipped.denied("dispatch-demo", forged_topic)
    # A retained message is sent on SUBSCRIBE, before anything published after the SUBACK.
    async with (
        shipped.client("observer-demo") as late,
        collecting(late, DEMO.vehicle_state_filter) as seen,
        shipped.client("uavsched-demo") as daemon,
    ):
        await daemon.publish(DEMO.vehicle_state("uav1"), b"genuine", qos=1, retain=True)
        before = await payloads_up_to(seen, b"genuine")
    assert before == []


async def test_the_daemon_may_publish_status_and_retained_state(shipped: Shipped) -> None:
    """The other side of the two tests above: what the daemon publishes does arrive."""
    async with shipped.client("uavsched-demo") as daemon:
        await daemon.publish(DEMO.vehicle_state("uav0"), state_msg("uav0", 80.0), qos=1, retain=True)
        await daemon.publish(DEMO.events, b"decision", qos=1)
    async with shipped.client("observer-demo") as late, collecting(late, DEMO.vehicle_state_filter) as seen:
        await until(lambda: len(seen) == 1, "the retained state")
    assert seen[0].payload == state_msg("uav0", 80.0)
    assert seen[0].retain


async def test_submitters_reach_only_their_own_fleet_and_observers_publish_nothing(shipped: Shipped) -> None:
    async with (
        shipped.client("uavsched-demo") as demo_daemon,
        collecting(demo_daemon, DEMO.submit, DEMO.cancel) as demo_got,
        shipped.client("uavsched-north") as north_daemon,
        collecting(north_daemon, NORTH.submit, NORTH.cancel) as north_got,
        shipped.client("dispatch-demo") as demo_dispatch,
        shipped.client("dispatch-north") as north_dispatch,
        shipped.client("observer-demo") as observer,
    ):
        # Their own fleet: allowed.
        await demo_dispatch.publish(DEMO.submit, b"demo task", qos=1)
        await demo_dispatch.publish(DEMO.cancel, b"demo cancel", qos=1)
        # Another fleet's, and anything by an observer: dropped.
        await demo_dispatch.publish(NORTH.submit, b"cross-fleet task", qos=1)
        await demo_dispatch.publish(NORTH.cancel, b"cross-fleet cancel", qos=1)
        await observer.publish(DEMO.submit, b"observer task", qos=1)
        await observer.publish(DEMO.cancel, b"observer cancel", qos=1)
        # Sentinels, published after the broker acknowledged all of the above.
        await north_dispatch.publish(NORTH.submit, b"north sentinel", qos=1)
        await demo_dispatch.publish(DEMO.submit, b"demo sentinel", qos=1)
        north_before = await payloads_up_to(north_got, b"north sentinel")
        demo_before = await payloads_up_to(demo_got, b"demo sentinel")
    assert north_before == []
    assert demo_before == [b"demo task", b"demo cancel"]
    assert shipped.denied("dispatch-demo", NORTH.submit)
    assert shipped.denied("observer-demo", DEMO.submit)


async def test_anonymous_and_wrong_passwords_are_refused_on_every_listener(shipped: Shipped) -> None:
    for user, password in ((None, None), ("dispatch-demo", "wrong"), ("nobody", "x")):
        for listener, tls in ((PLAIN, None), (TLS_PASSWORD, shipped.tls())):
            client = aiomqtt.Client(
                HOST, shipped.port(listener), username=user, password=password, tls_params=tls
            )
            with pytest.raises(aiomqtt.MqttCodeError, match="Not authorized|Bad user name or password"):
                async with client:
                    pass


# ---- client ids --------------------------------------------------------------------------------------


def daemon_bus(shipped: Shipped, client_id: str) -> MqttBus:
    return MqttBus(
        HOST,
        shipped.port(PLAIN),
        client_id=client_id,
        username="uavsched-demo",
        password=USERS["uavsched-demo"],
        reconnect_min_s=0.05,
        reconnect_max_s=0.2,
    )


async def test_connecting_with_the_daemons_client_id_takes_nothing_over(shipped: Shipped) -> None:
    got: list[bytes] = []

    async def on_submit(_topic: str, payload: bytes) -> None:
        got.append(payload)

    daemon_id = "uavsched-demo-0123456789abcdef"
    bus = daemon_bus(shipped, daemon_id)
    bus.subscribe(DEMO.submit, on_submit)
    async with bus:
        await bus.wait_connected(WAIT_S)
        # A submitter connects with the daemon's client id (as configured, and as its user name)
        # and a persistent session, as the hijack of issue 14 did: the broker makes its client id
        # its own user name, so the daemon's session is not touched.
        for stolen_id in (daemon_id, "uavsched-demo"):
            async with shipped.client("dispatch-demo", identifier=stolen_id, clean_session=False) as thief:
                await thief.publish(DEMO.submit, stolen_id.encode(), qos=1)
        # The daemon got both on its first connection: a takeover would have cut it off (the
        # broker drops the old connection before it answers the new one) and sent them to the thief.
        await until(lambda: len(got) == 2, "both submits at the daemon")
        assert bus.connected
        assert (bus.counters.connects, bus.counters.reconnects, bus.counters.sessions_lost) == (1, 0, 0)
    assert got == [daemon_id.encode(), b"uavsched-demo"]
    assert "as dispatch-demo" in shipped.broker.log_text()  # the thief's id became its user name


async def test_without_the_binding_the_same_connect_does_take_the_session_over() -> None:
    """Why `use_username_as_clientid` is in the shipped config: a broker with passwords alone lets
    any user kick the daemon off by presenting its client id."""
    broker = await asyncio.to_thread(MosquittoBroker, users=USERS)
    try:
        await asyncio.to_thread(broker.start)
        bus = MqttBus(
            HOST,
            broker.port,
            client_id="uavsched-demo",
            username="uavsched-demo",
            password=USERS["uavsched-demo"],
            reconnect_min_s=0.05,
            reconnect_max_s=0.2,
        )
        async with bus:
            await bus.wait_connected(WAIT_S)
            thief = aiomqtt.Client(
                HOST,
                broker.port,
                identifier="uavsched-demo",
                clean_session=False,
                username="dispatch-demo",
                password=USERS["dispatch-demo"],
            )
            async with thief:
                await until(lambda: bus.counters.reconnects >= 1, "the daemon kicked off and back")
    finally:
        await asyncio.to_thread(broker.close)


# ---- TLS -----------------------------------------------------------------------------------------------


async def test_client_certificates_get_in_as_their_common_name(shipped: Shipped) -> None:
    forged_topic = DEMO.status("t-9")
    port = shipped.port(TLS_CERT)
    as_daemon = aiomqtt.Client(HOST, port, identifier="d", tls_params=shipped.tls("uavsched-demo"))
    as_dispatch = aiomqtt.Client(HOST, port, identifier="s", tls_params=shipped.tls("dispatch-demo"))
    async with as_daemon as daemon, collecting(daemon, DEMO.submit) as got, as_dispatch as dispatch:
        # The certificate's CN is the user: the ACL applies to it as to a password user.
        await dispatch.publish(forged_topic, b"forged", qos=1)
        await dispatch.publish(DEMO.submit, b"over TLS", qos=1)
        await until(lambda: len(got) == 1, "the submit over TLS")
    assert got[0].payload == b"over TLS"
    assert shipped.denied("dispatch-demo", forged_topic)
    # User and client id are the certificate's common name, whatever the client asked for.
    assert "as dispatch-demo (p2, c1, k60, u'dispatch-demo')" in shipped.broker.log_text()


async def test_tls_refuses_missing_and_foreign_certificates_and_plain_mqtt(
    shipped: Shipped, caplog: pytest.LogCaptureFixture
) -> None:
    port = shipped.port(TLS_CERT)
    refusals: dict[str, aiomqtt.TLSParameters | None] = {
        "CERTIFICATE_REQUIRED": shipped.tls(None),  # no client certificate
        "UNKNOWN_CA": shipped.tls("uavsched-demo", pki=shipped.rogue),  # signed by another CA
        "": None,  # no TLS at all: the broker hangs up (how the client reports it varies)
    }

    async def refused(tls: aiomqtt.TLSParameters | None) -> bool:
        # With TLS 1.3 the broker's alert comes after the client's side of the handshake, so
        # paho logs it and the connect then times out: what counts is that it never connects.
        try:
            async with aiomqtt.Client(HOST, port, identifier=uuid.uuid4().hex, tls_params=tls, timeout=3.0):
                return False
        except aiomqtt.MqttError:
            return True

    with caplog.at_level("ERROR", logger="mqtt"):
        outcomes = await asyncio.gather(*(refused(tls) for tls in refusals.values()))
    assert outcomes == [True] * len(refusals)
    # And each for its reason, as paho logged it. With TLS 1.3 the broker's alert can lose the
    # race with its hang-up (paho then logs a reset or an EOF): a refusal is retried until its
    # alert is seen, at most 5 times; every attempt must be refused.
    for reason, tls in refusals.items():
        for _ in range(5):
            if reason in caplog.text:
                break
            with caplog.at_level("ERROR", logger="mqtt"):
                assert await refused(tls)
        assert reason in caplog.text, reason
    # And the client checks the broker: with another CA as its trust, the handshake fails.
    rogue_trust = aiomqtt.TLSParameters(ca_certs=str(shipped.rogue.ca_file))
    with pytest.raises(aiomqtt.MqttError, match="CERTIFICATE_VERIFY_FAILED|certificate verify failed"):
        async with aiomqtt.Client(
            HOST,
            shipped.port(TLS_PASSWORD),
            username="dispatch-demo",
            password=USERS["dispatch-demo"],
            tls_params=rogue_trust,
        ):
            pass


async def test_the_daemon_over_tls_with_its_certificate_end_to_end(
    shipped: Shipped, mock_fleet: FleetHandle, uavsched_daemon_factory: DaemonFactory
) -> None:
    """The real daemon on the client-certificate listener, a submitter on the TLS password
    listener (`submit_task`, as `uavsched submit` does), an observer on the local plain one."""
    cert = shipped.pki.clients["uavsched-demo"]
    daemon = await uavsched_daemon_factory(
        mock_fleet,
        broker=MosquittoHandle(shipped.broker),
        fleet_id="demo",
        mqtt={
            "url": f"mqtts://{HOST}:{shipped.port(TLS_CERT)}",
            "username": None,
            "password": None,
            "client_id": None,  # the default: derived from the key, bound to the CN by the broker anyway
            "ca_file": str(shipped.pki.ca_file),
            "cert_file": str(cert.cert_file),
            "key_file": str(cert.key_file),
        },
    )
    assert daemon.config.mqtt.client_id == daemon.config.mqtt.default_client_id("demo")
    lat, lon = mock_fleet.to_geodetic(500.0, 500.0)
    async with (
        shipped.client("observer-demo") as observer,
        collecting(observer, DEMO.status("tls-1")) as seen,
    ):
        status = await submit_task(
            HOST,
            shipped.port(TLS_PASSWORD),
            "demo",
            TaskSubmit(id="tls-1", lat=lat, lon=lon, deadline_in_s=3000.0),
            username="dispatch-demo",
            password=USERS["dispatch-demo"],
            tls=True,
            tls_ca_file=shipped.pki.ca_file,
            timeout_s=WAIT_S,
        )
        assert status.state == "accepted"
        await until(lambda: len(seen) >= 1, "the observer sees the task's status")
    assert b'"id":"tls-1"' in (seen[0].payload if isinstance(seen[0].payload, bytes) else b"")
    # The daemon is its certificate's common name, as user and as client id.
    assert "as uavsched-demo (p2, c0, k10, u'uavsched-demo')" in shipped.broker.log_text()


async def test_uavsched_submit_logs_in_as_a_submitter_over_tls(shipped: Shipped, tmp_path: Path) -> None:
    """`uavsched submit` as its own user (password file) with the CA: over the TLS
    password listener to a stand-in daemon (the real one is above), which answers."""
    password_file = tmp_path / "dispatch-password.txt"
    password_file.write_text(USERS["dispatch-demo"] + "\n", encoding="utf-8")
    daemon = daemon_bus(shipped, "uavsched-demo")

    async def answer(_topic: str, payload: bytes) -> None:
        task = parse_submit(payload)
        status = TaskStatusMsg(id=task.id, state="accepted", at=time.time())
        await daemon.publish(DEMO.status(task.id), status)

    daemon.subscribe(DEMO.submit, answer)
    async with daemon:
        await daemon.wait_connected(WAIT_S)
        cli = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "scheduler.cli", "submit",
            "--id", "cli-1", "--lat", "47.4", "--lon", "8.55", "--deadline-in", "600",
            "--fleet", "demo", "--mqtt", f"mqtts://{HOST}:{shipped.port(TLS_PASSWORD)}",
            "--username", "dispatch-demo", "--password-file", str(password_file),
            "--ca-file", str(shipped.pki.ca_file), "--timeout", "20",
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
        )  # fmt: skip
        out, err = await asyncio.wait_for(cli.communicate(), 60.0)
    assert cli.returncode == 0, err.decode()
    status = TaskStatusMsg.model_validate_json(out.decode().strip().splitlines()[-1])
    assert (status.id, status.state) == ("cli-1", "accepted")
