"""The optional parts of uavsched and the install that brings each (pyproject.toml's extras).

The core install (`pip install uavsched`) runs the daemon, the MAVLink bridge, the mock
vehicles, the simulators and the shipped default policy's inference. Training, the
solver baselines, the demo's broker and pictures, Ray and PettingZoo are extras. A
command that reaches for one that is not installed fails with `MissingExtraError`, whose
message names the extra to install, instead of a bare `ModuleNotFoundError`.
"""

from __future__ import annotations

import importlib
from types import ModuleType

# The top-level module → the extra that installs it.
EXTRA_OF_MODULE: dict[str, str] = {
    "torch": "train",
    "ortools": "baselines",
    "pyvrp": "baselines",
    "deap": "baselines",
    "matplotlib": "demo",
    "amqtt": "demo",
    "ray": "ray",
    "pettingzoo": "marl",
    "gymnasium": "marl",
}


class MissingExtraError(ModuleNotFoundError):
    """A module of an extra that is not installed; the message says what to install.

    A `ModuleNotFoundError`, so code that already handles a missing module still does."""

    def __init__(self, module: str, extra: str, purpose: str = "") -> None:
        self.extra = extra
        what = f"{purpose} needs" if purpose else "needs"
        super().__init__(
            f"{what} the package {module!r}, which is not installed: "
            f"install it with `pip install 'uavsched[{extra}]'`",
            name=module,
        )


def extra_of(err: ModuleNotFoundError) -> str | None:
    """The extra whose absence caused `err` (None: a module no extra provides)."""
    top = (err.name or "").split(".")[0]
    return EXTRA_OF_MODULE.get(top)


def as_missing_extra(err: ModuleNotFoundError, purpose: str = "") -> MissingExtraError | None:
    """`err` as a `MissingExtraError` naming its extra, or None for a module no extra provides."""
    if isinstance(err, MissingExtraError):
        return err
    extra = extra_of(err)
    if extra is None:
        return None
    return MissingExtraError((err.name or "").split(".")[0], extra, purpose)


def import_extra(module: str, purpose: str = "") -> ModuleType:
    """`importlib.import_module(module)`, raising `MissingExtraError` when an extra it needs is
    not installed (`purpose`, e.g. "the OR-Tools baseline", starts the message)."""
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as err:
        missing = as_missing_extra(err, purpose)
        if missing is None:
            raise
        raise missing from err
