"""Policies by name, by name with options, or by checkpoint path.

    load("greedy")                        a baseline by name
    load("ortools:limit=0.5,speed=slack") a baseline with options (key=value, comma-separated)
    load("greedy+micro:pretrained")       greedy's allocation, a checkpoint's micro level
    load("greedy+micro:runs/x")           ... the micro level of the checkpoint in runs/x
    load("pretrained")                    the shipped AH-SMDP checkpoint
    load("policies/pretrained/…")         any checkpoint directory (or its manifest.json)

Every name is an entry of `REGISTRY` with a one-line help. A baseline entry names
the module that builds it; the module is imported only when that policy is loaded
(so ortools, pyvrp, deap and torch are imported only by the policies that need
them) and exposes `make_policy(options: Mapping[str, str]) -> Policy`, which
raises `ValueError` for an unknown or invalid option. A learned entry names a
checkpoint directory under `policies/pretrained/`, loaded through the checkpoint
loader. An entry whose module or checkpoint does not exist yet is still listed;
loading it raises `PolicyUnavailableError` saying what is missing.
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import cast

from policies.errors import PolicyLoadError
from policies.extras import MissingExtraError, import_extra
from policies.interface import Policy

# The checkpoint that ships in the repository (trained on multi_constraint; docs/training.md).
PRETRAINED_DIR = Path(__file__).parent / "pretrained"
PRETRAINED_POLICY = PRETRAINED_DIR / "ahsmdp-multi_constraint"

# What `uavsched demo` uses when no policy is named: the shipped distilled allocator
# (policies/pretrained/distilled, docs/distilled.md: the best online scheduler here, level
# with the OR-Tools rolling horizon at N = 10, far above AH-SMDP and greedy) flying its legs
# with the shipped AH-SMDP checkpoint's micro level. On the validation seeds the micro level
# moves completion by nothing measurable (docs/distilled.md); it is kept because it is what
# adapts a leg in flight (wind, a late start) on the daemon as in the simulator. The daemon's
# config (`uavsched run`) defaults to it too.
DEFAULT_POLICY = "distilled:micro=pretrained"

MANIFEST = "manifest.json"


@dataclass(frozen=True)
class PolicyEntry:
    """One name of the registry.

    - `module`: the module whose `factory` builds the policy from its options (a baseline);
    - `checkpoint`: a checkpoint directory loaded through the checkpoint loader (a learned policy);
    - `preset`: options the entry always passes (e.g. `ga-replan` is `ga` with `replan=true`);
    - `positional`: the option a bare argument after the colon fills (`greedy+micro:CKPT`).
    """

    name: str
    help: str
    module: str | None = None
    factory: str = "make_policy"
    checkpoint: Path | None = None
    preset: Mapping[str, str] = field(default_factory=dict)
    positional: str | None = None
    hint: str = ""  # how to make an unavailable entry available


def _learned(name: str, help_text: str) -> PolicyEntry:
    return PolicyEntry(
        name,
        help_text,
        checkpoint=PRETRAINED_DIR / f"{name}-multi_constraint",
        hint=f"train one with `uavsched train --algo {name}` (docs/training.md)",
    )


_GREEDY_VARIANTS = "policies.baselines.greedy_variants"

REGISTRY: dict[str, PolicyEntry] = {
    e.name: e
    for e in (
        PolicyEntry(
            "greedy",
            "earliest-arrival dispatcher at cruise, charging when energy is what stops it",
            _GREEDY_VARIANTS,
            "make_greedy",
        ),
        PolicyEntry(
            "greedy-fast",
            "greedy's allocation, tasks flown at maximum airspeed, stations at eco speed",
            _GREEDY_VARIANTS,
            "make_greedy_fast",
        ),
        PolicyEntry(
            "greedy+micro",
            "greedy's allocation with a checkpoint's learned micro level (greedy+micro:CKPT)",
            _GREEDY_VARIANTS,
            "make_greedy_micro",
            positional="checkpoint",
        ),
        PolicyEntry(
            "ortools",
            "OR-Tools rolling-horizon VRPTW with an energy dimension, re-solved every epoch",
            "policies.baselines.ortools_policy",
        ),
        PolicyEntry(
            "pyvrp",
            "PyVRP rolling-horizon prize-collecting VRPTW, energy as the distance limit",
            "policies.baselines.pyvrp_policy",
        ),
        PolicyEntry(
            "oracle",
            "clairvoyant: every task known at t = 0, one long solve, the plan flown",
            "policies.baselines.oracle",
        ),
        PolicyEntry(
            "ga", "DEAP genetic algorithm over the tasks known at the start", "policies.baselines.ga"
        ),
        PolicyEntry(
            "ga-replan",
            "the genetic algorithm, re-planning when tasks arrive",
            "policies.baselines.ga",
            preset={"replan": "true"},
        ),
        _learned("mappo", "MAPPO: shared actor, centralised critic, fixed decision step"),
        _learned("ippo", "IPPO: independent PPO on local observations"),
        _learned("smdp", "flat SMDP Q-learning: variable durations, no macro/micro split"),
        PolicyEntry(
            "distilled",
            "learned allocator distilled from the ortools rolling horizon (DAgger), no search",
            "policies.distill.policy",
            hint="train one with `python -m experiments.train_distilled` (docs/distilled.md)",
        ),
        PolicyEntry(
            "pretrained",
            "the shipped AH-SMDP checkpoint (policies/pretrained/ahsmdp-multi_constraint)",
            checkpoint=PRETRAINED_POLICY,
            hint="train one with `uavsched train` (docs/training.md)",
        ),
    )
}


class UnknownPolicyError(LookupError):
    """A spec that is neither a registered name nor a checkpoint path."""

    def __init__(self, name: str) -> None:
        super().__init__(name)
        self.name = name

    def __str__(self) -> str:
        return (
            f"unknown policy {self.name!r}: neither a registered name ({', '.join(REGISTRY)}) "
            "nor a checkpoint directory with a manifest.json"
        )


class PolicyUnavailableError(UnknownPolicyError):
    """A registered name whose module or checkpoint is not there (not built, or a missing package)."""

    def __init__(self, name: str, reason: str) -> None:
        super().__init__(name)
        self.reason = reason

    def __str__(self) -> str:
        return f"policy {self.name!r} is not available: {self.reason}"


class PolicyOptionError(PolicyLoadError):
    """Options that the named policy does not accept (the message names the option)."""


@dataclass(frozen=True)
class PolicySpec:
    """A parsed spec: a registry name and its options, or a checkpoint path."""

    name: str | None
    options: Mapping[str, str]
    path: Path | None = None


def _is_checkpoint(path: Path) -> bool:
    return (path / MANIFEST).is_file() or (path.name == MANIFEST and path.is_file())


def parse_options(text: str, spec: str) -> dict[str, str]:
    """'a=1,b=x' -> {'a': '1', 'b': 'x'}; a clear error for an item without '=' or a repeated key."""
    options: dict[str, str] = {}
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        key, sep, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not sep or not key:
            raise PolicyOptionError(f"policy {spec!r}: option {item!r} is not key=value")
        if key in options:
            raise PolicyOptionError(f"policy {spec!r}: option {key!r} given twice")
        options[key] = value
    return options


def parse_spec(spec: str | Path) -> PolicySpec:
    """Split a spec into a registry name and options, or recognise a checkpoint path.

    A checkpoint path wins over a name (a directory called `greedy` holding a manifest
    is that checkpoint). An unknown name raises `UnknownPolicyError`."""
    text = str(spec)
    path = Path(text)
    if _is_checkpoint(path):
        return PolicySpec(None, {}, path)
    name, sep, rest = text.partition(":")
    entry = REGISTRY.get(name)
    if entry is None:
        raise UnknownPolicyError(text)
    if not sep:
        return PolicySpec(name, {})
    if entry.positional is not None and "=" not in rest.split(",")[0]:
        # A bare argument (a checkpoint path may hold commas or '=' further on: take it whole).
        return PolicySpec(name, {entry.positional: rest})
    return PolicySpec(name, parse_options(rest, text))


def names() -> list[str]:
    """Every registered name, in the registry's order."""
    return list(REGISTRY)


def describe() -> list[tuple[str, str]]:
    """(name, one-line help) for every registered name."""
    return [(e.name, e.help) for e in REGISTRY.values()]


def is_available(name: str) -> bool:
    """Whether `name`'s module can be found or its checkpoint exists (nothing is imported)."""
    entry = REGISTRY[name]
    if entry.checkpoint is not None:
        return _is_checkpoint(entry.checkpoint)
    assert entry.module is not None  # an entry is a module or a checkpoint
    return importlib.util.find_spec(entry.module) is not None


def _load_checkpoint(path: Path) -> Policy:
    from policies.ahsmdp.checkpoint import load_policy  # pydantic models and numpy: only for checkpoints

    return load_policy(path)


def _factory(entry: PolicyEntry) -> Callable[[Mapping[str, str]], Policy]:
    assert entry.module is not None
    try:
        module = import_extra(entry.module, entry.module)
    except MissingExtraError as err:  # e.g. ortools without the `baselines` extra: say what to install
        raise PolicyUnavailableError(entry.name, str(err)) from err
    except ModuleNotFoundError as err:
        missing = err.name or "?"
        what = "not built yet" if entry.module.startswith(missing) else f"needs the package {missing!r}"
        raise PolicyUnavailableError(entry.name, f"{entry.module} {what} ({err})") from err
    factory = getattr(module, entry.factory, None)
    if not callable(factory):
        raise PolicyUnavailableError(entry.name, f"{entry.module} has no {entry.factory}(options)")
    return cast(Callable[[Mapping[str, str]], Policy], factory)


def load(spec: str | Path) -> Policy:
    """A ready policy for `spec` (see the module docstring for the forms).

    Raises `UnknownPolicyError` for a spec that is neither a name nor a checkpoint,
    `PolicyUnavailableError` (a subclass) for a name whose module or checkpoint is
    missing, `PolicyOptionError` for options the policy rejects, and
    `policies.errors.PolicyLoadError` for a checkpoint that cannot be used."""
    parsed = parse_spec(spec)
    if parsed.path is not None:
        return _load_checkpoint(parsed.path)
    assert parsed.name is not None
    entry = REGISTRY[parsed.name]
    if entry.checkpoint is not None:
        if parsed.options:
            raise PolicyOptionError(f"policy {parsed.name!r} takes no options, got {dict(parsed.options)}")
        if not _is_checkpoint(entry.checkpoint):
            raise PolicyUnavailableError(
                entry.name, f"no checkpoint at {entry.checkpoint}; {entry.hint or 'train one'}"
            )
        return _load_checkpoint(entry.checkpoint)
    factory = _factory(entry)
    options = {**entry.preset, **parsed.options}
    try:
        return factory(options)
    except PolicyLoadError:
        raise
    except ValueError as err:
        raise PolicyOptionError(f"policy {str(spec)!r}: {err}") from err


# The --policy help of the command line: every name, and the other forms.
POLICY_HELP = (
    f"A policy: {', '.join(REGISTRY)}; NAME:key=value,… for options; greedy+micro:CKPT; "
    "or a checkpoint path."
)
