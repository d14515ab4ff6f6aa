"""PX4 flight modes: the one table lives with the MAVLink bridge (`mavlink_bridge.px4_modes`)."""

from mavlink_bridge.px4_modes import Px4Mode

__all__ = ["Px4Mode"]
