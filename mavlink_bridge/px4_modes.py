"""PX4 flight modes as MAVLink custom modes: custom_mode = main << 16 | sub << 24."""

from __future__ import annotations

from enum import Enum


class Px4Mode(Enum):
    """(main mode, sub mode) of PX4's commander."""

    _value_: tuple[int, int]

    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    TAKEOFF = (4, 2)
    HOLD = (4, 3)  # AUTO.LOITER
    MISSION = (4, 4)
    RTL = (4, 5)
    LAND = (4, 6)
    OFFBOARD = (6, 0)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return (main << 16) | (sub << 24)

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> Px4Mode | None:
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        return cls.from_main_sub(main, sub)

    @classmethod
    def from_main_sub(cls, main: int, sub: int) -> Px4Mode | None:
        for mode in cls:
            if mode.value == (main, sub):
                return mode
        if main == 4 and sub == 0:
            return cls.HOLD  # AUTO with no sub mode: PX4 treats it as loiter
        return None

    @property
    def is_auto(self) -> bool:
        return self.value[0] == 4

    @property
    def label(self) -> str:
        return {
            Px4Mode.TAKEOFF: "AUTO.TAKEOFF",
            Px4Mode.HOLD: "AUTO.LOITER",
            Px4Mode.MISSION: "AUTO.MISSION",
            Px4Mode.RTL: "AUTO.RTL",
            Px4Mode.LAND: "AUTO.LAND",
        }.get(self, self.name)


def parse_px4_mode(name: str) -> Px4Mode:
    """A PX4 mode from its name: `AUTO.MISSION`, `MISSION`, `hold`, `AUTO.LOITER`, `RTL`…"""
    key = name.strip().upper().replace("-", "_")
    aliases = {
        "LOITER": "HOLD",
        "AUTO.LOITER": "HOLD",
        "POSITION": "POSCTL",
        "ALTITUDE": "ALTCTL",
        "RETURN": "RTL",
    }
    key = aliases.get(key, key)
    if key.startswith("AUTO."):
        key = aliases.get(key, key[5:])
    try:
        return Px4Mode[key]
    except KeyError:
        known = ", ".join(m.label for m in Px4Mode)
        raise ValueError(f"unknown PX4 mode {name!r}; known: {known}") from None
