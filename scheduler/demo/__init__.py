"""`uavsched demo`: the whole product on one machine — broker, mock vehicles over MAVLink, the
daemon, a task feeder over MQTT — shown live, then measured and drawn (docs/demo.md).

Modules, one concept each: `options` (what to run, input checks), `runner` (orchestration),
`fleet` (the vehicles' thread), `feeder` (tasks over MQTT), `clock` (episode time),
`recorder` (what was seen), `live_view` (the terminal), `results` (metrics), `plots` (PNGs).

Importing this package is cheap (the CLI does it at start-up); `run_demo` and
`run_demo_blocking` load the rest when called.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from scheduler.demo.options import (
    DEFAULT_N,
    DEFAULT_OUT,
    DEFAULT_SCENARIO,
    DEFAULT_SEED,
    DEFAULT_SPEEDUP,
    MAX_DEMO_FLEET,
    MIN_DEMO_FLEET,
    DemoError,
    DemoInputError,
    DemoOptions,
    new_out_dir,
)

if TYPE_CHECKING:
    import asyncio

    from rich.console import Console

    from scheduler.demo.runner import DemoResult

__all__ = [
    "DEFAULT_N",
    "DEFAULT_OUT",
    "DEFAULT_SCENARIO",
    "DEFAULT_SEED",
    "DEFAULT_SPEEDUP",
    "MAX_DEMO_FLEET",
    "MIN_DEMO_FLEET",
    "DemoError",
    "DemoInputError",
    "DemoOptions",
    "new_out_dir",
    "run_demo",
    "run_demo_blocking",
]


async def run_demo(
    options: DemoOptions, *, console: Console | None = None, stop: asyncio.Event | None = None
) -> DemoResult:
    """See `scheduler.demo.runner.run_demo`."""
    from scheduler.demo import runner

    return await runner.run_demo(options, console=console, stop=stop)


def run_demo_blocking(options: DemoOptions, console: Console | None = None) -> DemoResult:
    """See `scheduler.demo.runner.run_demo_blocking`."""
    from scheduler.demo import runner

    return runner.run_demo_blocking(options, console)


def __getattr__(name: str) -> Any:  # DemoResult without importing the runner up front
    if name == "DemoResult":
        from scheduler.demo.runner import DemoResult

        return DemoResult
    raise AttributeError(name)
