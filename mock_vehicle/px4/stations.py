"""Charging pads shared by the mock vehicles of one process: first come, first served."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

from mock_vehicle.physics.charging import ChargerParams
from mock_vehicle.scenarios.model import Station

# A landed vehicle this close to a station is on it (m).
STATION_RADIUS_M = 5.0


@dataclass
class PadStation:
    spec: Station
    charging: set[int] = field(default_factory=set)  # system ids on a pad
    queue: deque[int] = field(default_factory=deque)

    @property
    def charger(self) -> ChargerParams:
        return self.spec.charger


class StationRegistry:
    def __init__(self, stations: list[Station]) -> None:
        self.stations = [PadStation(s) for s in stations]

    def station_at(self, east_m: float, north_m: float) -> PadStation | None:
        for st in self.stations:
            if math.hypot(st.spec.east_m - east_m, st.spec.north_m - north_m) <= STATION_RADIUS_M:
                return st
        return None

    def request_pad(self, st: PadStation, vehicle: int) -> bool:
        """True when `vehicle` is (now) on a pad; otherwise it waits in the queue."""
        if vehicle in st.charging:
            return True
        if vehicle not in st.queue:
            st.queue.append(vehicle)
        while st.queue and len(st.charging) < st.spec.pads:
            st.charging.add(st.queue.popleft())
        return vehicle in st.charging

    def leave(self, vehicle: int) -> None:
        for st in self.stations:
            st.charging.discard(vehicle)
            if vehicle in st.queue:
                st.queue.remove(vehicle)
