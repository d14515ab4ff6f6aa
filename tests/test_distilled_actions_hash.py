"""The shipped distilled policy (`distilled:micro=pretrained`) decides exactly as it did
before its decision path was made faster (docs/experiments.md, "Decision latency").

Each case plays one event-simulator episode with the policy and hashes every action it
returns, epoch by epoch (the epoch's time, then each vehicle's id and action as `repr`
writes them: floats exactly, enums by name). The expected digests were computed ONCE
from the unchanged code, at commit bcce613b ("distill/kernels: why the candidate kernel is
one function", before any of the speed work), by running `episode_digest` from a checkout
of that commit; they are not outputs of the code under test. Anything that changes what
the policy decides changes them — the optimisation must not — and so does a change to
the simulator, the scenario generators or the shipped checkpoints, after which they have
to be recomputed from the policy code as it was (not from the new code).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping

import pytest

from mock_vehicle.scenarios import generate
from policies.interface import FleetSnapshot, MacroAction, Policy
from policies.registry import load
from policies.sim import EventSimulator

SHIPPED = "distilled:micro=pretrained"

# (scenario, N, seed) -> sha256 of the episode's actions, computed at bcce613b (see above).
EXPECTED = {
    ("multi_constraint", 10, 3): "7ac4bd3f3f5afe7fe20a6fcd422cdaee079639fba26a57a8207b18e80a5c706c",
    ("temporal", 10, 4): "12f064a9f1ba60e2bd812eece3f99b232247283afbe0e11ea596f770c3924dde",
    ("multi_constraint", 50, 3): "e1c437fffc56898b65d71bb6b303b8a4dea1234410caa1393e47a97d9874dc03",
    ("temporal", 50, 5): "425412f94e998b897a527890d4ce2bd6c605f1066e9331a0d1b56a46a8c761f0",
}


class Hashing:
    """`policy`, hashing each epoch's actions as it returns them."""

    def __init__(self, policy: Policy) -> None:
        self.policy = policy
        self.name = policy.name
        self.digest = hashlib.sha256()
        self.epochs = 0

    def reset(self, seed: int) -> None:
        self.policy.reset(seed)

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        actions = self.policy.decide(snapshot)
        line = f"{snapshot.time_s!r};" + ";".join(f"{vid}={a!r}" for vid, a in sorted(actions.items()))
        self.digest.update(line.encode() + b"\n")
        self.epochs += 1
        return actions


def episode_digest(scenario: str, n: int, seed: int) -> tuple[str, int]:
    """The sha256 of the shipped policy's actions over one episode, and its epoch count."""
    hashing = Hashing(load(SHIPPED))
    EventSimulator(generate(scenario, n, seed), hashing, seed).run()
    return hashing.digest.hexdigest(), hashing.epochs


@pytest.mark.parametrize(("scenario", "n", "seed"), list(EXPECTED))
def test_the_shipped_policy_decides_as_before_the_speed_work(scenario: str, n: int, seed: int) -> None:
    digest, epochs = episode_digest(scenario, n, seed)
    assert epochs > 20  # an episode with decisions to compare
    assert digest == EXPECTED[(scenario, n, seed)]
