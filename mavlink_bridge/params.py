"""PX4's parameter wire format, for both ends of PARAM_VALUE / PARAM_SET.

PX4 carries INT32 parameters *bytewise* in the messages' float field (the
int's four bytes reinterpreted as a float), as MAVSDK and QGC expect from a
PX4 autopilot; REAL32 values are plain floats. Names are 16-byte, NUL-padded.
"""

from __future__ import annotations

import struct

from pymavlink.dialects.v20 import common as mavlink2

INT32 = mavlink2.MAV_PARAM_TYPE_INT32


def encode_param_value(value: float, param_type: int) -> float:
    """The float that goes on the wire for a parameter value of this type."""
    if param_type == INT32:
        return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])
    return float(value)


def decode_param_value(wire: float, param_type: int) -> float:
    """The value a PARAM_VALUE / PARAM_SET float carries for this type."""
    if param_type == INT32:
        return float(struct.unpack("<i", struct.pack("<f", wire))[0])
    return float(wire)


def param_name(raw: str | bytes) -> str:
    """A parameter id as text, without its NUL padding."""
    text = raw.decode(errors="replace") if isinstance(raw, bytes) else raw
    return text.rstrip("\x00")
