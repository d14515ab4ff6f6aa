"""Scenarios: the data model, YAML/JSON files, built-in generators, E-VRPTW import."""

from mock_vehicle.scenarios.generators import (
    MAX_FLEET_SIZE,
    MIN_FLEET_SIZE,
    PROFILES,
    UnknownScenarioError,
    builtin_scenario_names,
    generate,
)
from mock_vehicle.scenarios.io import (
    ScenarioError,
    load_scenario,
    save_scenario,
    scenario_from_text,
    scenario_to_text,
)
from mock_vehicle.scenarios.model import (
    AirframeSpec,
    Area,
    Fleet,
    Origin,
    Scenario,
    Station,
    Task,
    VehicleConfig,
    VehicleSpec,
    Wind,
)

__all__ = [
    "MAX_FLEET_SIZE",
    "MIN_FLEET_SIZE",
    "PROFILES",
    "AirframeSpec",
    "Area",
    "Fleet",
    "Origin",
    "Scenario",
    "ScenarioError",
    "Station",
    "Task",
    "UnknownScenarioError",
    "VehicleConfig",
    "VehicleSpec",
    "Wind",
    "builtin_scenario_names",
    "generate",
    "load_scenario",
    "save_scenario",
    "scenario_from_text",
    "scenario_to_text",
]
