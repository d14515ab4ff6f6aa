"""The slack rule: a leg planned at maximum airspeed flown at cruise when time allows.

The `ortools` baseline (`speed=slack`, its default) and the distilled allocator
(`speed=slack|both`) plan their legs at maximum airspeed, so they take the tasks only a
fast leg reaches, then fly a leg fast only when the time to spare is short: flying it at
cruise instead delays the arrival (and every later visit) by the difference between the
two legs' durations, with the time margin; fast when the slack, less that delay, is under
`fast_slack_s`. `ortools` reads the slack off its route (the tightest visit), the
allocator off the one task it sends.
"""

from __future__ import annotations

import math


def cruise_delay_s(cruise_leg_s: float, fast_leg_s: float, time_margin: float) -> float:
    """What flying a leg at cruise rather than fast adds to the planned arrival (s)."""
    return (cruise_leg_s - fast_leg_s) * time_margin


def flies_fast(slack_s: float, delay_s: float, fast_slack_s: float) -> bool:
    """Whether the slack rule flies the leg fast: when the slack left after the cruise delay
    is under `fast_slack_s`, or when cruise cannot fly the leg at all (an infinite delay)."""
    return not math.isfinite(delay_s) or slack_s - delay_s < fast_slack_s
