"""The flight state of one mock vehicle: the record its telemetry reports and its commands change.

`vehicle.py` (the state machine) owns one `FlightState` and advances it each physics step;
`streams.py` builds the messages from it and `commands.py` reads it to decide, so neither needs
the state machine itself. It is a mutable record, not a frozen one: it is the vehicle's state
as it changes, and copying it each step would cost the physics loop for nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from mock_vehicle.px4.modes import Px4Mode

M = mavlink2


class LandedState:
    """EXTENDED_SYS_STATE's landed_state values the mock reports."""

    ON_GROUND = M.MAV_LANDED_STATE_ON_GROUND
    IN_AIR = M.MAV_LANDED_STATE_IN_AIR
    TAKEOFF = M.MAV_LANDED_STATE_TAKEOFF
    LANDING = M.MAV_LANDED_STATE_LANDING


@dataclass(slots=True)
class FlightState:
    """Where the vehicle is and how it moves (local east/north/up from its origin), its battery,
    its arming, mode and mission progress, and the targets its commands set."""

    east_m: float
    north_m: float
    soc: float
    home: tuple[float, float]  # (east, north): where it booted, until set otherwise
    local_origin: tuple[float, float]  # PX4's EKF origin: where it booted
    speed_m_s: float  # the horizontal speed it flies legs at (MPC_XY_CRUISE, DO_CHANGE_SPEED)
    takeoff_alt_m: float  # where AUTO.TAKEOFF climbs to, above home
    sim_time_s: float = 0.0
    up_m: float = 0.0
    vel_east_m_s: float = 0.0
    vel_north_m_s: float = 0.0
    vel_up_m_s: float = 0.0
    heading_deg: float = 0.0
    power_w: float = 0.0  # electrical power drawn now
    energy_wh: float = 0.0  # drawn since boot
    charge_consumed_mah: float = 0.0  # drawn since boot, at the pack's nominal voltage
    armed: bool = False
    mode: Px4Mode = Px4Mode.HOLD
    landed_state: int = LandedState.ON_GROUND
    crashed: bool = False
    charging: bool = False  # on a station's pad, charging
    battery_level: int = 0  # 0 ok, 1 low, 2 critical, 3 emergency
    hold_target: tuple[float, float, float] | None = None  # (east, north, up) a reposition flies to
    hold_yaw_deg: float | None = None  # the heading to face there (None: the track's)
    mission_seq: int = 0
    mission_state: int = M.MISSION_STATE_NO_MISSION

    @property
    def airborne(self) -> bool:
        return self.landed_state != LandedState.ON_GROUND
