"""PX4's gyro calibration as a ground station sees it (MAV_CMD_PREFLIGHT_CALIBRATION p1 = 1).

PX4's commander ACKs the command ACCEPTED, then its worker reports over STATUSTEXT in the
"[cal]" protocol QGroundControl and MAVSDK's calibration plugin parse: "[cal] calibration
started: 2 gyro", "[cal] progress <N>" every 10 %, and "[cal] calibration done: gyro" (or
"[cal] calibration cancelled" on a PREFLIGHT_CALIBRATION with all parameters 0). The mock's
gyros read 0 on the ground, so the calibration always succeeds; it takes
`GYRO_SAMPLING_S` of the vehicle's time, about what PX4 needs for its 250 samples.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final

GYRO_SAMPLING_S: Final = 1.0
PROGRESS_STEP_PERCENT: Final = 10
STARTED_TEXT: Final = "[cal] calibration started: 2 gyro"  # 2: the protocol version
DONE_TEXT: Final = "[cal] calibration done: gyro"
CANCELLED_TEXT: Final = "[cal] calibration cancelled"


def progress_text(percent: int) -> str:
    return f"[cal] progress <{percent}>"


@dataclass
class GyroCalibration:
    """One gyro calibration under way, started at `started_s` of the vehicle's time."""

    started_s: float
    _next_percent: int = field(default=0, init=False)

    def advance(self, now_s: float) -> tuple[list[str], bool]:
        """The STATUSTEXTs due by `now_s`, and whether the calibration is done."""
        done_percent = min(100, int((now_s - self.started_s) / GYRO_SAMPLING_S * 100))
        texts: list[str] = []
        while self._next_percent <= done_percent:
            texts.append(progress_text(self._next_percent))
            self._next_percent += PROGRESS_STEP_PERCENT
        finished = done_percent >= 100
        if finished:
            texts.append(DONE_TEXT)
        return texts, finished
