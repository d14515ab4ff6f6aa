"""The vehicle side of the MAVLink mission protocol: upload, download, clear.

Upload: MISSION_COUNT → MISSION_REQUEST_INT per seq → MISSION_ITEM_INT →
MISSION_ACK after the last item. Clients retry a step after ~0.5 s, so a
repeated COUNT restarts the transfer, a duplicate item re-asks for the one
still missing, and a repeated last item re-sends the final ACK. A request the
client never answers is re-sent after `REQUEST_TIMEOUT_S`, up to
`REQUEST_RETRIES` times. Items are validated as they arrive; the first bad one
ends the upload with the specific MAV_MISSION_RESULT. Downloads echo the
stored items unchanged. Mission, fence and rally plans are kept apart; only
the mission is flown.

Coordinates: x = y = 0, and x = y = INT32_MAX (MAVLink's "not given"; NaN in
both of a MISSION_ITEM's x and y), give no place: the item is flown where the
vehicle is. Anything else must be a place: a latitude outside ±90° (a NaN's
bit pattern sent as an integer reads as 214°) is INVALID_PARAM5_X, a
longitude outside ±180° INVALID_PARAM6_Y, an altitude outside
`MIN_ALT_M`…`MAX_ALT_M`, or below home for an item flown at its altitude,
INVALID_PARAM7. The vehicle never flies toward a coordinate that is not one.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, replace

from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.codec import MavMessage

log = logging.getLogger(__name__)

M = mavlink2
MAX_ITEMS = 500
REQUEST_TIMEOUT_S = 0.5
REQUEST_RETRIES = 5
MIN_ALT_M = -500.0  # the altitudes (z, in the item's frame) an item or command may give
MAX_ALT_M = 10000.0
INT32_MAX = 2**31 - 1
# A float's NaN sent in an integer field: float64's high word, float32's quiet NaN. Both read as
# latitudes of about 214°, never a place.
NAN_AS_INT32 = frozenset({0x7FF80000, 0x7FC00000})

# Items flown to their altitude: that altitude must not be below home.
FLOWN_AT_ALTITUDE = {
    M.MAV_CMD_NAV_WAYPOINT,
    M.MAV_CMD_NAV_LOITER_UNLIM,
    M.MAV_CMD_NAV_LOITER_TURNS,
    M.MAV_CMD_NAV_LOITER_TIME,
}

# Frames the mock flies: global with altitude relative to home or AMSL, int or float.
RELATIVE_FRAMES = {M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
AMSL_FRAMES = {M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT}
POSITION_FRAMES = RELATIVE_FRAMES | AMSL_FRAMES
NAV_WITH_POSITION = {
    M.MAV_CMD_NAV_WAYPOINT,
    M.MAV_CMD_NAV_LOITER_UNLIM,
    M.MAV_CMD_NAV_LOITER_TURNS,
    M.MAV_CMD_NAV_LOITER_TIME,
    M.MAV_CMD_NAV_LAND,
    M.MAV_CMD_NAV_TAKEOFF,
}


@dataclass(frozen=True)
class StoredItem:
    """A mission item exactly as uploaded (lat/lon as degE7 for global frames)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int
    as_float: bool = False  # came as MISSION_ITEM (float lat/lon): echo it that way too

    @property
    def lat_deg(self) -> float:
        return self.x / 1e7

    @property
    def lon_deg(self) -> float:
        return self.y / 1e7

    @property
    def has_position(self) -> bool:
        """False for x = y = 0 and x = y = INT32_MAX: no place given, the vehicle's own."""
        return self.frame in POSITION_FRAMES and (self.x, self.y) not in ((0, 0), (INT32_MAX, INT32_MAX))


class BadItemError(ValueError):
    """An item that cannot even be stored; carries its MAV_MISSION_RESULT."""

    def __init__(self, result: int) -> None:
        super().__init__(f"bad mission item (MAV_MISSION_RESULT {result})")
        self.result = result


def _float_field(value: float, frame: int, error: int) -> int:
    """A MISSION_ITEM x or y as MISSION_ITEM_INT carries it (degE7 in global frames)."""
    if not math.isfinite(value):
        raise BadItemError(error)
    stored = int(round(value * 1e7)) if frame in POSITION_FRAMES else int(value)
    if not -INT32_MAX - 1 <= stored <= INT32_MAX:
        raise BadItemError(error)  # no int32 holds it: no coordinate either
    return stored


def _from_message(msg: MavMessage) -> StoredItem:
    if msg.get_type() == "MISSION_ITEM_INT":
        return StoredItem(
            msg.seq,
            msg.frame,
            msg.command,
            msg.current,
            msg.autocontinue,
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            int(msg.x),
            int(msg.y),
            msg.z,
            getattr(msg, "mission_type", 0),
        )
    # MISSION_ITEM: float degrees in global frames; NaN in both x and y is "not given", stored as
    # MISSION_ITEM_INT says it (INT32_MAX), one NaN alone is a bad coordinate.
    if math.isnan(msg.x) and math.isnan(msg.y):
        x = y = INT32_MAX
    else:
        x = _float_field(msg.x, msg.frame, M.MAV_MISSION_INVALID_PARAM5_X)
        y = _float_field(msg.y, msg.frame, M.MAV_MISSION_INVALID_PARAM6_Y)
    return StoredItem(
        msg.seq,
        msg.frame,
        msg.command,
        msg.current,
        msg.autocontinue,
        msg.param1,
        msg.param2,
        msg.param3,
        msg.param4,
        x,
        y,
        msg.z,
        getattr(msg, "mission_type", 0),
        as_float=True,
    )


def validate_item(item: StoredItem, max_speed_m_s: float, home_alt_m: float = 0.0) -> int:
    """MAV_MISSION_ACCEPTED, or the specific error for this item. `home_alt_m`: AMSL of home,
    below which an item flown at its altitude may not go."""
    cmd = item.command
    finite = all(
        math.isfinite(v) or math.isnan(v) for v in (item.param1, item.param2, item.param3, item.param4)
    )
    if not finite:
        return M.MAV_MISSION_INVALID
    if cmd in NAV_WITH_POSITION:
        if item.frame not in POSITION_FRAMES:
            return M.MAV_MISSION_UNSUPPORTED_FRAME
        if item.has_position:  # no place given (0/0, INT32_MAX/INT32_MAX): the vehicle's own
            if not -90.0 <= item.lat_deg <= 90.0:
                return M.MAV_MISSION_INVALID_PARAM5_X
            if not -180.0 <= item.lon_deg <= 180.0:
                return M.MAV_MISSION_INVALID_PARAM6_Y
        if not (math.isfinite(item.z) and MIN_ALT_M <= item.z <= MAX_ALT_M):
            return M.MAV_MISSION_INVALID_PARAM7
        height_m = item.z if item.frame in RELATIVE_FRAMES else item.z - home_alt_m
        if cmd in FLOWN_AT_ALTITUDE and height_m < 0.0:
            return M.MAV_MISSION_INVALID_PARAM7  # below home: into the ground (relative 0 keeps)
    if cmd == M.MAV_CMD_NAV_WAYPOINT:
        if item.param1 < 0.0:
            return M.MAV_MISSION_INVALID_PARAM1  # hold time
        if item.param2 < 0.0:
            return M.MAV_MISSION_INVALID_PARAM2  # acceptance radius
    if cmd == M.MAV_CMD_NAV_LOITER_TIME and item.param1 < 0.0:
        return M.MAV_MISSION_INVALID_PARAM1
    if cmd == M.MAV_CMD_DO_CHANGE_SPEED:
        speed = item.param2
        if not (speed == -1.0 or speed == -2.0 or 0.0 < speed <= max_speed_m_s):
            return M.MAV_MISSION_INVALID_PARAM2
    return M.MAV_MISSION_ACCEPTED


@dataclass
class _Upload:
    mission_type: int
    count: int
    partner: tuple[int, int]
    items: list[StoredItem]
    last_request_s: float
    retries: int = 0
    done: bool = False


Send = Callable[[MavMessage], None]


class MissionServer:
    """Mission storage and the transfer protocol for one vehicle."""

    def __init__(
        self,
        mav: mavlink2.MAVLink,
        send: Send,
        clock_s: Callable[[], float],
        max_speed_m_s: float,
        on_mission_replaced: Callable[[], None],
        nack_upload: Callable[[], int | None],
        home_alt_m: float = 0.0,
    ) -> None:
        self._mav = mav
        self._send = send
        self._clock = clock_s
        self.max_speed_m_s = max_speed_m_s
        self.home_alt_m = home_alt_m
        self._on_mission_replaced = on_mission_replaced
        self._nack_upload = nack_upload
        self.plans: dict[int, list[StoredItem]] = {
            M.MAV_MISSION_TYPE_MISSION: [],
            M.MAV_MISSION_TYPE_FENCE: [],
            M.MAV_MISSION_TYPE_RALLY: [],
        }
        self._upload: _Upload | None = None
        self.uploads_completed = 0
        self.requests_resent = 0

    @property
    def mission(self) -> list[StoredItem]:
        return self.plans[M.MAV_MISSION_TYPE_MISSION]

    def _ack(self, partner: tuple[int, int], result: int, mission_type: int) -> None:
        self._send(self._mav.mission_ack_encode(partner[0], partner[1], result, mission_type))

    def _request(self, up: _Upload, seq: int) -> None:
        up.last_request_s = self._clock()
        self._send(self._mav.mission_request_int_encode(up.partner[0], up.partner[1], seq, up.mission_type))

    def handle(self, msg: MavMessage) -> bool:
        """Handle a mission-protocol message; False if it is not one."""
        kind = msg.get_type()
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        mtype = getattr(msg, "mission_type", 0)
        if kind == "MISSION_COUNT":
            self._begin_upload(partner, msg.count, mtype)
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            self._item(partner, msg)
        elif kind == "MISSION_REQUEST_LIST":
            self._send(
                self._mav.mission_count_encode(partner[0], partner[1], len(self.plans.get(mtype, [])), mtype)
            )
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            self._send_item(partner, msg.seq, mtype, as_int=kind == "MISSION_REQUEST_INT")
        elif kind == "MISSION_CLEAR_ALL":
            types = list(self.plans) if mtype == M.MAV_MISSION_TYPE_ALL else [mtype]
            for t in types:
                if t in self.plans:
                    self.plans[t] = []
            self._upload = None
            if M.MAV_MISSION_TYPE_MISSION in types:
                self._on_mission_replaced()
            self._ack(partner, M.MAV_MISSION_ACCEPTED, mtype)
        elif kind == "MISSION_ACK":
            up = self._upload
            if up is not None and not up.done and up.partner == partner:
                log.debug("upload cancelled by the client (result %s)", msg.type)
                self._upload = None
        else:
            return False
        return True

    def _begin_upload(self, partner: tuple[int, int], count: int, mtype: int) -> None:
        if mtype not in self.plans:
            self._ack(partner, M.MAV_MISSION_UNSUPPORTED, mtype)
            return
        nack = self._nack_upload()
        if nack is not None:
            self._ack(partner, nack, mtype)
            return
        if count > MAX_ITEMS:
            self._ack(partner, M.MAV_MISSION_NO_SPACE, mtype)
            return
        if count == 0:
            self.plans[mtype] = []
            self._upload = None
            if mtype == M.MAV_MISSION_TYPE_MISSION:
                self._on_mission_replaced()
            self._ack(partner, M.MAV_MISSION_ACCEPTED, mtype)
            return
        # A repeated COUNT (the client retrying) restarts the transfer.
        self._upload = _Upload(mtype, count, partner, [], self._clock())
        self._request(self._upload, 0)

    def _item(self, partner: tuple[int, int], msg: MavMessage) -> None:
        up = self._upload
        mtype = getattr(msg, "mission_type", 0)
        if up is None or up.partner != partner or up.mission_type != mtype:
            return  # not in a transfer with this client: ignore, as PX4 does
        if up.done:
            if msg.seq == up.count - 1:
                self._ack(partner, M.MAV_MISSION_ACCEPTED, mtype)  # our ACK was lost: repeat it
            return
        expected = len(up.items)
        if msg.seq != expected:
            self._request(up, expected)  # duplicate or out of order: ask again for the missing one
            return
        try:
            item = _from_message(msg)
        except BadItemError as err:
            self._upload = None
            self._ack(partner, err.result, mtype)
            return
        result = (
            validate_item(item, self.max_speed_m_s, self.home_alt_m)
            if mtype == M.MAV_MISSION_TYPE_MISSION
            else M.MAV_MISSION_ACCEPTED
        )
        if result != M.MAV_MISSION_ACCEPTED:
            self._upload = None
            log.info("mission item %d rejected: result %d", msg.seq, result)
            self._ack(partner, result, mtype)
            return
        up.items.append(item)
        up.retries = 0
        if len(up.items) < up.count:
            self._request(up, len(up.items))
            return
        up.done = True
        self.plans[mtype] = up.items
        self.uploads_completed += 1
        if mtype == M.MAV_MISSION_TYPE_MISSION:
            self._on_mission_replaced()
        self._ack(partner, M.MAV_MISSION_ACCEPTED, mtype)

    def _send_item(self, partner: tuple[int, int], seq: int, mtype: int, as_int: bool) -> None:
        plan = self.plans.get(mtype, [])
        if not 0 <= seq < len(plan):
            self._ack(partner, M.MAV_MISSION_INVALID_SEQUENCE, mtype)
            return
        it = plan[seq]
        head = (partner[0], partner[1], it.seq, it.frame, it.command, it.current, it.autocontinue)
        params = (it.param1, it.param2, it.param3, it.param4)
        if as_int:
            self._send(self._mav.mission_item_int_encode(*head, *params, it.x, it.y, it.z, mtype))
            return
        scale = 1e-7 if it.frame in POSITION_FRAMES else 1.0  # MISSION_ITEM: float degrees
        x, y = it.x * scale, it.y * scale
        if (it.x, it.y) == (INT32_MAX, INT32_MAX):
            x = y = math.nan  # "not given", as a float says it
        self._send(self._mav.mission_item_encode(*head, *params, x, y, it.z, mtype))

    def poll(self) -> None:
        """Re-send a request the client has not answered; give up after the retries."""
        up = self._upload
        if up is None or up.done:
            return
        if self._clock() - up.last_request_s < REQUEST_TIMEOUT_S:
            return
        if up.retries >= REQUEST_RETRIES:
            log.info("mission upload abandoned: no answer to request %d", len(up.items))
            self._ack(up.partner, M.MAV_MISSION_OPERATION_CANCELLED, up.mission_type)
            self._upload = None
            return
        up.retries += 1
        self.requests_resent += 1
        self._request(up, len(up.items))

    def replace_items(self, items: list[StoredItem]) -> None:
        """For tests and restarts: install a mission directly."""
        self.plans[M.MAV_MISSION_TYPE_MISSION] = [replace(it, seq=i) for i, it in enumerate(items)]
        self._on_mission_replaced()
