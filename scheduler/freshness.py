"""How old the daemon's readings are, what it does with an old one, and the charge between two.

A `VehicleState` field is only as good as the moment it was reported: the bridge stamps
each group of fields with its receive time (`position_at_s`, `battery_at_s`, `landed_at_s`,
`mission_at_s`, `heartbeat_at_s`, monotonic). Ages here are in **mission seconds**
(wall seconds × the time scale): what matters is how far the vehicle may have flown, and
how much charge it may have used, since the reading, and both run on the vehicles' clock.

The rules (docs/daemon.md, "Readings and their age"):
- a vehicle is dispatchable only while its battery reading is at most
  `battery_max_age_s` old and its position at most `position_max_age_s` old (a reading
  never received counts as infinitely old) — and, whatever the time scale, for at least
  `min_wall_s` wall seconds (at 100× a busy machine's pause must not read as silence);
- between two battery reports the charge is estimated: the last reported charge less the
  chemical energy drawn since, at the power the vehicle last reported (terminal voltage ×
  current, through the pack's discharge efficiency), or the hover power of its type when
  it reported none; on the ground disarmed nothing is drawn. The policy and the supervisor
  read this estimate, never the raw figure;
- a vehicle in the air whose battery has been silent longer than `battery_max_age_s` is
  sent by the supervisor to the nearest station (its task released): its charge can no
  longer be told, and the way home is the one flight that stays safe whatever it is
  (supervisor.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mavlink_bridge as mb
from mock_vehicle.physics.battery import BatteryParams, battery_drain_rate_w
from mock_vehicle.physics.leg import J_PER_WH


@dataclass(frozen=True)
class FreshnessRules:
    """How old (mission seconds) a reading may be before the vehicle is not dispatchable."""

    battery_max_age_s: float
    position_max_age_s: float
    # And at least this many wall seconds: at a time scale of 100, 30 mission seconds are 0.3
    # wall seconds, and a busy machine's pause (or a quick reboot) must not read as silence.
    min_wall_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("battery_max_age_s", "position_max_age_s", "min_wall_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"FreshnessRules.{name} must be > 0, got {getattr(self, name)}")


def age_s(reported_at_s: float, now_mono_s: float, time_scale: float) -> float:
    """Mission seconds since a reading stamped `reported_at_s` (monotonic); inf if never."""
    if math.isnan(reported_at_s):
        return math.inf
    return max(0.0, now_mono_s - reported_at_s) * time_scale


def too_old(
    reported_at_s: float, now_mono_s: float, time_scale: float, bound_s: float, rules: FreshnessRules
) -> bool:
    """A reading older than `bound_s` mission seconds and `rules.min_wall_s` wall seconds."""
    if math.isnan(reported_at_s):
        return True
    wall_s = now_mono_s - reported_at_s
    return wall_s * time_scale > bound_s and wall_s > rules.min_wall_s


def battery_stale(
    state: mb.VehicleState, now_mono_s: float, time_scale: float, rules: FreshnessRules
) -> bool:
    return too_old(state.battery_at_s, now_mono_s, time_scale, rules.battery_max_age_s, rules)


def stale_reason(
    state: mb.VehicleState, now_mono_s: float, time_scale: float, rules: FreshnessRules
) -> str | None:
    """Why this vehicle's readings are too old to plan on, or None when they are fresh."""
    if battery_stale(state, now_mono_s, time_scale, rules):
        battery = age_s(state.battery_at_s, now_mono_s, time_scale)
        return _too_old("battery", battery, rules.battery_max_age_s)
    if too_old(state.position_at_s, now_mono_s, time_scale, rules.position_max_age_s, rules):
        position = age_s(state.position_at_s, now_mono_s, time_scale)
        return _too_old("position", position, rules.position_max_age_s)
    return None


def _too_old(what: str, age: float, bound: float) -> str:
    if math.isinf(age):
        return f"no {what} reading yet"
    return f"{what} reading {age:.0f} s old (more than {bound:g} s)"


def estimated_soc(
    state: mb.VehicleState,
    now_mono_s: float,
    time_scale: float,
    *,
    capacity_wh: float,
    battery: BatteryParams,
    hover_drain_w: float,
) -> float:
    """The state of charge (0–1) now: the last report less what was drawn since (NaN when
    none was reported). Never above the report: a charging vehicle is taken at its word
    until the next one."""
    reported_pct = state.battery_remaining_pct
    if math.isnan(reported_pct):
        return math.nan
    soc = reported_pct / 100.0
    elapsed_s = age_s(state.battery_at_s, now_mono_s, time_scale)
    if not math.isfinite(elapsed_s) or elapsed_s <= 0.0 or not (state.in_air or state.armed):
        return soc
    drain_w = _drain_w(state, battery, hover_drain_w)
    return max(0.0, soc - drain_w * elapsed_s / (capacity_wh * J_PER_WH))


def _drain_w(state: mb.VehicleState, battery: BatteryParams, hover_drain_w: float) -> float:
    """Chemical power drawn, from the last reported load; hover power when none was reported.
    At least hover power in the air: a report taken on the ground before take-off (a few
    watts) must not make a flight look free."""
    volts, amps = state.battery_voltage_v, state.battery_current_a
    if math.isnan(volts) or math.isnan(amps) or amps <= 0.0:
        return hover_drain_w if state.in_air else 0.0
    drawn_w = float(battery_drain_rate_w(volts * amps, battery))
    return max(drawn_w, hover_drain_w) if state.in_air else drawn_w
