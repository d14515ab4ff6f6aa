"""Decisions and the world they are trained in: the policy interface, the fleet
simulators, the greedy dispatcher, and `load` for policies by name or path."""

from policies.interface import (
    Charge,
    FleetSnapshot,
    Hold,
    MacroAction,
    Policy,
    Serve,
    SpeedLevel,
    StationView,
    TaskView,
    VehicleStatus,
    VehicleView,
)
from policies.registry import REGISTRY, UnknownPolicyError, load

__all__ = [
    "REGISTRY",
    "Charge",
    "FleetSnapshot",
    "Hold",
    "MacroAction",
    "Policy",
    "Serve",
    "SpeedLevel",
    "StationView",
    "TaskView",
    "UnknownPolicyError",
    "VehicleStatus",
    "VehicleView",
    "load",
]
