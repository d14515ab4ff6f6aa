"""What `uavsched demo` is asked to run, and the checks that turn bad input into one line.

Light on purpose (no asyncio, rich, matplotlib or daemon imports): the CLI imports it at
start-up for its defaults, whatever command it runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Final
from urllib.parse import urlsplit

DEFAULT_SCENARIO: Final = "multi_constraint"
DEFAULT_N: Final = 5
DEFAULT_SEED: Final = 0
# Mission seconds per wall second. The default episode (multi_constraint, N=5, seed 0) lasts
# about 2000 mission seconds, so at 100× it is done in about 25 s of wall time (docs/demo.md has
# the measurement). Faster is possible, but the mock's telemetry (PX4's rates in mission time)
# then meets its per-link budget of wall frames, and each report covers more mission time; at
# 100× battery and position still come about every 2 mission seconds (docs/mock-vehicle.md).
DEFAULT_SPEEDUP: Final = 100.0
# Without --out, each run writes into a new folder under this one (ignored by git): a demo never
# replaces what an earlier run, the docs' pictures or a report hold.
DEFAULT_OUT: Final = Path("demo-out")
MIN_SPEEDUP: Final = 1.0
MAX_SPEEDUP: Final = 500.0
# One process runs every mock vehicle, the daemon and the view; beyond this the mock's physics
# loops (up to 500 Hz each at high speedups) start to crowd a 2-core machine.
MAX_DEMO_FLEET: Final = 30
MIN_DEMO_FLEET: Final = 1


class DemoError(RuntimeError):
    """The demo could not run to its end (something failed while it ran); exit status 1."""


class DemoInputError(DemoError, ValueError):
    """Bad input: an unknown scenario or policy, N or the speedup out of range, an unusable
    `--mqtt` or output directory. One line; the CLI exits with status 2."""


@dataclass(frozen=True)
class DemoOptions:
    """The options of `uavsched demo`; `policy=None` means `policies.registry.DEFAULT_POLICY`,
    read when the demo starts; `mqtt_url=None` means an embedded broker on a free port;
    `live=None` means the live view when the console is a terminal, log lines otherwise."""

    scenario: str = DEFAULT_SCENARIO
    n: int = DEFAULT_N
    seed: int = DEFAULT_SEED
    speedup: float = DEFAULT_SPEEDUP
    policy: str | None = None
    mqtt_url: str | None = None
    out_dir: Path = field(default_factory=lambda: new_out_dir())
    """Where the outputs go; by default a new folder under `DEFAULT_OUT` (`new_out_dir`)."""
    live: bool | None = None
    attach_timeout_s: float = 20.0
    """How long the vehicles have to show up on MAVLink (wall seconds)."""

    def check(self) -> None:
        """`DemoInputError` for what can be told wrong without running anything."""
        from mock_vehicle.scenarios import PROFILES

        if self.scenario not in PROFILES:
            raise DemoInputError(
                f"unknown scenario {self.scenario!r}; built-in scenarios: {', '.join(sorted(PROFILES))}"
            )
        if not MIN_DEMO_FLEET <= self.n <= MAX_DEMO_FLEET:
            raise DemoInputError(
                f"--n must be in [{MIN_DEMO_FLEET}, {MAX_DEMO_FLEET}] for the demo (one process flies "
                f"every vehicle), got {self.n}"
            )
        if not (math.isfinite(self.speedup) and MIN_SPEEDUP <= self.speedup <= MAX_SPEEDUP):
            raise DemoInputError(
                f"--speedup must be in [{MIN_SPEEDUP:g}, {MAX_SPEEDUP:g}], got {self.speedup:g}"
            )
        if self.mqtt_url is not None:
            mqtt_host_port(self.mqtt_url)
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise DemoInputError(f"--out {self.out_dir}: exists and is not a directory")


def new_out_dir(parent: Path = DEFAULT_OUT, now: datetime | None = None) -> Path:
    """A folder under `parent` that does not exist yet: `run-YYYYMMDD-HHMMSS` (local time), with
    `-2`, `-3`, … when a run of the same second has it. Only named here; the run creates it."""
    stamp = (now or datetime.now()).strftime("run-%Y%m%d-%H%M%S")
    candidate = parent / stamp
    k = 2
    while candidate.exists():
        candidate = parent / f"{stamp}-{k}"
        k += 1
    return candidate


def mqtt_host_port(url: str) -> tuple[str, int]:
    """(host, port) of an `mqtt://HOST[:PORT]` URL, or `DemoInputError`. TLS and credentials are
    the daemon's business (`uavsched run --config`); the demo talks to a plain local broker."""
    expected = "expected mqtt://HOST[:PORT]"
    parts = urlsplit(url)
    if parts.scheme != "mqtt":
        raise DemoInputError(f"--mqtt {url!r}: {expected} (the demo does not do TLS)")
    if parts.username is not None or parts.password is not None:
        raise DemoInputError(f"--mqtt {url!r}: the demo connects anonymously; no credentials in the URL")
    try:
        port = parts.port or 1883
    except ValueError:
        raise DemoInputError(f"--mqtt {url!r}: bad port; {expected}") from None
    if not parts.hostname or parts.path not in ("", "/") or parts.query or parts.fragment:
        raise DemoInputError(f"--mqtt {url!r}: {expected}")
    return parts.hostname, port
