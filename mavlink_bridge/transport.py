"""MAVLink over asyncio UDP: one socket, datagrams in and out through a `MavlinkCodec`.

The socket sends to a configured remote until it hears from someone, then
answers whoever last sent it a good MAVLink message on the same socket — the
way PX4 SITL talks to a ground station on 14540+i. A datagram the codec
rejects (garbage, a bad CRC, an unsigned frame when signing is required)
does not redirect the link. Receiving never raises into the event loop: bad
frames are counted by the codec, and a failing handler is logged.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from dataclasses import dataclass
from urllib.parse import urlparse

from mavlink_bridge.codec import MavlinkCodec, MavMessage

log = logging.getLogger(__name__)

Address = tuple[str, int]
MessageHandler = Callable[[MavMessage, Address], None]


class TransportError(ValueError):
    """A connection address that cannot be used."""


@dataclass(frozen=True)
class UdpAddress:
    host: str
    port: int

    @classmethod
    def parse(cls, url: str) -> UdpAddress:
        """`udp://HOST:PORT` (also `udpout://`, `udpin://`, or bare `HOST:PORT`)."""
        text = url if "://" in url else f"udp://{url}"
        parsed = urlparse(text)
        if parsed.scheme not in ("udp", "udpout", "udpin"):
            raise TransportError(f"{url!r}: expected udp://HOST:PORT")
        try:
            port = parsed.port
        except ValueError as err:
            raise TransportError(f"{url!r}: bad port") from err
        if not parsed.hostname or port is None:
            raise TransportError(f"{url!r}: expected udp://HOST:PORT")
        return cls(parsed.hostname, port)

    @property
    def pair(self) -> Address:
        return (self.host, self.port)


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, owner: UdpTransport) -> None:
        self.owner = owner

    def datagram_received(self, data: bytes, addr: tuple[str | object, int]) -> None:
        self.owner._received(data, (str(addr[0]), int(addr[1])))

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable while the ground station is not up yet: expected.
        log.debug("udp error: %s", exc)


class UdpTransport:
    """A bound UDP socket that speaks MAVLink through `codec`."""

    def __init__(
        self, codec: MavlinkCodec, on_message: MessageHandler, remote: Address | None = None
    ) -> None:
        self.codec = codec
        self.on_message = on_message
        self.remote = remote
        self._transport: asyncio.DatagramTransport | None = None
        self.handler_errors = 0

    @classmethod
    async def open(
        cls,
        codec: MavlinkCodec,
        on_message: MessageHandler,
        *,
        local: Address = ("127.0.0.1", 0),
        remote: Address | None = None,
    ) -> UdpTransport:
        self = cls(codec, on_message, remote)
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(lambda: _Protocol(self), local_addr=local)
        self._transport = transport
        return self

    @property
    def local_address(self) -> Address:
        if self._transport is None:
            raise RuntimeError("transport is not open")
        host, port = self._transport.get_extra_info("sockname")[:2]
        return (str(host), int(port))

    def send(self, msg: MavMessage, addr: Address | None = None) -> bool:
        """Send one message to `addr` or the current peer; False when there is nowhere to send."""
        target = addr or self.remote
        if self._transport is None or target is None or self._transport.is_closing():
            return False
        self.send_bytes(self.codec.encode(msg), target)
        return True

    def send_bytes(self, data: bytes, addr: Address) -> None:
        if self._transport is not None and not self._transport.is_closing():
            self._transport.sendto(data, addr)

    def _received(self, data: bytes, addr: Address) -> None:
        msgs = self.codec.decode(data)
        if not msgs:
            return  # nothing good in it: not a peer to answer
        self.remote = addr
        for msg in msgs:
            try:
                self.on_message(msg, addr)
            except Exception:
                self.handler_errors += 1
                log.exception("MAVLink handler failed on %s", msg.get_type())

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None
