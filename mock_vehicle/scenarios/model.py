"""The scenario data model: everything an episode needs, as validated data.

A scenario is pure data (pydantic, frozen): it round-trips through YAML and
JSON exactly and is validated on load, so a bad file names the field at fault.
Positions are local ENU metres around `origin`.
"""

from __future__ import annotations

from functools import cached_property
from typing import Annotated, Literal, Self

from pydantic import BaseModel, ConfigDict, Field, model_validator

from mock_vehicle.physics.battery import BatteryParams
from mock_vehicle.physics.charging import DEFAULT_CV_KNEE_SOC, ChargerParams
from mock_vehicle.physics.power import RotorcraftParams
from mock_vehicle.physics.wind import WindParams

PositiveFloat = Annotated[float, Field(gt=0.0)]
NonNegFloat = Annotated[float, Field(ge=0.0)]
Fraction = Annotated[float, Field(ge=0.0, le=1.0)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Origin(_Model):
    """Geodetic origin of the local ENU frame (WGS84)."""

    lat_deg: Annotated[float, Field(ge=-90.0, le=90.0)] = 47.397742
    lon_deg: Annotated[float, Field(ge=-180.0, le=180.0)] = 8.545594
    alt_m: float = 488.0


class Area(_Model):
    """Operating area: a rectangle [0, width] × [0, height] in ENU metres."""

    width_m: PositiveFloat
    height_m: PositiveFloat

    def contains(self, east_m: float, north_m: float) -> bool:
        return 0.0 <= east_m <= self.width_m and 0.0 <= north_m <= self.height_m


class AirframeSpec(_Model):
    """Rotor and airframe parameters of the power model (Zeng et al. 2019, Table I)."""

    weight_n: PositiveFloat = 20.0
    air_density_kg_m3: PositiveFloat = 1.225
    rotor_radius_m: PositiveFloat = 0.4
    rotor_disc_area_m2: PositiveFloat = 0.503
    blade_angular_velocity_rad_s: PositiveFloat = 300.0
    rotor_solidity: PositiveFloat = 0.05
    fuselage_drag_ratio: PositiveFloat = 0.6
    induced_power_correction: NonNegFloat = 0.1
    profile_drag_coefficient: PositiveFloat = 0.012

    def to_params(self) -> RotorcraftParams:
        return RotorcraftParams(**self.model_dump())


class VehicleSpec(_Model):
    """Performance of one vehicle type. Speeds are airspeeds."""

    airframe: AirframeSpec = AirframeSpec()
    battery_capacity_wh: PositiveFloat = 80.0
    battery_cells_in_series: Annotated[int, Field(ge=1, le=14)] = 4
    battery_internal_resistance_ohm: PositiveFloat = 0.05
    cruise_airspeed_m_s: PositiveFloat = 15.0
    max_airspeed_m_s: PositiveFloat = 23.0
    cruise_alt_m: PositiveFloat = 30.0
    climb_rate_m_s: PositiveFloat = 1.5
    descent_rate_m_s: PositiveFloat = 1.0

    @model_validator(mode="after")
    def _speeds_ordered(self) -> Self:
        if self.cruise_airspeed_m_s > self.max_airspeed_m_s:
            raise ValueError("cruise_airspeed_m_s must not exceed max_airspeed_m_s")
        return self

    @cached_property
    def rotorcraft(self) -> RotorcraftParams:
        return self.airframe.to_params()

    @cached_property
    def battery(self) -> BatteryParams:
        return BatteryParams(
            capacity_wh=self.battery_capacity_wh,
            cells_in_series=self.battery_cells_in_series,
            internal_resistance_ohm=self.battery_internal_resistance_ohm,
        )


class VehicleConfig(_Model):
    id: Annotated[str, Field(min_length=1)]
    east_m: float
    north_m: float
    soc: Annotated[float, Field(gt=0.0, le=1.0)] = 1.0
    state_of_health: Annotated[float, Field(gt=0.0, le=1.0)] = 1.0


class Fleet(_Model):
    spec: VehicleSpec = VehicleSpec()
    vehicles: Annotated[list[VehicleConfig], Field(min_length=1)]


class Station(_Model):
    """A charging station: pads that charge at `charge_power_w`, or swap packs in `swap_time_s`."""

    id: Annotated[str, Field(min_length=1)]
    east_m: float
    north_m: float
    pads: Annotated[int, Field(ge=1)] = 1
    charge_power_w: PositiveFloat = 400.0
    swap_time_s: PositiveFloat | None = None
    cv_knee_soc: Annotated[float, Field(gt=0.0, lt=1.0)] = DEFAULT_CV_KNEE_SOC

    @cached_property
    def charger(self) -> ChargerParams:
        return ChargerParams(self.charge_power_w, self.swap_time_s, self.cv_knee_soc)


class Wind(_Model):
    mean_east_m_s: float = 0.0
    mean_north_m_s: float = 0.0
    gust_std_m_s: NonNegFloat = 0.0
    gust_time_constant_s: PositiveFloat = 20.0

    @cached_property
    def params(self) -> WindParams:
        return WindParams(**self.model_dump())


ServiceMode = Literal["hover", "landed"]


class Task(_Model):
    """A place to serve for `service_s`, released at `release_s`; done if service ends by `deadline_s`.

    `service_mode` "hover" serves hovering at `alt_m`; "landed" lands on the spot, serves with
    the motors idle (no propulsion power) and leaves with a fresh take-off.
    """

    id: Annotated[str, Field(min_length=1)]
    east_m: float
    north_m: float
    alt_m: PositiveFloat = 30.0
    release_s: NonNegFloat
    deadline_s: NonNegFloat
    service_s: NonNegFloat
    priority: Annotated[int, Field(ge=1, le=5)] = 1
    service_mode: ServiceMode = "hover"

    @model_validator(mode="after")
    def _window(self) -> Self:
        if self.deadline_s < self.release_s + self.service_s:
            raise ValueError(
                f"deadline_s ({self.deadline_s}) is before release_s + service_s "
                f"({self.release_s + self.service_s}): the task can never be done"
            )
        return self


class Scenario(_Model):
    name: Annotated[str, Field(min_length=1)]
    description: str = ""
    seed: int | None = None
    origin: Origin = Origin()
    area: Area
    fleet: Fleet
    stations: Annotated[list[Station], Field(min_length=1)]
    wind: Wind = Wind()
    tasks: list[Task]
    horizon_s: PositiveFloat

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        for kind, ids in (
            ("vehicle", [v.id for v in self.fleet.vehicles]),
            ("station", [s.id for s in self.stations]),
            ("task", [t.id for t in self.tasks]),
        ):
            seen: set[str] = set()
            for i in ids:
                if i in seen:
                    raise ValueError(f"duplicate {kind} id {i!r}")
                seen.add(i)
        for label, items in (
            ("vehicle", self.fleet.vehicles),
            ("station", self.stations),
            ("task", self.tasks),
        ):
            for item in items:
                if not self.area.contains(item.east_m, item.north_m):
                    raise ValueError(
                        f"{label} {item.id!r} at ({item.east_m}, {item.north_m}) m lies outside the area "
                        f"{self.area.width_m} × {self.area.height_m} m"
                    )
        return self

    @property
    def n_vehicles(self) -> int:
        return len(self.fleet.vehicles)
