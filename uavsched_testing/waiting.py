"""The one timeout helper of the kit: wait until a condition holds, or fail saying what was awaited."""

from __future__ import annotations

import asyncio
from collections.abc import Callable


class WaitTimeout(TimeoutError):  # noqa: N818 - like asyncio.TimeoutError, a condition
    """A condition a test waited for did not come true in time."""


async def wait_until(
    predicate: Callable[[], object],
    timeout_s: float,
    *,
    every_s: float = 0.05,
    what: str | None = None,
    detail: Callable[[], object] | None = None,
) -> None:
    """Return as soon as `predicate()` is truthy (checked at once, then every `every_s`).

    Raises `WaitTimeout` after `timeout_s` wall seconds, naming `what` (default: the
    predicate) and, when given, `detail()` at that moment (what the state was instead).
    """
    if timeout_s <= 0 or every_s <= 0:
        raise ValueError("timeout_s and every_s must be > 0")
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not predicate():
        if loop.time() >= deadline:
            name = what or getattr(predicate, "__qualname__", repr(predicate))
            extra = f"; {detail()}" if detail is not None else ""
            raise WaitTimeout(f"{name}: not true within {timeout_s:g} s{extra}")
        await asyncio.sleep(min(every_s, max(0.0, deadline - loop.time())))
