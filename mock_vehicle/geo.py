"""Local ENU metres <-> WGS84 geodetic, the one conversion between the world and MAVLink.

A local tangent plane at the origin, with the WGS84 meridian and prime-vertical
radii of curvature there: exact enough (millimetres) over the few kilometres
of an operating area, and cheap. MAVLink integers are degE7 and millimetres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
_E2 = WGS84_F * (2.0 - WGS84_F)


@dataclass(frozen=True)
class GeoOrigin:
    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0

    @property
    def _radii_m(self) -> tuple[float, float]:
        """(meridian, prime vertical × cos lat) radii: metres per radian north and east."""
        phi = math.radians(self.lat_deg)
        s = math.sin(phi)
        w = math.sqrt(1.0 - _E2 * s * s)
        meridian = WGS84_A_M * (1.0 - _E2) / (w * w * w)
        prime = WGS84_A_M / w
        return meridian, prime * math.cos(phi)

    def to_geodetic(self, east_m: float, north_m: float, up_m: float = 0.0) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_m AMSL) of a local point."""
        r_n, r_e = self._radii_m
        return (
            self.lat_deg + math.degrees(north_m / r_n),
            self.lon_deg + math.degrees(east_m / r_e),
            self.alt_m + up_m,
        )

    def to_local(
        self, lat_deg: float, lon_deg: float, alt_m: float | None = None
    ) -> tuple[float, float, float]:
        """(east_m, north_m, up_m) of a geodetic point; up is 0 when alt is not given."""
        r_n, r_e = self._radii_m
        east = math.radians(lon_deg - self.lon_deg) * r_e
        north = math.radians(lat_deg - self.lat_deg) * r_n
        up = 0.0 if alt_m is None else alt_m - self.alt_m
        return east, north, up


def deg_to_e7(deg: float) -> int:
    return int(round(deg * 1e7))


def e7_to_deg(value: int) -> float:
    return value / 1e7
