"""Decisions and the world they are trained in. This module exports the policy interface
(`Policy`, the snapshot views, the macro actions) and the registry (`load` for a policy by
name or path, `REGISTRY`); the simulators are in `policies.sim`, the policies in their own
modules (`policies.greedy`, `policies.distill`, `policies.ahsmdp`, `policies.baselines`, ...)."""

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
