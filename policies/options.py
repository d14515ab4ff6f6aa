"""Typed reading of a policy's `key=value` options (`policies.load("name:key=value,…")`).

Each reader raises `ValueError` naming the option and what was expected; `check_known`
rejects options the policy does not have, so a typo is an error, not a silent default.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}


def check_known(options: Mapping[str, str], known: Iterable[str], policy: str) -> None:
    allowed = sorted(known)
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        listed = ", ".join(allowed) if allowed else "none"
        raise ValueError(f"{policy}: unknown option(s) {', '.join(unknown)} (options: {listed})")


def get_float(
    options: Mapping[str, str],
    key: str,
    default: float,
    *,
    min_value: float | None = None,
    max_value: float | None = None,
) -> float:
    raw = options.get(key)
    if raw is None:
        return default
    try:
        value = float(raw)
    except ValueError:
        raise ValueError(f"option {key}={raw!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"option {key}={raw!r} must be finite")
    if min_value is not None and value < min_value:
        raise ValueError(f"option {key}={raw!r} must be at least {min_value:g}")
    if max_value is not None and value > max_value:
        raise ValueError(f"option {key}={raw!r} must be at most {max_value:g}")
    return value


def get_int(options: Mapping[str, str], key: str, default: int, *, min_value: int | None = None) -> int:
    raw = options.get(key)
    if raw is None:
        return default
    try:
        value = int(raw)
    except ValueError:
        raise ValueError(f"option {key}={raw!r} is not an integer") from None
    if min_value is not None and value < min_value:
        raise ValueError(f"option {key}={raw!r} must be at least {min_value}")
    return value


def get_bool(options: Mapping[str, str], key: str, default: bool) -> bool:
    raw = options.get(key)
    if raw is None:
        return default
    if raw.lower() in _TRUE:
        return True
    if raw.lower() in _FALSE:
        return False
    raise ValueError(f"option {key}={raw!r} is not a boolean (true/false)")


def get_choice(options: Mapping[str, str], key: str, default: str, choices: Iterable[str]) -> str:
    allowed = tuple(choices)
    raw = options.get(key)
    if raw is None:
        return default
    if raw not in allowed:
        raise ValueError(f"option {key}={raw!r} is not one of {', '.join(allowed)}")
    return raw
