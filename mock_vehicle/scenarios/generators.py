"""Built-in scenario generators after the paper's §4.1.

Each generator takes a fleet size N and a seed and returns a `Scenario`. The
area is fixed, and the number of tasks grows in proportion to N (the paper's
scaling keeps the load per UAV constant, so task density grows with N). What
binds in each (the constraint each scenario is built to stress):

- `baseline`: ample battery, loose deadlines, calm wind, a pad per vehicle;
- `temporal`: tight deadlines, otherwise as baseline;
- `multi_constraint`: battery fade and partly charged packs, few pads
  (congestion), a strong mean wind with gusts, longer services.

Deadlines are drawn as slack on top of the shortest possible service of the
task (take off at the nearest station, fly straight at cruise in the mean
wind, serve), so every task is feasible in principle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Final

import numpy as np

from mock_vehicle.geo import GeoOrigin
from mock_vehicle.physics.leg import fly_leg
from mock_vehicle.physics.vertical import takeoff
from mock_vehicle.scenarios.model import (
    Area,
    Fleet,
    Origin,
    Scenario,
    Station,
    Task,
    VehicleConfig,
    VehicleSpec,
    Wind,
)

MIN_FLEET_SIZE = 1
MAX_FLEET_SIZE = 100


@dataclass(frozen=True)
class GeneratorProfile:
    description: str
    area_side_m: float
    tasks_per_vehicle: float
    release_window_s: float
    slack_s: tuple[float, float]
    service_s: tuple[float, float]
    wind_speed_m_s: tuple[float, float]
    gust_std_m_s: float
    gust_time_constant_s: float
    state_of_health: tuple[float, float]
    initial_soc: tuple[float, float]
    battery_capacity_wh: float
    extra_stations: int
    vehicles_per_added_station: int
    pads_per_vehicle: float
    charge_power_w: float
    horizon_tail_s: float = 600.0


_BASELINE = GeneratorProfile(
    description="Ample battery, loose deadlines, calm wind, a pad per vehicle.",
    area_side_m=4000.0,
    tasks_per_vehicle=4.0,
    release_window_s=1200.0,
    slack_s=(1200.0, 2400.0),
    service_s=(30.0, 90.0),
    wind_speed_m_s=(0.0, 2.0),
    gust_std_m_s=0.3,
    gust_time_constant_s=20.0,
    state_of_health=(1.0, 1.0),
    initial_soc=(1.0, 1.0),
    battery_capacity_wh=100.0,
    extra_stations=3,
    vehicles_per_added_station=25,
    pads_per_vehicle=1.0,
    charge_power_w=500.0,
)

PROFILES: dict[str, GeneratorProfile] = {
    "baseline": _BASELINE,
    # The baseline world with deadlines that bind.
    "temporal": replace(
        _BASELINE,
        description="Tight deadlines: at most 3 minutes of slack beyond the shortest possible service.",
        slack_s=(0.0, 180.0),
        wind_speed_m_s=(1.0, 3.0),
        gust_std_m_s=0.5,
    ),
    "multi_constraint": GeneratorProfile(
        description=(
            "Battery fade and partly charged packs, few charging pads (congestion), "
            "strong wind with gusts, longer services."
        ),
        area_side_m=4000.0,
        tasks_per_vehicle=5.0,
        release_window_s=1500.0,
        slack_s=(400.0, 1200.0),
        service_s=(60.0, 180.0),
        wind_speed_m_s=(4.0, 7.0),
        gust_std_m_s=1.5,
        gust_time_constant_s=15.0,
        state_of_health=(0.6, 0.9),
        initial_soc=(0.5, 1.0),
        battery_capacity_wh=60.0,
        extra_stations=1,
        vehicles_per_added_station=20,
        pads_per_vehicle=0.2,
        charge_power_w=400.0,
    ),
}


class UnknownScenarioError(KeyError):
    def __init__(self, name: str) -> None:
        super().__init__(name)
        self.name = name

    def __str__(self) -> str:
        return f"unknown scenario {self.name!r}; built-in scenarios: {', '.join(scenario_names())}"


# Generated families beside the paper's profiles, by name: what they are. Their generators
# live in their own modules (imported when first played).
FAMILIES: Final[dict[str, str]] = {
    "evrptw_like": "random E-VRPTW-like instances (landed service, planted routes, calm wind): "
    "the distilled allocator's out-of-distribution training family",
}


def _station_positions(n_extra: int, side_m: float, rng: np.random.Generator) -> list[tuple[float, float]]:
    """The depot in the centre, then extra stations spread on a jittered ring."""
    centre = side_m / 2.0
    positions = [(centre, centre)]
    phase = rng.uniform(0.0, 2.0 * math.pi)
    for k in range(n_extra):
        angle = phase + 2.0 * math.pi * k / max(n_extra, 1) + rng.uniform(-0.3, 0.3)
        radius = side_m * rng.uniform(0.28, 0.4)
        positions.append((centre + radius * math.cos(angle), centre + radius * math.sin(angle)))
    return positions


# PX4 SITL's default home (its PX4_HOME_LAT/LON/ALT): the built-in scenarios put their depot there,
# so scripts written for SITL fly the same short legs against the mock.
SITL_HOME: Final = GeoOrigin(47.397742, 8.545594, 488.0)


def _origin_for_depot(depot_east_m: float, depot_north_m: float, home: GeoOrigin = SITL_HOME) -> Origin:
    """The ENU origin (the area's south-west corner) that puts the depot exactly on `home`."""
    lat = home.lat_deg
    for _ in range(5):  # the metres per degree depend on the origin's own latitude: converge on it
        lat = home.lat_deg - (GeoOrigin(lat, home.lon_deg).to_geodetic(0.0, depot_north_m)[0] - lat)
    lon = home.lon_deg - (GeoOrigin(lat, home.lon_deg).to_geodetic(depot_east_m, 0.0)[1] - home.lon_deg)
    return Origin(lat_deg=round(lat, 9), lon_deg=round(lon, 9), alt_m=home.alt_m)


def _spread_pads(total: int, n_stations: int) -> list[int]:
    base, extra = divmod(total, n_stations)
    return [max(1, base + (1 if i < extra else 0)) for i in range(n_stations)]


def generate(name: str, n_vehicles: int, seed: int) -> Scenario:
    """Build the built-in scenario `name` (a profile or a family, `scenario_names()`) for a
    fleet of `n_vehicles`, deterministically from `seed`."""
    if name not in PROFILES and name not in FAMILIES:
        raise UnknownScenarioError(name)
    if not MIN_FLEET_SIZE <= n_vehicles <= MAX_FLEET_SIZE:
        raise ValueError(f"fleet size must be in [{MIN_FLEET_SIZE}, {MAX_FLEET_SIZE}], got {n_vehicles}")
    if name in FAMILIES:
        from mock_vehicle.scenarios.evrptw_like import generate_evrptw_like

        return generate_evrptw_like(n_vehicles, seed)
    prof = PROFILES[name]
    rng = np.random.default_rng([seed, n_vehicles, sorted(PROFILES).index(name)])
    spec = VehicleSpec(battery_capacity_wh=prof.battery_capacity_wh)
    # One generator drawn from in this order: stations, wind, vehicles, tasks.
    stations = _stations(prof, n_vehicles, rng)
    wind = _wind(prof, rng)
    depot = stations[0]
    vehicles = _vehicles(prof, n_vehicles, depot, rng)
    tasks = _tasks(prof, n_vehicles, spec, stations, wind, rng)
    horizon = max(t.deadline_s for t in tasks) + prof.horizon_tail_s if tasks else prof.horizon_tail_s
    side = prof.area_side_m
    return Scenario(
        name=name,
        description=prof.description,
        seed=seed,
        origin=_origin_for_depot(depot.east_m, depot.north_m),
        area=Area(width_m=side, height_m=side),
        fleet=Fleet(spec=spec, vehicles=vehicles),
        stations=stations,
        wind=wind,
        tasks=tasks,
        horizon_s=round(horizon, 1),
    )


def _stations(prof: GeneratorProfile, n_vehicles: int, rng: np.random.Generator) -> list[Station]:
    """The depot and the added stations, the pads spread over them."""
    n_extra = prof.extra_stations + n_vehicles // prof.vehicles_per_added_station
    station_xy = _station_positions(n_extra, prof.area_side_m, rng)
    pads = _spread_pads(max(len(station_xy), math.ceil(prof.pads_per_vehicle * n_vehicles)), len(station_xy))
    return [
        Station(
            id="depot" if i == 0 else f"st{i}",
            east_m=round(x, 1),
            north_m=round(y, 1),
            pads=pads[i],
            charge_power_w=prof.charge_power_w,
        )
        for i, (x, y) in enumerate(station_xy)
    ]


def _wind(prof: GeneratorProfile, rng: np.random.Generator) -> Wind:
    wind_speed = rng.uniform(*prof.wind_speed_m_s)
    wind_dir = rng.uniform(0.0, 2.0 * math.pi)
    return Wind(
        mean_east_m_s=round(wind_speed * math.cos(wind_dir), 3),
        mean_north_m_s=round(wind_speed * math.sin(wind_dir), 3),
        gust_std_m_s=prof.gust_std_m_s,
        gust_time_constant_s=prof.gust_time_constant_s,
    )


def _vehicles(
    prof: GeneratorProfile, n_vehicles: int, depot: Station, rng: np.random.Generator
) -> list[VehicleConfig]:
    return [
        VehicleConfig(
            id=f"uav{i}",
            east_m=depot.east_m,
            north_m=depot.north_m,
            soc=round(float(rng.uniform(*prof.initial_soc)), 3),
            state_of_health=round(float(rng.uniform(*prof.state_of_health)), 3),
        )
        for i in range(n_vehicles)
    ]


def _tasks(
    prof: GeneratorProfile,
    n_vehicles: int,
    spec: VehicleSpec,
    stations: list[Station],
    wind: Wind,
    rng: np.random.Generator,
) -> list[Task]:
    """The tasks, each deadline a drawn slack past the shortest possible service (module
    docstring)."""
    side = prof.area_side_m
    n_tasks = round(prof.tasks_per_vehicle * n_vehicles)
    margin = 0.05 * side
    xs = rng.uniform(margin, side - margin, n_tasks)
    ys = rng.uniform(margin, side - margin, n_tasks)
    releases = np.sort(rng.uniform(0.0, prof.release_window_s, n_tasks))
    services = rng.uniform(*prof.service_s, n_tasks)
    slacks = rng.uniform(*prof.slack_s, n_tasks)
    priorities = rng.choice([1, 2, 3], size=n_tasks, p=[0.6, 0.3, 0.1])
    climb = takeoff(spec.cruise_alt_m, spec.climb_rate_m_s, spec.rotorcraft).duration_s
    wind_vec = (wind.mean_east_m_s, wind.mean_north_m_s)
    tasks = []
    for j in range(n_tasks):
        trips = [
            fly_leg(
                (s.east_m, s.north_m),
                (xs[j], ys[j]),
                spec.cruise_airspeed_m_s,
                wind_vec,
                spec.rotorcraft,
            )
            for s in stations
        ]
        shortest = min((t.duration_s for t in trips if t.feasible), default=side / spec.cruise_airspeed_m_s)
        release = round(float(releases[j]), 1)
        service = round(float(services[j]), 1)
        deadline = round(release + climb + shortest + service + float(slacks[j]), 1)
        tasks.append(
            Task(
                id=f"t{j:03d}",
                east_m=round(float(xs[j]), 1),
                north_m=round(float(ys[j]), 1),
                alt_m=spec.cruise_alt_m,
                release_s=release,
                deadline_s=deadline,
                service_s=service,
                priority=int(priorities[j]),
            )
        )
    return tasks


def builtin_scenario_names() -> list[str]:
    """The paper's profiles (baseline, temporal, multi_constraint)."""
    return sorted(PROFILES)


def scenario_names() -> list[str]:
    """Every name `generate` builds: the paper's profiles, then the generated families."""
    return [*sorted(PROFILES), *sorted(FAMILIES)]
