"""Defaults of the testing kit, in a module light enough for the plugin to import at pytest start."""

from __future__ import annotations

from typing import Final

DEFAULT_FLEET_SIZE: Final = 3
DEFAULT_SCENARIO: Final = "baseline"
DEFAULT_SPEEDUP: Final = 20.0  # simulated seconds per wall second: a 3-task test in a few seconds
DEFAULT_FLEET_ID: Final = "test"
TEST_WATCHDOG_S: Final = 0.5  # the daemon's default is 5 s; tests want quick reactions
ATTACH_TIMEOUT_S: Final = 15.0  # a fleet on loopback is heard within a second or two
