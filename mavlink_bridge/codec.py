"""MAVLink 2 framing with pymavlink as the codec, one datagram at a time.

pymavlink parses a byte stream; over UDP every datagram is a whole unit, so a
frame cut short is dropped with its datagram instead of swallowing the next
one. Anything the parser rejects (bad CRC, bad magic, a truncated frame, an
unsigned or badly signed frame when signing is required) is counted in
`CodecStats` and never raised: `decode` returns only good messages.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any, TypeAlias

from pymavlink.dialects.v20 import common as mavlink2

log = logging.getLogger(__name__)

# pymavlink's MAVLink_message; pymavlink ships no type information, so Any for mypy.
MavMessage: TypeAlias = Any

# MAVLink 2 signing timestamps count 10 µs units since 2015-01-01T00:00:00Z.
_SIGNING_EPOCH_UNIX_S = 1420070400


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
        self._tx = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._rx = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._rx.robust_parsing = True
        if signing is not None:
            self._tx.signing.secret_key = signing.secret_key
            self._tx.signing.link_id = signing.link_id
            self._tx.signing.sign_outgoing = True
            self._tx.signing.timestamp = int((time.time() - _SIGNING_EPOCH_UNIX_S) * 1e5)
            self._rx.signing.secret_key = signing.secret_key
            if signing.require_signed:
                self._rx.signing.allow_unsigned_callback = lambda _mav, _msg_id: False
            else:
                self._rx.signing.allow_unsigned_callback = lambda _mav, _msg_id: True

    @property
    def mav(self) -> mavlink2.MAVLink:
        """The pymavlink encoder, for building messages (`codec.mav.heartbeat_encode(...)`)."""
        return self._tx

    def encode(self, msg: MavMessage) -> bytes:
        data: bytes = msg.pack(self._tx)
        self.stats.frames_out += 1
        self.stats.bytes_out += len(data)
        return data

    def decode(self, datagram: bytes) -> list[MavMessage]:
        self.stats.bytes_in += len(datagram)
        rx = self._rx
        rejected_before = rx.signing.reject_count
        out: list[MavMessage] = []
        try:
            msgs = rx.parse_buffer(datagram) or []
        except Exception as err:  # pymavlink can raise on mutated frames; never let it out
            log.debug("undecodable datagram (%d bytes): %s", len(datagram), err)
            msgs = []
            self.stats.bad_frames += 1
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.stats.bad_frames += 1
            else:
                out.append(m)
        if rx.buf_len() > 0:
            self.stats.bad_frames += 1  # a truncated frame: drop it with its datagram
        self._reset_parser()
        self.stats.rejected_signature += rx.signing.reject_count - rejected_before
        self.stats.frames_in += len(out)
        return out

    def _reset_parser(self) -> None:
        rx = self._rx
        rx.buf = bytearray()
        rx.buf_index = 0
        rx.expected_length = mavlink2.HEADER_LEN_V1 + 2
        rx.have_prefix_error = False
