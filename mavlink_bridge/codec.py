"""MAVLink 2 framing with pymavlink as the codec, one datagram at a time.

pymavlink parses a byte stream; over UDP every datagram is a whole unit, so a
frame cut short is dropped with its datagram instead of swallowing the next
one. Anything the parser rejects (bad CRC, bad magic, a truncated frame, an
unsigned or badly signed frame when signing is required, a message id outside
the dialect, whose CRC and signature cannot be checked) is counted in
`CodecStats` and never raised: `decode` returns only good messages.

Signing timestamps follow the wall clock both ways: outgoing frames never lag
it (a client that joins late accepts them), and a new incoming stream more than
a minute older than it is refused (a replay), as the MAVLink 2 signing spec says.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any, TypeAlias

from pymavlink.dialects.v20 import common as mavlink2

log = logging.getLogger(__name__)

_BAD_DATA = mavlink2.MAVLink_bad_data
_UNKNOWN = mavlink2.MAVLink_unknown

# pymavlink's MAVLink_message; pymavlink ships no type information, so Any for mypy.
MavMessage: TypeAlias = Any

# MAVLink 2 signing timestamps count 10 µs units since 2015-01-01T00:00:00Z.
_SIGNING_EPOCH_UNIX_S = 1420070400


def _signing_now() -> int:
    """The current MAVLink 2 signing timestamp (10 µs units since 2015)."""
    return int((time.time() - _SIGNING_EPOCH_UNIX_S) * 1e5)


@dataclass
class CodecStats:
    frames_in: int = 0
    frames_out: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    bad_frames: int = 0
    rejected_signature: int = 0


@dataclass(frozen=True)
class SigningConfig:
    """MAVLink 2 signing: a 32-byte shared secret; unsigned frames are refused when required."""

    secret_key: bytes
    link_id: int = 0
    require_signed: bool = True

    def __post_init__(self) -> None:
        if len(self.secret_key) != 32:
            raise ValueError(f"a MAVLink signing key is 32 bytes, got {len(self.secret_key)}")


class MavlinkCodec:
    """Encodes as one (system, component) and decodes whatever arrives."""

    def __init__(self, system_id: int, component_id: int, signing: SigningConfig | None = None) -> None:
        self.system_id = system_id
        self.component_id = component_id
        self.stats = CodecStats()
        self._signing = signing
        self._tx = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._rx = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._rx.robust_parsing = True
        if signing is not None:
            self._tx.signing.secret_key = signing.secret_key
            self._tx.signing.link_id = signing.link_id
            self._tx.signing.sign_outgoing = True
            self._tx.signing.timestamp = _signing_now()
            self._rx.signing.secret_key = signing.secret_key
            self._rx.signing.timestamp = _signing_now()
            if signing.require_signed:
                self._rx.signing.allow_unsigned_callback = lambda _mav, _msg_id: False
            else:
                self._rx.signing.allow_unsigned_callback = lambda _mav, _msg_id: True

    @property
    def mav(self) -> mavlink2.MAVLink:
        """The pymavlink encoder, for building messages (`codec.mav.heartbeat_encode(...)`)."""
        return self._tx

    def encode(self, msg: MavMessage) -> bytes:
        if self._signing is not None:
            # pymavlink only adds 1 per frame: keep up with the clock, or after a minute of
            # uptime a client that connects anew refuses our frames as a stale stream.
            self._tx.signing.timestamp = max(self._tx.signing.timestamp, _signing_now())
        data: bytes = msg.pack(self._tx)
        self.stats.frames_out += 1
        self.stats.bytes_out += len(data)
        return data

    def decode(self, datagram: bytes) -> list[MavMessage]:
        """The good messages of one UDP datagram; a frame cut short is dropped with it."""
        return self._decode(datagram, whole=True)

    def decode_stream(self, chunk: bytes) -> list[MavMessage]:
        """The good messages completed by this chunk of a byte stream (TCP, serial): a
        partial frame at the end waits for the next chunk."""
        return self._decode(chunk, whole=False)

    def _decode(self, datagram: bytes, whole: bool) -> list[MavMessage]:
        # The receive path of every telemetry frame: kept lean (benchmarks/bench_bridge.py).
        stats = self.stats
        stats.bytes_in += len(datagram)
        rx = self._rx
        signing = rx.signing
        if self._signing is not None:
            # pymavlink judges a new stream against this timestamp: without the clock it
            # would take a recorded frame of any age as the start of a stream.
            signing.timestamp = max(signing.timestamp, _signing_now())
        rejected_before = signing.reject_count
        out: list[MavMessage] = []
        try:
            # parse_buffer's loop, without its last call to find nothing more once every byte
            # is used (one frame per datagram is the rule on UDP).
            m = rx.parse_char(datagram)
            while m is not None:
                # pymavlink hands back an id it does not know as MAVLink_unknown before checking
                # its CRC or its signature: it is neither verified nor usable, so drop it.
                cls = type(m)
                if cls is _BAD_DATA or cls is _UNKNOWN:
                    stats.bad_frames += 1
                else:
                    out.append(m)
                m = rx.parse_char(b"") if rx.buf else None
        except Exception as err:  # pymavlink can raise on mutated frames; never let it out
            log.debug("undecodable datagram (%d bytes): %s", len(datagram), err)
            stats.bad_frames += 1
        # pymavlink empties its buffer once every byte is used: anything left is a frame cut
        # short, dropped with its datagram.
        if whole and rx.buf:
            stats.bad_frames += 1
            self._reset_parser()
        if signing.reject_count != rejected_before:
            stats.rejected_signature += signing.reject_count - rejected_before
        stats.frames_in += len(out)
        return out

    def _reset_parser(self) -> None:
        rx = self._rx
        rx.buf = bytearray()
        rx.buf_index = 0
        rx.expected_length = mavlink2.HEADER_LEN_V1 + 2
        rx.have_prefix_error = False
