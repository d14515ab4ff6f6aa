"""MAVLink 2 on asyncio for a whole fleet: links, vehicles, commands, missions, telemetry.

    import mavlink_bridge

    async with mavlink_bridge.connect("udpin://127.0.0.1:14601") as link:
        vehicle = await link.vehicle(1, timeout_s=10)
        await vehicle.arm()
        async for event in vehicle.events():
            ...

See docs/bridge.md.
"""

from mavlink_bridge.client import BatteryThresholds, CommandPolicy, MissionPolicy, Vehicle
from mavlink_bridge.errors import (
    BridgeError,
    CommandDenied,
    CommandError,
    CommandFailed,
    CommandTemporarilyRejected,
    CommandTimeout,
    CommandUnsupported,
    LinkError,
    MissionTimeout,
    MissionTransferError,
    VehicleConflictError,
    VehicleNotFoundError,
)
from mavlink_bridge.items import (
    ChangeSpeed,
    Land,
    LoiterTime,
    MissionItem,
    RawItem,
    ReturnToLaunch,
    Takeoff,
    Waypoint,
)
from mavlink_bridge.link import Link, LinkConfig, connect
from mavlink_bridge.px4_modes import Px4Mode, parse_px4_mode
from mavlink_bridge.state import EventKind, LandedState, VehicleEvent, VehicleState

__all__ = [
    "BatteryThresholds",
    "BridgeError",
    "ChangeSpeed",
    "CommandDenied",
    "CommandError",
    "CommandFailed",
    "CommandPolicy",
    "CommandTemporarilyRejected",
    "CommandTimeout",
    "CommandUnsupported",
    "EventKind",
    "Land",
    "LandedState",
    "Link",
    "LinkConfig",
    "LinkError",
    "LoiterTime",
    "MissionItem",
    "MissionPolicy",
    "MissionTimeout",
    "MissionTransferError",
    "Px4Mode",
    "RawItem",
    "ReturnToLaunch",
    "Takeoff",
    "Vehicle",
    "VehicleConflictError",
    "VehicleEvent",
    "VehicleNotFoundError",
    "VehicleState",
    "Waypoint",
    "connect",
    "parse_px4_mode",
]
