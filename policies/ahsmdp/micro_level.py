"""The micro level of an AH-SMDP checkpoint, for a policy that borrows it.

`greedy+micro` and `distilled:micro=CKPT` fly their legs with a trained checkpoint's micro
level (`pretrained`: the shipped one) and take its choice at a leg's start as the Serve's
speed (`policies.micro.with_micro_speed`).
"""

from __future__ import annotations

from pathlib import Path

from policies.ahsmdp.checkpoint import is_checkpoint, load_policy
from policies.ahsmdp.policy import AhSmdpPolicy
from policies.micro import MicroHook
from policies.registry import PRETRAINED_POLICY


def load_micro_level(ckpt: str, label: str) -> MicroHook:
    """The micro level of checkpoint `ckpt` (a directory, or `pretrained`). `label` names the
    option in the errors (a ValueError: no checkpoint there, or one without a micro level)."""
    path = PRETRAINED_POLICY if ckpt == "pretrained" else Path(ckpt)
    if not is_checkpoint(path):
        raise ValueError(f"{label}: no manifest.json there (use 'pretrained' or a checkpoint)")
    source = load_policy(path)
    if not isinstance(source, AhSmdpPolicy) or source.micro is None:
        raise ValueError(f"{label} has no micro level (trained with --no-micro?)")
    return source.micro
