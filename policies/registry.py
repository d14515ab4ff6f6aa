"""Policies by name or checkpoint path: `load("greedy")`, `load("policies/pretrained/…")`."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from policies.greedy import GreedyPolicy
from policies.interface import Policy

HEURISTICS: dict[str, Callable[[], Policy]] = {
    "greedy": GreedyPolicy,
}

# The checkpoint that ships in the repository (trained on multi_constraint; docs/training.md).
PRETRAINED_DIR = Path(__file__).parent / "pretrained"
PRETRAINED_POLICY = PRETRAINED_DIR / "ahsmdp-multi_constraint"

# What `uavsched demo` uses when no policy is named: the shipped checkpoint. (The daemon's
# config keeps `greedy` as its default: an operator opts in to a learned policy.)
DEFAULT_POLICY = "pretrained"


class UnknownPolicyError(LookupError):
    def __init__(self, name: str) -> None:
        super().__init__(name)
        self.name = name

    def __str__(self) -> str:
        return (
            f"unknown policy {self.name!r}: neither a heuristic ({', '.join(sorted(HEURISTICS))}) "
            "nor a checkpoint directory with a manifest.json"
        )


def load(name_or_path: str | Path) -> Policy:
    """A ready policy: a heuristic by name, or a trained checkpoint by path.

    Raises `UnknownPolicyError` for a name that is neither, and
    `policies.ahsmdp.checkpoint.PolicyLoadError` for a checkpoint that cannot be used."""
    key = str(name_or_path)
    if key == "pretrained" and not (PRETRAINED_POLICY / "manifest.json").is_file():
        raise UnknownPolicyError(key)
    factory = HEURISTICS.get(key)
    if factory is not None:
        return factory()
    if key == "pretrained":
        name_or_path = PRETRAINED_POLICY
    path = Path(name_or_path)
    if (path / "manifest.json").is_file() or (path.name == "manifest.json" and path.is_file()):
        from policies.ahsmdp.checkpoint import load_policy  # torch is imported only when needed

        return load_policy(path)
    raise UnknownPolicyError(key)
