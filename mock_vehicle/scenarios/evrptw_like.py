"""Random E-VRPTW-like instances: a training family for the allocator.

The E-VRPTW benchmark (Schneider, Stenger & Goeke 2014; `evrptw.py` imports it) is
held out: nothing trains or tunes on its instances. This module draws instances of the
same *kind* from a seed, in the format's own terms (`EvrptwInstance`, instance units,
v = r = 1), and imports them with the landed service like the benchmark
(`import_evrptw`), so a policy trained on them meets the benchmark's structure — few
vehicles, many customers each, all known at t = 0 or released at their ReadyTime, narrow
or wide windows, service times, recharging stations — without ever seeing its numbers.

What one seed draws (ranges read off the benchmark's groups, not its instances):

- Layout: `c` (customers around 4–10 cluster centres), `r` (uniform in the box) or `rc`
  (each customer one or the other); box side 60–100 units; the depot at the centre (60 %)
  or anywhere in the middle of the box.
- Horizon: `short` (the depot's DueDate 200–1300 units, like the type-1 groups) or `long`
  (900–3500, type 2). Service time 0.8–7.5 % of the horizon; the battery's range 0.6–1.0
  box sides (short) or 1.1–3.6 (long); a full recharge 3–22 % of the horizon.
- Stations: the depot's plus 1–7 (fleets up to 5) or 8–20 (larger), uniform in the box.
- Customers come from *planted routes*: each vehicle of the fleet leaves the depot at 0,
  goes to the nearest of four fresh draws from the layout, serves it, recharges fully at
  the nearest station when the next customer and a station after it are out of reach,
  and stops when three draws in a row cannot be served and still be home by the horizon
  (or at `max_customers` over the fleet). Each customer's window is then drawn around the
  time the planted route starts its service (a share of 25–100 % of the customers get a
  narrow one, 2–30 % of the horizon wide; the rest are open from 0 to the latest start
  that still returns to the depot). So the fleet can serve every customer, as the
  benchmark's best-known fleet can, and a tighter plan may need fewer vehicles.
- Release: all known at t = 0 (`zero`, the static benchmark) or each at its ReadyTime
  (`ready`, the dynamic one), half and half unless given.

Demand is drawn (1–40) and the load capacity C set to the largest planted route's load,
so the importer's battery bound sees a real C; we model no payload. Seeds are explicit:
one `numpy` generator seeded with (seed, fleet, a family tag) draws everything, in the
order above.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final, Literal

import numpy as np

from mock_vehicle.scenarios.evrptw import EvrptwInstance, EvrptwNode, ReleaseMode, import_evrptw
from mock_vehicle.scenarios.model import Scenario

Layout = Literal["c", "r", "rc"]
Horizon = Literal["short", "long"]
LAYOUTS: Final[tuple[Layout, ...]] = ("c", "r", "rc")
HORIZONS: Final[tuple[Horizon, ...]] = ("short", "long")
FAMILY_NAME: Final = "evrptw_like"
# The fleets training draws from (`family_fleet`): the benchmark's small groups fly 1–5
# vehicles and its 100-customer ones 2–18, so the family spans 1–20.
FLEETS: Final[tuple[int, ...]] = (1, 2, 3, 4, 5, 8, 12, 16, 20)
MAX_CUSTOMERS: Final = 100
MAX_PER_VEHICLE: Final = 35
_TAG: Final = 0xE7  # keeps this family's streams apart from the built-in generators'
_DRAWS_PER_STEP: Final = 4
_MISSES_TO_STOP: Final = 3


@dataclass(frozen=True)
class FamilyDraw:
    """What one seed drew for the instance (kept for tests and the training log)."""

    layout: Layout
    horizon: Horizon
    release: ReleaseMode
    box_units: float
    horizon_units: float
    service_units: float
    range_units: float
    full_recharge_units: float
    stations: int
    narrow_share: float


@dataclass(frozen=True)
class FamilyInstance:
    """A drawn instance, what was drawn, and the planted routes (node ids, depot to depot,
    stations where they recharge): one per vehicle, together serving every customer."""

    instance: EvrptwInstance
    draw: FamilyDraw
    routes: tuple[tuple[str, ...], ...]


@dataclass
class _Route:
    """The planted route of one vehicle as it is built: where it is, when, with what left,
    and the nodes visited so far (station indices as "S<i>", customers as "C<i>")."""

    x: float
    y: float
    time: float
    energy: float
    load: float = 0.0
    visits: tuple[str, ...] = ()


def family_fleet(seed: int) -> int:
    """The fleet a training episode of this family flies for `seed` (one of `FLEETS`)."""
    rng = np.random.default_rng([seed, _TAG, 1])
    return int(FLEETS[int(rng.integers(len(FLEETS)))])


def _draw_setting(rng: np.random.Generator, n_vehicles: int, release: ReleaseMode | None) -> FamilyDraw:
    layout = LAYOUTS[int(rng.integers(len(LAYOUTS)))]
    horizon = HORIZONS[int(rng.integers(len(HORIZONS)))]
    drawn_release: ReleaseMode = "zero" if rng.random() < 0.5 else "ready"
    box = float(rng.uniform(60.0, 100.0))
    if horizon == "short":
        h, reach = float(rng.uniform(200.0, 1300.0)), float(rng.uniform(0.6, 1.0))
    else:
        h, reach = float(rng.uniform(900.0, 3500.0)), float(rng.uniform(1.1, 3.6))
    extra = int(rng.integers(1, 8)) if n_vehicles <= 5 else int(rng.integers(8, 21))
    # Rounded as the format prints them, so the planted routes use the instance's own numbers.
    return FamilyDraw(
        layout=layout,
        horizon=horizon,
        release=release if release is not None else drawn_release,
        box_units=box,
        horizon_units=round(h, 1),
        service_units=round(h * float(rng.uniform(0.008, 0.075)), 1),
        range_units=round(box * reach, 2),
        full_recharge_units=h * float(rng.uniform(0.03, 0.22)),
        stations=extra,
        narrow_share=float(rng.choice([0.25, 0.5, 0.75, 1.0])),
    )


class _Layout:
    """Draws customer positions for one instance's layout."""

    def __init__(self, draw: FamilyDraw, rng: np.random.Generator) -> None:
        self.rng, self.box, self.kind = rng, draw.box_units, draw.layout
        k = int(rng.integers(4, 11))
        self.centres = rng.uniform(0.0, self.box, size=(k, 2))
        self.spread = self.box * float(rng.uniform(0.02, 0.06))

    def position(self) -> tuple[float, float]:
        clustered = self.kind == "c" or (self.kind == "rc" and self.rng.random() < 0.5)
        if clustered:
            c = self.centres[int(self.rng.integers(len(self.centres)))]
            p = np.clip(c + self.rng.normal(0.0, self.spread, size=2), 0.0, self.box)
        else:
            p = self.rng.uniform(0.0, self.box, size=2)
        return round(float(p[0]), 1), round(float(p[1]), 1)


def _distance(ax: float, ay: float, bx: float, by: float) -> float:
    return math.hypot(ax - bx, ay - by)


class _Planter:
    """Builds the planted routes and records each customer's planted start of service."""

    def __init__(
        self, draw: FamilyDraw, depot: tuple[float, float], stations: list[tuple[float, float]]
    ) -> None:
        self.draw, self.depot, self.stations = draw, depot, stations

    def nearest_station(self, x: float, y: float) -> tuple[float, float, float]:
        best = min(self.stations, key=lambda s: _distance(x, y, *s))
        return best[0], best[1], _distance(x, y, *best)

    def station_id(self, x: float, y: float) -> str:
        return f"S{self.stations.index((x, y))}"

    def way_home(self, route: _Route) -> tuple[str, ...]:
        """The visits that close the route: the depot, by the nearest station if it must."""
        if _distance(route.x, route.y, *self.depot) <= route.energy:
            return ("D0",)
        sx, sy, _ = self.nearest_station(route.x, route.y)
        return (self.station_id(sx, sy), "D0")

    def recharge_time(self, energy_left: float) -> float:
        """A full recharge from `energy_left`, at the instance's g per energy unit."""
        return self.draw.full_recharge_units * (1.0 - energy_left / self.draw.range_units)

    def home_time(self, x: float, y: float, energy: float) -> float | None:
        """Time to the depot from (x, y) with `energy` left: straight, or by the nearest
        station and a full recharge; None when neither is in reach."""
        direct = _distance(x, y, *self.depot)
        if direct <= energy:
            return direct
        sx, sy, to_station = self.nearest_station(x, y)
        if to_station > energy or _distance(sx, sy, *self.depot) > self.draw.range_units:
            return None
        return to_station + self.recharge_time(energy - to_station) + _distance(sx, sy, *self.depot)

    def try_serve(self, route: _Route, x: float, y: float) -> tuple[_Route, float] | None:
        """The route after serving (x, y) next (recharging first when it must), and the
        planted start of service; None when it cannot and still be home by the horizon."""
        d = self.draw
        at = route
        _, _, after = self.nearest_station(x, y)
        if _distance(at.x, at.y, x, y) + after > at.energy:
            sx, sy, to_station = self.nearest_station(at.x, at.y)
            if to_station > at.energy:
                return None
            visits = (*at.visits, self.station_id(sx, sy))
            recharged_at = at.time + to_station + self.recharge_time(at.energy - to_station)
            at = _Route(sx, sy, recharged_at, d.range_units, at.load, visits)
            if _distance(sx, sy, x, y) + after > at.energy:
                return None
        leg = _distance(at.x, at.y, x, y)
        start = at.time + leg
        served = _Route(x, y, start + d.service_units, at.energy - leg, at.load, at.visits)
        home = self.home_time(x, y, served.energy)
        if home is None or served.time + home > d.horizon_units:
            return None
        return served, start


def _window(rng: np.random.Generator, draw: FamilyDraw, start: float, latest: float) -> tuple[float, float]:
    """(ReadyTime, DueDate) around the planted start: narrow for a share of the customers,
    else open from 0 to the latest start that still gets home."""
    latest = max(latest, start)
    if rng.random() >= draw.narrow_share:
        return 0.0, math.ceil(latest * 10.0) / 10.0
    width = draw.horizon_units * float(rng.uniform(0.02, 0.30))
    before = width * float(rng.random())
    ready = max(0.0, start - before)
    due = min(latest, start + (width - before))
    # Rounded outwards to a tenth, so the planted start stays inside the window.
    return math.floor(ready * 10.0) / 10.0, math.ceil(due * 10.0) / 10.0


def random_instance(
    n_vehicles: int,
    seed: int,
    *,
    release: ReleaseMode | None = None,
    max_customers: int = MAX_CUSTOMERS,
) -> FamilyInstance:
    """An E-VRPTW-like instance for a fleet of `n_vehicles`, drawn from `seed` (module
    docstring), with what was drawn and the planted routes. `release` fixes the release
    mode (default: drawn)."""
    if n_vehicles < 1:
        raise ValueError(f"n_vehicles must be at least 1, got {n_vehicles}")
    if max_customers < 1:
        raise ValueError(f"max_customers must be at least 1, got {max_customers}")
    rng = np.random.default_rng([seed, n_vehicles, _TAG])
    draw = _draw_setting(rng, n_vehicles, release)
    box = draw.box_units
    centred = rng.random() < 0.6
    lo, hi = (0.5, 0.5) if centred else (0.2, 0.8)
    depot = (round(box * float(rng.uniform(lo, hi)), 1), round(box * float(rng.uniform(lo, hi)), 1))
    stations = [depot] + [
        (round(float(x), 1), round(float(y), 1)) for x, y in rng.uniform(0.0, box, size=(draw.stations, 2))
    ]
    layout = _Layout(draw, rng)
    planter = _Planter(draw, depot, stations)
    per_vehicle = min(MAX_PER_VEHICLE, max(1, max_customers // n_vehicles))
    customers: list[tuple[float, float, float, float]] = []  # x, y, planted start, demand
    loads: list[float] = []
    routes: list[tuple[str, ...]] = []
    for _ in range(n_vehicles):
        route, misses, served = _Route(*depot, 0.0, draw.range_units, visits=("D0",)), 0, 0
        while misses < _MISSES_TO_STOP and served < per_vehicle and len(customers) < max_customers:
            options = [layout.position() for _ in range(_DRAWS_PER_STEP)]
            x, y = min(options, key=lambda p: _distance(route.x, route.y, *p))
            step = planter.try_serve(route, x, y)
            if step is None:
                misses += 1
                continue
            route, start = step
            demand = float(rng.integers(1, 41))
            route.load += demand
            route.visits = (*route.visits, f"C{len(customers)}")
            customers.append((x, y, start, demand))
            misses, served = 0, served + 1
        loads.append(route.load)
        routes.append((*route.visits, *planter.way_home(route)))
    nodes = _nodes(rng, draw, depot, stations, customers)
    instance = EvrptwInstance(
        nodes=tuple(nodes),
        tank_capacity=draw.range_units,
        load_capacity=max(max(loads), 1.0),
        consumption_rate=1.0,
        inverse_recharge_rate=draw.full_recharge_units / draw.range_units,
        velocity=1.0,
    )
    return FamilyInstance(instance, draw, tuple(routes))


def _nodes(
    rng: np.random.Generator,
    draw: FamilyDraw,
    depot: tuple[float, float],
    stations: list[tuple[float, float]],
    customers: list[tuple[float, float, float, float]],
) -> list[EvrptwNode]:
    h = draw.horizon_units
    nodes = [EvrptwNode("D0", "d", depot[0], depot[1], 0.0, 0.0, h, 0.0, 0)]
    nodes += [EvrptwNode(f"S{i}", "f", x, y, 0.0, 0.0, h, 0.0, 0) for i, (x, y) in enumerate(stations)]
    service = draw.service_units
    for i, (x, y, start, demand) in enumerate(customers):
        # The latest start from which a straight flight gets home by the horizon.
        latest = h - service - _distance(x, y, *depot)
        ready, due = _window(rng, draw, start, latest)
        nodes.append(EvrptwNode(f"C{i}", "c", x, y, demand, ready, due, service, 0))
    return nodes


def generate_evrptw_like(n_vehicles: int, seed: int, *, release: ReleaseMode | None = None) -> Scenario:
    """The family's scenario for `n_vehicles` and `seed`: `random_instance` imported with the
    landed service, the fleet given, every station a pad per vehicle, calm wind."""
    drawn = random_instance(n_vehicles, seed, release=release)
    instance, draw = drawn.instance, drawn.draw
    scenario = import_evrptw(instance, n_vehicles=n_vehicles, release=draw.release, name=FAMILY_NAME)
    description = (
        f"E-VRPTW-like ({draw.layout}, {draw.horizon} horizon, release {draw.release}): "
        f"{len(instance.customers)} customers, {draw.stations + 1} stations. " + scenario.description
    )
    return scenario.model_copy(update={"seed": seed, "description": description})
