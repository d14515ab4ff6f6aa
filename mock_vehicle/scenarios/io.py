"""Load and save scenarios as YAML or JSON; errors name the file and the field."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import ValidationError

from mock_vehicle.scenarios.model import Scenario

ScenarioFormat = Literal["yaml", "json"]


class ScenarioError(ValueError):
    """A scenario that cannot be read or built; the message says where and why."""


def format_validation_error(err: ValidationError) -> str:
    parts = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "<root>"
        parts.append(f"{loc}: {e['msg']}")
    return "; ".join(parts)


def scenario_to_text(scenario: Scenario, fmt: ScenarioFormat = "yaml") -> str:
    data = scenario.model_dump(mode="json")
    if fmt == "json":
        return json.dumps(data, indent=2) + "\n"
    return yaml.safe_dump(data, sort_keys=False, allow_unicode=True)


def scenario_from_data(data: Any, source: str = "<data>") -> Scenario:
    try:
        return Scenario.model_validate(data)
    except ValidationError as err:
        raise ScenarioError(f"{source}: invalid scenario: {format_validation_error(err)}") from err


def scenario_from_text(text: str, fmt: ScenarioFormat = "yaml", source: str = "<text>") -> Scenario:
    try:
        data = json.loads(text) if fmt == "json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as err:
        detail = " ".join(str(err).split())  # one line: YAML errors span several
        raise ScenarioError(f"{source}: not valid {fmt.upper()}: {detail}") from err
    if not isinstance(data, dict):
        raise ScenarioError(f"{source}: expected a mapping at the top level, got {type(data).__name__}")
    return scenario_from_data(data, source)


def _format_for(path: Path) -> ScenarioFormat:
    return "json" if path.suffix.lower() == ".json" else "yaml"


def load_scenario(path: str | Path) -> Scenario:
    """Read a scenario file (.yaml/.yml or .json)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as err:
        raise ScenarioError(f"{p}: cannot read scenario file: {err.strerror or err}") from err
    return scenario_from_text(text, _format_for(p), source=str(p))


def save_scenario(scenario: Scenario, path: str | Path) -> Path:
    p = Path(path)
    p.write_text(scenario_to_text(scenario, _format_for(p)), encoding="utf-8")
    return p
