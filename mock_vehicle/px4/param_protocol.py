"""The MAVLink parameter protocol as PX4 serves it, over the vehicle's `ParamTable`.

PARAM_REQUEST_LIST sends the whole table, PARAM_LIST_BURST at a time (PX4 paces it on a UDP
link; all at once would overflow a client's socket buffer). PARAM_REQUEST_READ by name or index
and PARAM_SET answer with PARAM_VALUE of the parameter's type; an unknown name or index gets
PARAM_ERROR DOES_NOT_EXIST, as current PX4 answers; a PARAM_SET of a type other than INT32 and
REAL32 gets PARAM_ERROR TYPE_UNSUPPORTED and one of the other of the two TYPE_MISMATCH, as PX4's
`mavlink_parameters.cpp` answers. Like PX4, the mock does not hold a value to the metadata's
min/max. Unlike PX4, which stores whatever float arrives, a NaN or infinite value is refused and
the value kept is echoed: the mock's physics reads these values.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Callable
from typing import Final

from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.codec import MavMessage
from mavlink_bridge.params import decode_param_value, encode_param_value, param_name
from mock_vehicle.px4.params import MAX_NAME_LEN, ParamTable

log = logging.getLogger(__name__)

M = mavlink2
PARAM_LIST_BURST: Final = 20  # PARAM_VALUEs per burst of a list download (PX4: 20 per loop on UDP)
PARAM_LIST_PAUSE_S: Final = 0.01
# MAVLink's MAV_PARAM_ERROR values newer than pymavlink 2.4's dialect (common.xml: 6 and 7).
PARAM_ERROR_TYPE_UNSUPPORTED: Final = 6
PARAM_ERROR_TYPE_MISMATCH: Final = 7


class ParamServer:
    """Answers a vehicle's parameter traffic; `on_changed(name)` after a value is set."""

    def __init__(
        self,
        mav: mavlink2.MAVLink,
        send: Callable[[MavMessage], None],
        table: ParamTable,
        on_changed: Callable[[str], None],
        name: str,
    ) -> None:
        self._mav = mav
        self._send = send
        self.table = table
        self._on_changed = on_changed
        self._name = name
        self._listing: asyncio.Task[None] | None = None

    def handle(self, msg: MavMessage) -> None:
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_LIST":
            if self._listing is not None:
                self._listing.cancel()  # a repeated request starts the list again, as in PX4
            self._listing = asyncio.create_task(self._send_list(), name=f"{self._name}-params")
        elif kind == "PARAM_REQUEST_READ":
            name = param_name(msg.param_id)
            if msg.param_index >= 0:
                by_index = self.table.by_index(msg.param_index)
                name = by_index.name if by_index is not None else ""
            reply = self.value_message(name)
            if reply is None:
                self._error(msg, name, msg.param_index if msg.param_index >= 0 else -1)
            else:
                self._send(reply)
        elif kind == "PARAM_SET":
            self._set(msg)

    async def stop(self) -> None:
        if self._listing is not None:
            self._listing.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._listing
            self._listing = None

    def value_message(self, name: str) -> MavMessage | None:
        p = self.table.get(name)
        if p is None:
            return None
        return self._mav.param_value_encode(
            name.encode(), encode_param_value(p.value, p.param_type), p.param_type, len(self.table),
            self.table.index_of(name),
        )  # fmt: skip

    async def _send_list(self) -> None:
        for i, p in enumerate(self.table):
            reply = self.value_message(p.name)
            if reply is not None:
                self._send(reply)
            if i % PARAM_LIST_BURST == PARAM_LIST_BURST - 1:
                await asyncio.sleep(PARAM_LIST_PAUSE_S)

    def _set(self, msg: MavMessage) -> None:
        name = param_name(msg.param_id)
        known = self.table.get(name)
        if known is None:
            self._error(msg, name, -1)
            return
        if msg.param_type not in (M.MAV_PARAM_TYPE_INT32, M.MAV_PARAM_TYPE_REAL32):
            self._error(msg, name, -1, PARAM_ERROR_TYPE_UNSUPPORTED)
            return
        if msg.param_type != known.param_type:
            self._error(msg, name, -1, PARAM_ERROR_TYPE_MISMATCH)
            return
        value = decode_param_value(msg.param_value, known.param_type)
        if math.isfinite(value):
            self.table.set(name, value)
            self._on_changed(name)
        reply = self.value_message(name)  # a refused value: the echo carries the value kept
        if reply is not None:
            self._send(reply)

    def _error(
        self, msg: MavMessage, name: str, index: int, error: int = M.MAV_PARAM_ERROR_DOES_NOT_EXIST
    ) -> None:
        log.info("%s: PARAM_ERROR %d for %r (index %d)", self._name, error, name, index)
        self._send(
            self._mav.param_error_encode(
                msg.get_srcSystem(),
                msg.get_srcComponent(),
                name.encode()[:MAX_NAME_LEN],
                index,
                error,
            )
        )
