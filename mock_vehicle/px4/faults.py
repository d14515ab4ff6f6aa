"""Faults on demand, per vehicle: what the bridge's and the daemon's reliability tests need.

Windows and times are in simulated seconds since the vehicle started (like
every duration of the mock); `latency_s` is wall-clock, since it models the
radio link. A `FaultConfig` is validated data (config files, the CLI); the
vehicle keeps a mutable `FaultState` that tests can poke while it runs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

Window = tuple[float, float]


class FaultConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    packet_loss: Annotated[float, Field(ge=0.0, le=1.0, description="drop probability, each way")] = 0.0
    latency_s: Annotated[float, Field(ge=0.0, le=10.0, description="added one-way delay (wall s)")] = 0.0
    link_down: list[Window] = Field(default_factory=list, description="(start_s, end_s) with no traffic")
    deny_next_commands: Annotated[int, Field(ge=0)] = 0
    nack_next_uploads: Annotated[int, Field(ge=0)] = 0
    nack_code: Annotated[int, Field(ge=1, le=15, description="MAV_MISSION_RESULT for NACKed uploads")] = 1
    gps_loss: list[Window] = Field(default_factory=list, description="(start_s, end_s) without a fix")
    battery_sag: list[tuple[float, float]] = Field(
        default_factory=list, description="(at_s, soc_drop): the charge falls by soc_drop at at_s"
    )
    # A hostile or broken vehicle (the daemon must believe only what it sees):
    battery_silent: list[Window] = Field(
        default_factory=list, description="(start_s, end_s) with no SYS_STATUS or BATTERY_STATUS"
    )
    claims_mission_complete: bool = Field(
        False, description="MISSION_CURRENT says complete whenever a mission is loaded, flown or not"
    )
    crawl_m_s: Annotated[
        float | None, Field(gt=0.0, description="ground speed cap (m/s), whatever it is asked")
    ] = None


def _inside(windows: list[Window], t: float) -> bool:
    return any(start <= t < end for start, end in windows)


@dataclass
class FaultState:
    packet_loss: float = 0.0
    latency_s: float = 0.0
    link_down: list[Window] = field(default_factory=list)
    deny_next_commands: int = 0
    nack_next_uploads: int = 0
    nack_code: int = 1
    gps_loss: list[Window] = field(default_factory=list)
    battery_sag: list[tuple[float, float]] = field(default_factory=list)
    battery_silent: list[Window] = field(default_factory=list)
    claims_mission_complete: bool = False
    crawl_m_s: float | None = None
    # counters
    dropped_in: int = 0
    dropped_out: int = 0

    @classmethod
    def from_config(cls, cfg: FaultConfig) -> FaultState:
        return cls(
            packet_loss=cfg.packet_loss,
            latency_s=cfg.latency_s,
            link_down=list(cfg.link_down),
            deny_next_commands=cfg.deny_next_commands,
            nack_next_uploads=cfg.nack_next_uploads,
            nack_code=cfg.nack_code,
            gps_loss=list(cfg.gps_loss),
            battery_sag=sorted(cfg.battery_sag),
            battery_silent=list(cfg.battery_silent),
            claims_mission_complete=cfg.claims_mission_complete,
            crawl_m_s=cfg.crawl_m_s,
        )

    def link_is_down(self, t_s: float) -> bool:
        return _inside(self.link_down, t_s)

    def gps_lost(self, t_s: float) -> bool:
        return _inside(self.gps_loss, t_s)

    def battery_is_silent(self, t_s: float) -> bool:
        return _inside(self.battery_silent, t_s)

    def take_deny(self) -> bool:
        if self.deny_next_commands > 0:
            self.deny_next_commands -= 1
            return True
        return False

    def take_nack(self) -> bool:
        if self.nack_next_uploads > 0:
            self.nack_next_uploads -= 1
            return True
        return False

    def sag_due(self, t_s: float) -> float:
        """Total soc drop of the sags due by t (each applied once)."""
        drop = 0.0
        while self.battery_sag and self.battery_sag[0][0] <= t_s:
            drop += self.battery_sag.pop(0)[1]
        return drop
