"""Policies by name, and `load` for names or (later) checkpoint paths."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from policies.greedy import GreedyPolicy
from policies.interface import Policy

HEURISTICS: dict[str, Callable[[], Policy]] = {
    "greedy": GreedyPolicy,
}


# What the demo and the daemon use when no policy is named; becomes the shipped
# checkpoint once one is trained (issue 5).
DEFAULT_POLICY = "greedy"


class UnknownPolicyError(LookupError):
    def __init__(self, name: str) -> None:
        super().__init__(name)
        self.name = name

    def __str__(self) -> str:
        return f"unknown policy {self.name!r}; available: {', '.join(sorted(HEURISTICS))}"


def load(name_or_path: str | Path) -> Policy:
    """A ready policy: a heuristic by name (checkpoints arrive with the learner)."""
    key = str(name_or_path)
    factory = HEURISTICS.get(key)
    if factory is None:
        raise UnknownPolicyError(key)
    return factory()
