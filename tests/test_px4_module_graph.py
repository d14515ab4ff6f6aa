"""The mock PX4's modules import in one direction: nothing `vehicle.py` uses imports it back."""

from __future__ import annotations

import ast
from pathlib import Path

PX4 = Path(__file__).resolve().parents[1] / "mock_vehicle" / "px4"
ABOVE_THE_STATE_MACHINE = {"mock_vehicle.px4.vehicle", "mock_vehicle.px4.fleet"}


def _imports(path: Path) -> set[str]:
    """Every module a file imports, at the top or anywhere else (TYPE_CHECKING blocks and
    imports inside functions count: they are the couplings that hid the old circle)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text("utf-8"))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module is not None:
            found.add(node.module)
            found.update(f"{node.module}.{alias.name}" for alias in node.names)
    return found


def test_no_module_below_the_state_machine_imports_it() -> None:
    below = sorted(p for p in PX4.glob("*.py") if p.stem not in ("vehicle", "fleet"))
    assert {p.stem for p in below} >= {"streams", "commands", "flight_state", "params", "param_protocol"}
    for path in below:
        assert not _imports(path) & ABOVE_THE_STATE_MACHINE, path.name


def test_the_state_machine_is_what_imports_the_telemetry_and_the_commands() -> None:
    imported = _imports(PX4 / "vehicle.py")
    wanted = {"mock_vehicle.px4.streams", "mock_vehicle.px4.commands", "mock_vehicle.px4.flight_state"}
    assert wanted <= imported
