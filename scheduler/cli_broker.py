"""`uavsched broker`: the embedded MQTT broker (the one `uavsched demo` runs) on its own, for trying
the daemon on one machine; mosquitto is the broker for anything beyond that (docs/operations.md).

Loopback only and without credentials: anyone on this host may submit, cancel or forge statuses,
nobody from another host can connect, and nothing is kept on disk.
"""

from __future__ import annotations

import ipaddress
import logging
from collections.abc import Callable
from typing import Annotated, Final

import typer

Fail = Callable[[str], typer.Exit]

log = logging.getLogger("uavsched.broker")

DEFAULT_PORT: Final = 1883
DEFAULT_HOST: Final = "127.0.0.1"
FOR_TRYING: Final = (
    "for trying uavsched on this machine: no credentials, loopback only, nothing kept on disk; "
    "run mosquitto for anything else (examples/mosquitto/, docs/operations.md)"
)


def is_loopback(host: str) -> bool:
    """Whether `host` is a loopback address (127.0.0.0/8, ::1) or `localhost`."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


async def serve(host: str, port: int) -> None:
    """Run the embedded broker on host:port until the task is cancelled or SIGINT/SIGTERM;
    `EmbeddedBrokerError` when it cannot listen (the port is taken)."""
    import asyncio
    import signal

    from scheduler.embedded_broker import EmbeddedBroker

    stopped = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stopped.set)
    async with EmbeddedBroker(host, port) as broker:
        log.warning("MQTT broker on %s, %s", broker.url, FOR_TRYING)
        await stopped.wait()
    log.warning("broker stopped")


def register(app: typer.Typer, fail: Fail) -> None:
    """Add `broker` to the CLI."""

    @app.command("broker")
    def broker(
        port: Annotated[
            int, typer.Option("--port", help="TCP port to listen on (0: a free one, printed).")
        ] = DEFAULT_PORT,
        host: Annotated[
            str, typer.Option("--host", help="Loopback address to listen on (127.0.0.1, ::1).")
        ] = DEFAULT_HOST,
    ) -> None:
        """An MQTT broker for trying the daemon on this machine (the demo's, embedded): no
        credentials, loopback only, until Ctrl-C. Run mosquitto for a real fleet."""
        import asyncio

        from scheduler.embedded_broker import EmbeddedBrokerError

        logging.basicConfig(level=logging.WARNING, format="%(message)s")
        if not is_loopback(host):
            raise fail(
                f"--host {host}: the embedded broker has no credentials, so it listens on loopback only "
                "(127.0.0.1 or ::1); for other hosts run mosquitto (examples/mosquitto/)"
            )
        if not 0 <= port <= 65535:
            raise fail(f"--port must be 0–65535, got {port}")
        try:
            asyncio.run(serve(host, port))
        except EmbeddedBrokerError as e:
            raise fail(
                f"{e} (is another broker, e.g. mosquitto, already listening there? --port N picks another)"
            ) from e
