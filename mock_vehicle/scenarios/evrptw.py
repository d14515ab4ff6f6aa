"""Import E-VRPTW instances (Schneider, Stenger & Goeke 2014) as scenarios.

The format is a header line

    StringID   Type  x   y   demand ReadyTime DueDate ServiceTime

then one row per node, of type ``d`` (the depot, exactly one), ``f`` (a
recharging station; instances usually list one at the depot's coordinates)
or ``c`` (a customer), then, after a blank line, parameter lines such as
``Q Vehicle fuel tank capacity /77.75/``: Q (battery capacity, energy units),
C (load capacity), r (energy per distance unit), g (time units per energy unit
recharged) and v (distance units per time unit). `parse_evrptw` reads the text
into an `EvrptwInstance`; `import_evrptw` maps it onto a `Scenario`.

Mapping (docs/scenarios.md, "E-VRPTW instances", has the derivations):

- Space. With (x_min, y_min) the lower corner of the bounding box of all nodes
  and L its larger side in instance units, a node goes to
  east = m + (x − x_min)·k, north = m + (y − y_min)·k, where k is
  `metres_per_unit` (default ``DEFAULT_SIDE_M / L``, so the larger side is
  4000 m) and the margin is m = max(5 % of L·k, 100 m). The area is the scaled
  bounding box plus m on each side.
- Time. An instance leg of d units takes d/v time units; our drone flies its
  d·k metres at the cruise airspeed V in still air in d·k/V seconds. Equating
  the two, one time unit is s = v·k/V seconds, so every travel time keeps its
  ratio to every time window and service time. Instance time 0 is t = 0 s.
- Tasks. One per customer, id = StringID, priority 1, at the cruise altitude,
  `service_mode` = `service`; release_s = 0 (``release="zero"``, the default:
  the static instance as published, every customer known at the start) or
  ReadyTime·s (``release="ready"``: the dynamic variant). DueDate is the latest *start* of service in the
  format while our deadline is the end of service. Demand is not modelled (we
  model no payload); it only sizes the default fleet.
- Service "hover": service_s = ServiceTime·s, deadline_s = DueDate·s +
  service_s. The battery holds the range Q/r·k metres at cruise plus one
  take-off and one landing, E = D(P(V))·(Q/r·k/V) + E_v, and charges at
  E / (Q·g·s). Hovering through a service costs energy the instance does not
  spend, so a tight instance may be infeasible as a scenario.
- Service "landed" (default): the drone lands for the service and serves with
  the motors idle. The battery holds the segment budget B = D(P(V))·(Q/r·k/V)
  + (n_max + 1)·E_v below the CC–CV knee (capacity B / 0.8), n_max =
  `segment_customer_bound`; charge power B / (Q·g·s); each customer's stop
  gives O = 2·(t_v + E_v/P) of its ServiceTime·s to landings, take-offs and
  their recharge (service_s = ServiceTime·s − O) and deadline_s = DueDate·s
  + t_v + service_s. Then every route feasible in the instance stays feasible
  in the scenario (release "zero"; docs/scenarios.md has the argument and its
  one exception). The default k is raised until O fits in the shortest
  ServiceTime; a given k too small charges faster instead.
- Stations. The depot is a station with id ``"depot"``; each ``f`` node is a
  station with its StringID, except one at exactly the depot's coordinates,
  which merges into the depot. All get `pads` pads (default: one per
  vehicle, the instance's stations being uncapacitated). Stations' own time
  windows are ignored.
- Fleet. `n_vehicles` defaults to the best-known solution's fleet when a
  `bks.csv` beside the instance file lists it (``fleet="best-known"``, the
  default), else (or with ``fleet="demand"``) to max(1, ceil(total demand / C)); vehicles
  ``uav0``… start landed at the depot with soc 1.0 and state of health 1.0.
- horizon_s = depot DueDate·s (landed: + t_v); calm wind.

E_v and t_v are the chemical energy and the duration of one take-off plus one
landing; D(P) = battery_drain_rate_w(P). Charging above the CC–CV knee (0.8)
is slower than the instance's linear rate.
"""

from __future__ import annotations

import csv
import logging
import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, replace
from importlib.resources import files
from pathlib import Path
from typing import Literal

from pydantic import ValidationError

from mock_vehicle.physics.battery import battery_drain_rate_w
from mock_vehicle.physics.charging import DEFAULT_CV_KNEE_SOC
from mock_vehicle.physics.leg import J_PER_WH
from mock_vehicle.physics.power import forward_power_w
from mock_vehicle.physics.vertical import landing, takeoff
from mock_vehicle.scenarios.io import ScenarioError, format_validation_error
from mock_vehicle.scenarios.model import (
    Area,
    Fleet,
    Scenario,
    ServiceMode,
    Station,
    Task,
    VehicleConfig,
    VehicleSpec,
    Wind,
)

NodeType = Literal["d", "f", "c"]
ReleaseMode = Literal["ready", "zero"]
FleetRule = Literal["best-known", "demand"]

COLUMNS = ("StringID", "Type", "x", "y", "demand", "ReadyTime", "DueDate", "ServiceTime")
NODE_TYPES: Mapping[str, str] = {"d": "depot", "f": "recharging station", "c": "customer"}
PARAMETERS: Mapping[str, str] = {
    "Q": "fuel tank capacity",
    "C": "load capacity",
    "r": "fuel consumption rate",
    "g": "inverse refueling rate",
    "v": "average velocity",
}
REQUIRED_PARAMETERS = ("Q", "r", "g", "v")

DEFAULT_SIDE_M = 4000.0
MARGIN_FRACTION = 0.05
MIN_MARGIN_M = 100.0
DEPOT_STATION_ID = "depot"
SAMPLE_INSTANCE = "evrptw_sample.txt"
BKS_FILE_NAME = "bks.csv"  # best-known solutions, beside the instances

log = logging.getLogger(__name__)

# "KEY free description /value/"
_PARAMETER_RE = re.compile(r"^(?P<key>\S+)\s+(?P<label>.*?)\s*/(?P<value>[^/]*)/\s*$")


@dataclass(frozen=True)
class EvrptwNode:
    """One row of the node table, in instance units; `line` is its 1-based line number."""

    id: str
    type: NodeType
    x: float
    y: float
    demand: float
    ready_time: float
    due_date: float
    service_time: float
    line: int


@dataclass(frozen=True)
class EvrptwInstance:
    """A parsed E-VRPTW instance: the nodes in file order and the parameters.

    Parameters by their letter in the file: Q `tank_capacity`, C
    `load_capacity` (None if the file has no C line), r `consumption_rate`,
    g `inverse_recharge_rate`, v `velocity`.
    """

    nodes: tuple[EvrptwNode, ...]
    tank_capacity: float
    load_capacity: float | None
    consumption_rate: float
    inverse_recharge_rate: float
    velocity: float
    source: str = "<text>"

    @property
    def depot(self) -> EvrptwNode:
        return next(n for n in self.nodes if n.type == "d")

    @property
    def stations(self) -> tuple[EvrptwNode, ...]:
        return tuple(n for n in self.nodes if n.type == "f")

    @property
    def customers(self) -> tuple[EvrptwNode, ...]:
        return tuple(n for n in self.nodes if n.type == "c")

    @property
    def total_demand(self) -> float:
        return math.fsum(n.demand for n in self.customers)

    @property
    def range_units(self) -> float:
        """Distance a full tank lasts, Q/r, in instance distance units."""
        return self.tank_capacity / self.consumption_rate


@dataclass(frozen=True)
class EvrptwScaling:
    """How instance units map onto the scenario (see the module docstring).

    For a landed service, `stop_overhead_s` is the part of each customer's
    scaled ServiceTime spent on the landing, the take-off and recharging their
    energy (the task's service_s is the rest), `start_slack_s` how much later
    than DueDate·s a service may start (the climb out of the depot and the
    landing on the spot), and `segment_customers` the most customers one charge may have to
    serve in a feasible route of the instance (the battery is sized for it).
    All three are 0 for a hovering service.
    """

    metres_per_unit: float
    seconds_per_unit: float
    x_min: float
    y_min: float
    margin_m: float
    battery_capacity_wh: float
    charge_power_w: float
    service_mode: ServiceMode = "hover"
    stop_overhead_s: float = 0.0
    start_slack_s: float = 0.0
    segment_customers: int = 0

    def position_m(self, x: float, y: float) -> tuple[float, float]:
        return (
            self.margin_m + (x - self.x_min) * self.metres_per_unit,
            self.margin_m + (y - self.y_min) * self.metres_per_unit,
        )

    def service_s(self, service_time: float) -> float:
        """The task's service_s for a customer's ServiceTime."""
        return max(0.0, service_time * self.seconds_per_unit - self.stop_overhead_s)


def _fail(source: str, line: int, message: str) -> ScenarioError:
    return ScenarioError(f"{source}, line {line}: {message}")


def _number(token: str, column: str, source: str, line: int) -> float:
    try:
        value = float(token)
    except ValueError:
        raise _fail(source, line, f"{column} is not a number: {token!r}") from None
    if not math.isfinite(value):
        raise _fail(source, line, f"{column} must be finite, got {token!r}")
    return value


def _parse_node(tokens: list[str], source: str, line: int) -> EvrptwNode:
    if len(tokens) != len(COLUMNS):
        raise _fail(
            source,
            line,
            f"node row has {len(tokens)} column(s), expected {len(COLUMNS)} ({' '.join(COLUMNS)})",
        )
    node_id, kind = tokens[0], tokens[1]
    if kind not in NODE_TYPES:
        raise _fail(source, line, f"unknown node type {kind!r} for {node_id!r} (expected d, f or c)")
    x, y, demand, ready, due, service = (
        _number(tok, col, source, line) for tok, col in zip(tokens[2:], COLUMNS[2:], strict=True)
    )
    for column, value in (("demand", demand), ("ReadyTime", ready), ("ServiceTime", service)):
        if value < 0.0:
            raise _fail(source, line, f"{column} of {node_id!r} must not be negative, got {value:g}")
    if due < ready:
        raise _fail(source, line, f"DueDate {due:g} of {node_id!r} is before its ReadyTime {ready:g}")
    node_type: NodeType = "d" if kind == "d" else "f" if kind == "f" else "c"
    return EvrptwNode(node_id, node_type, x, y, demand, ready, due, service, line)


def parse_evrptw(text: str, source: str = "<text>") -> EvrptwInstance:
    """Parse E-VRPTW instance text; a malformed file raises `ScenarioError` naming the line."""
    lines = text.removeprefix("\ufeff").splitlines()
    numbered = [(i, raw.strip()) for i, raw in enumerate(lines, start=1) if raw.strip()]
    if not numbered:
        raise ScenarioError(f"{source}: empty file, expected an E-VRPTW instance")
    header_line, header = numbered[0]
    header_tokens = header.split()
    if header_tokens[0].lower() != COLUMNS[0].lower() or len(header_tokens) != len(COLUMNS):
        raise _fail(source, header_line, f"expected the header {' '.join(COLUMNS)!r}, got {header!r}")

    nodes: list[EvrptwNode] = []
    seen_ids: dict[str, int] = {}
    params: dict[str, tuple[float, int]] = {}
    for line_no, content in numbered[1:]:
        if "/" in content:
            match = _PARAMETER_RE.match(content)
            if match is None:
                raise _fail(
                    source,
                    line_no,
                    f"malformed parameter line {content!r}: expected 'KEY text /value/'",
                )
            key = match["key"]
            if key not in PARAMETERS:
                raise _fail(
                    source,
                    line_no,
                    f"unknown parameter {key!r} (expected one of {', '.join(PARAMETERS)})",
                )
            if key in params:
                raise _fail(source, line_no, f"parameter {key} given twice (first on line {params[key][1]})")
            value = _number(match["value"].strip(), f"parameter {key}", source, line_no)
            if value <= 0.0:
                raise _fail(
                    source,
                    line_no,
                    f"parameter {key} ({PARAMETERS[key]}) must be positive, got {value:g}",
                )
            params[key] = (value, line_no)
            continue
        if params:
            raise _fail(
                source,
                line_no,
                f"unexpected {content!r} after the parameter block: expected 'KEY text /value/'",
            )
        node = _parse_node(content.split(), source, line_no)
        if node.id in seen_ids:
            raise _fail(
                source,
                line_no,
                f"duplicate StringID {node.id!r} (first on line {seen_ids[node.id]})",
            )
        seen_ids[node.id] = line_no
        if node.type == "d":
            first = next((n for n in nodes if n.type == "d"), None)
            if first is not None:
                raise _fail(
                    source,
                    line_no,
                    f"second depot {node.id!r} (the depot {first.id!r} is on line {first.line})",
                )
        nodes.append(node)

    last_line = len(lines)
    if not any(n.type == "d" for n in nodes):
        raise _fail(source, last_line, "end of file without a depot: no node row has type 'd'")
    missing = [k for k in REQUIRED_PARAMETERS if k not in params]
    if missing:
        names = ", ".join(f"{k} ({PARAMETERS[k]})" for k in missing)
        raise _fail(source, last_line, f"end of file without the parameter(s) {names}")
    load = params.get("C")
    return EvrptwInstance(
        nodes=tuple(nodes),
        tank_capacity=params["Q"][0],
        load_capacity=None if load is None else load[0],
        consumption_rate=params["r"][0],
        inverse_recharge_rate=params["g"][0],
        velocity=params["v"][0],
        source=source,
    )


def read_evrptw(path: str | os.PathLike[str]) -> EvrptwInstance:
    """Read and parse an E-VRPTW instance file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as err:
        raise ScenarioError(f"{p}: cannot read E-VRPTW instance: {err.strerror or err}") from err
    return parse_evrptw(text, source=str(p))


def sample_instance_path() -> Path:
    """Path of the small E-VRPTW instance shipped with the package (data/evrptw_sample.txt)."""
    resource = files("mock_vehicle.scenarios") / "data" / SAMPLE_INSTANCE
    # The package is installed as plain files, so the resource is a filesystem path.
    return resource if isinstance(resource, Path) else Path(str(resource))


@dataclass(frozen=True)
class _Vertical:
    """One take-off to and one landing from the cruise altitude: durations (s), chemical energy (J)."""

    climb_s: float
    climb_j: float
    land_s: float
    land_j: float

    @classmethod
    def of(cls, spec: VehicleSpec) -> _Vertical:
        up = takeoff(spec.cruise_alt_m, spec.climb_rate_m_s, spec.rotorcraft)
        down = landing(spec.cruise_alt_m, spec.descent_rate_m_s, spec.rotorcraft)
        return cls(
            up.duration_s,
            float(battery_drain_rate_w(up.power_w, spec.battery)) * up.duration_s,
            down.duration_s,
            float(battery_drain_rate_w(down.power_w, spec.battery)) * down.duration_s,
        )

    @property
    def both_s(self) -> float:
        return self.climb_s + self.land_s

    @property
    def both_j(self) -> float:
        return self.climb_j + self.land_j


def segment_customer_bound(instance: EvrptwInstance) -> int:
    """The most customers a vehicle can serve between two charges in any feasible route.

    A segment lies inside one route, so its customers' demand fits the load
    capacity C, and inside the depot's time window, so their service times fit
    the depot's DueDate: take the smallest demands and the smallest service
    times, as many as fit, and the lesser count."""

    def fitting(values: list[float], budget: float) -> int:
        total, count = 0.0, 0
        for value in sorted(values):
            total += value
            if total > budget + 1e-9:
                break
            count += 1
        return count

    customers = instance.customers
    bound = fitting([c.service_time for c in customers], instance.depot.due_date)
    if instance.load_capacity is not None:
        bound = min(bound, fitting([c.demand for c in customers], instance.load_capacity))
    return bound


def _default_scale(instance: EvrptwInstance, side_units: float) -> float:
    if side_units <= 0.0:
        raise ScenarioError(
            f"{instance.source}: all nodes share one position, so there is no default scale; "
            "pass metres_per_unit"
        )
    return DEFAULT_SIDE_M / side_units


def evrptw_scaling(
    instance: EvrptwInstance,
    spec: VehicleSpec,
    metres_per_unit: float | None = None,
    service: ServiceMode = "landed",
) -> EvrptwScaling:
    """The unit conversions, battery capacity and charge power for `instance` flown with `spec`."""
    xs = [n.x for n in instance.nodes]
    ys = [n.y for n in instance.nodes]
    x_min, y_min = min(xs), min(ys)
    side_units = max(max(xs) - x_min, max(ys) - y_min)
    if metres_per_unit is not None and not (math.isfinite(metres_per_unit) and metres_per_unit > 0.0):
        raise ValueError(f"metres_per_unit must be positive and finite, got {metres_per_unit}")
    cruise = spec.cruise_airspeed_m_s
    try:
        drain_w = float(battery_drain_rate_w(forward_power_w(cruise, spec.rotorcraft), spec.battery))
    except ValueError as err:
        raise ScenarioError(f"{instance.source}: the vehicle spec cannot cruise: {err}") from err
    vertical = _Vertical.of(spec)
    if service == "landed":
        scale = _landed_scaling(instance, spec, drain_w, vertical, metres_per_unit, side_units)
    else:
        k = metres_per_unit if metres_per_unit is not None else _default_scale(instance, side_units)
        seconds_per_unit = instance.velocity * k / cruise
        # The instance has no take-off or landing; we add one of each so the full
        # range is still there in cruise between two stations.
        capacity_j = drain_w * instance.range_units * k / cruise + vertical.both_j
        full_recharge_s = instance.tank_capacity * instance.inverse_recharge_rate * seconds_per_unit
        scale = EvrptwScaling(
            metres_per_unit=k,
            seconds_per_unit=seconds_per_unit,
            x_min=0.0,
            y_min=0.0,
            margin_m=0.0,
            battery_capacity_wh=capacity_j / J_PER_WH,
            charge_power_w=capacity_j / full_recharge_s,
        )
    k = scale.metres_per_unit
    return replace(
        scale,
        x_min=x_min,
        y_min=y_min,
        margin_m=max(MARGIN_FRACTION * side_units * k, MIN_MARGIN_M),
    )


def _landed_scaling(
    instance: EvrptwInstance,
    spec: VehicleSpec,
    drain_w: float,
    vertical: _Vertical,
    metres_per_unit: float | None,
    side_units: float,
) -> EvrptwScaling:
    """The landed-service mapping (docs/scenarios.md, "Landed service", has the derivation)."""
    cruise = spec.cruise_airspeed_m_s
    n_max = segment_customer_bound(instance)
    recharge_units = instance.tank_capacity * instance.inverse_recharge_rate

    def at(k: float) -> tuple[float, float, float, float]:
        """(seconds per unit, segment energy budget J, charge power W, stop overhead s) at scale k."""
        spu = instance.velocity * k / cruise
        budget_j = drain_w * instance.range_units * k / cruise + (n_max + 1) * vertical.both_j
        power_w = budget_j / (recharge_units * spu)
        overhead_s = 2.0 * (vertical.both_s + vertical.both_j / power_w)
        return spu, budget_j, power_w, overhead_s

    served = [c.service_time for c in instance.customers if c.service_time > 0.0]
    shortest = min(served, default=0.0)

    def slack(k: float) -> float:
        spu, _, _, overhead_s = at(k)
        return shortest * spu - overhead_s

    if metres_per_unit is None:
        k = _default_scale(instance, side_units)
        if shortest > 0.0 and slack(k) < 0.0:
            # slack(k) is convex with slack(0) < 0: one root above k; bracket it, then bisect.
            hi = 2.0 * k
            while slack(hi) < 0.0:
                hi *= 2.0
            lo = k
            for _ in range(100):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if slack(mid) < 0.0 else (lo, mid)
            k = hi
    else:
        k = metres_per_unit
    spu, budget_j, power_w, overhead_s = at(k)
    if shortest > 0.0 and shortest * spu < overhead_s:
        # A scale given too small for the instance's charge rate: charge faster, just enough
        # that the shortest service holds the overheads.
        room_s = shortest * spu / 2.0 - vertical.both_s
        if room_s <= 0.0:
            raise ScenarioError(
                f"{instance.source}: metres_per_unit {k:g} is too small for a landed service: the "
                f"shortest ServiceTime ({shortest:g} units = {shortest * spu:.1f} s) cannot hold two "
                f"landings and take-offs ({2.0 * vertical.both_s:.1f} s); leave the scale to the "
                "importer or use service='hover'"
            )
        power_w = vertical.both_j / room_s
        overhead_s = 2.0 * (vertical.both_s + vertical.both_j / power_w)
    return EvrptwScaling(
        metres_per_unit=k,
        seconds_per_unit=spu,
        x_min=0.0,
        y_min=0.0,
        margin_m=0.0,
        # The segment budget below the CC–CV knee, where charging is linear as in the instance.
        battery_capacity_wh=budget_j / DEFAULT_CV_KNEE_SOC / J_PER_WH,
        charge_power_w=power_w,
        service_mode="landed",
        stop_overhead_s=overhead_s,
        start_slack_s=vertical.both_s,
        segment_customers=n_max,
    )


def _default_fleet_size(instance: EvrptwInstance) -> int:
    if instance.load_capacity is None:
        raise ScenarioError(f"{instance.source}: no load capacity C to size the fleet from; pass n_vehicles")
    # Rounded first so that a float sum a hair above a whole number of loads does not add a vehicle.
    return max(1, math.ceil(round(instance.total_demand / instance.load_capacity, 9)))


def best_known_fleet(instance: EvrptwInstance) -> int | None:
    """The number of vehicles of the instance's best-known solution, read from a `bks.csv`
    beside the instance file (columns `instance`, `vehicles`, …: the shipped instances in
    experiments/data/evrptw have one); None for instance text, or an instance not listed."""
    if instance.source == "<text>":
        return None
    path = Path(instance.source)
    table = path.parent / BKS_FILE_NAME
    if not table.is_file():
        return None
    with table.open(encoding="utf-8", newline="") as f:
        for row in csv.DictReader(f):
            if row.get("instance") == path.stem:
                try:
                    return max(1, int(row["vehicles"]))
                except (KeyError, ValueError) as e:
                    raise ScenarioError(f"{table}: {path.stem}'s vehicles is not a whole number") from e
    return None


def fleet_size(instance: EvrptwInstance, fleet: FleetRule = "best-known") -> tuple[int, str]:
    """The default fleet and where it comes from: the best-known solution's (`best-known`,
    when `bks.csv` lists the instance; otherwise as `demand`), or ceil(total demand / C)
    (`demand`)."""
    if fleet not in ("best-known", "demand"):
        raise ValueError(f"fleet must be 'best-known' or 'demand', got {fleet!r}")
    if fleet == "best-known":
        known = best_known_fleet(instance)
        if known is not None:
            return known, "the best-known solution's fleet (bks.csv)"
    return _default_fleet_size(instance), "ceil(total demand / C)"


def _load(path_or_text: str | os.PathLike[str] | EvrptwInstance) -> EvrptwInstance:
    if isinstance(path_or_text, EvrptwInstance):
        return path_or_text
    if isinstance(path_or_text, str) and "\n" in path_or_text:
        return parse_evrptw(path_or_text)
    return read_evrptw(path_or_text)


def _check_options(release: str, n_vehicles: int | None, pads: int | None, service: str, fleet: str) -> None:
    if release not in ("ready", "zero"):
        raise ValueError(f"release must be 'ready' or 'zero', got {release!r}")
    if n_vehicles is not None and n_vehicles < 1:
        raise ValueError(f"n_vehicles must be at least 1, got {n_vehicles}")
    if pads is not None and pads < 1:
        raise ValueError(f"pads must be at least 1, got {pads}")
    if service not in ("landed", "hover"):
        raise ValueError(f"service must be 'landed' or 'hover', got {service!r}")
    if fleet not in ("best-known", "demand"):
        raise ValueError(f"fleet must be 'best-known' or 'demand', got {fleet!r}")


def import_evrptw(
    path_or_text: str | os.PathLike[str] | EvrptwInstance,
    *,
    n_vehicles: int | None = None,
    metres_per_unit: float | None = None,
    spec: VehicleSpec | None = None,
    release: ReleaseMode = "zero",
    name: str | None = None,
    pads: int | None = None,
    service: ServiceMode = "landed",
    fleet: FleetRule = "best-known",
) -> Scenario:
    """Build a scenario from an E-VRPTW instance (mapping in the module docstring).

    `path_or_text` is a path, instance text (a string with a line break in it)
    or an already parsed `EvrptwInstance`. The defaults are the benchmark as
    published: the static instance (`release` "zero": every customer known at
    t = 0; "ready": each appears at its ReadyTime, the dynamic variant) flown
    by the best-known solution's fleet (`fleet` "best-known", from `bks.csv`
    beside the instance file; "demand", or an instance not listed there:
    ceil(total demand / C)); `n_vehicles` overrides the fleet. `spec` gives
    the airframe and speeds (default `VehicleSpec()`); its battery capacity is
    replaced by the one derived from the instance. `service` "landed"
    (default) or "hover"; `pads` per station, default one per vehicle. Raises
    `ScenarioError` for a malformed instance or one that does not make a valid
    scenario.
    """
    _check_options(release, n_vehicles, pads, service, fleet)
    instance = _load(path_or_text)
    base_spec = spec if spec is not None else VehicleSpec()
    scale = evrptw_scaling(instance, base_spec, metres_per_unit, service)
    if n_vehicles is None:
        n_vehicles, _ = fleet_size(instance, fleet)
    horizon_s = instance.depot.due_date * scale.seconds_per_unit + scale.start_slack_s
    if horizon_s <= 0.0:
        raise _fail(
            instance.source,
            instance.depot.line,
            f"the depot's DueDate must be positive, got {instance.depot.due_date:g}",
        )
    try:
        # Validated afresh, not model_copy'd: a copy could keep a stale cached `battery`.
        vehicle_spec = VehicleSpec.model_validate(
            {**base_spec.model_dump(), "battery_capacity_wh": scale.battery_capacity_wh}
        )
        # The instance's stations serve any number of vehicles at once: a pad per vehicle.
        stations = _stations(instance, scale, pads if pads is not None else n_vehicles)
        tasks = _tasks(instance, scale, vehicle_spec, release)
        depot = stations[0]
        vehicles = [
            VehicleConfig(
                id=f"uav{i}", east_m=depot.east_m, north_m=depot.north_m, soc=1.0, state_of_health=1.0
            )
            for i in range(n_vehicles)
        ]
        from_file = instance.source != "<text>"
        return Scenario(
            name=name or (Path(instance.source).stem if from_file else "evrptw"),
            description=(
                f"E-VRPTW instance {Path(instance.source).name if from_file else '(text)'}: "
                f"{len(tasks)} customers, {len(instance.stations)} recharging stations; "
                f"a distance unit is {scale.metres_per_unit:.6g} m, "
                f"a time unit {scale.seconds_per_unit:.6g} s "
                f"(cruise {vehicle_spec.cruise_airspeed_m_s:g} m/s)."
            ),
            area=_area(instance, scale),
            fleet=Fleet(spec=vehicle_spec, vehicles=vehicles),
            stations=stations,
            wind=Wind(),
            tasks=tasks,
            horizon_s=horizon_s,
        )
    except ValidationError as err:
        raise ScenarioError(
            f"{instance.source}: does not make a valid scenario: {format_validation_error(err)}"
        ) from err


def _stations(instance: EvrptwInstance, scale: EvrptwScaling, pads: int) -> list[Station]:
    """The depot's station first, then every `f` node not at the depot's coordinates."""
    depot = instance.depot
    east, north = scale.position_m(depot.x, depot.y)
    stations = [
        Station(
            id=DEPOT_STATION_ID, east_m=east, north_m=north, pads=pads, charge_power_w=scale.charge_power_w
        )
    ]
    for node in instance.stations:
        if (node.x, node.y) == (depot.x, depot.y):
            continue  # merged into the depot's station
        east, north = scale.position_m(node.x, node.y)
        stations.append(
            Station(id=node.id, east_m=east, north_m=north, pads=pads, charge_power_w=scale.charge_power_w)
        )
    return stations


def _tasks(
    instance: EvrptwInstance, scale: EvrptwScaling, vehicle_spec: VehicleSpec, release: ReleaseMode
) -> list[Task]:
    """One task per customer (module docstring, "Tasks")."""
    spu = scale.seconds_per_unit
    landed = scale.service_mode == "landed"
    tasks = []
    for node in instance.customers:
        east, north = scale.position_m(node.x, node.y)
        service_s = scale.service_s(node.service_time)
        if landed and node.service_time * spu < scale.stop_overhead_s:
            log.warning(
                "%s: customer %s's ServiceTime (%g) is too short to hold the landing and take-off; "
                "its routes may not stay feasible",
                instance.source,
                node.id,
                node.service_time,
            )
        tasks.append(
            Task(
                id=node.id,
                east_m=east,
                north_m=north,
                alt_m=vehicle_spec.cruise_alt_m,
                release_s=node.ready_time * spu if release == "ready" else 0.0,
                # due·s + slack + service_s rather than (due + service)·s: it rounds like the
                # model's window check, so due == ready never fails by an ulp.
                deadline_s=node.due_date * spu + scale.start_slack_s + service_s,
                service_s=service_s,
                priority=1,
                service_mode=scale.service_mode,
            )
        )
    return tasks


def _area(instance: EvrptwInstance, scale: EvrptwScaling) -> Area:
    """The scaled bounding box of every node, plus the margin on each side."""
    xs = [n.x for n in instance.nodes]
    ys = [n.y for n in instance.nodes]
    return Area(
        width_m=(max(xs) - scale.x_min) * scale.metres_per_unit + 2.0 * scale.margin_m,
        height_m=(max(ys) - scale.y_min) * scale.metres_per_unit + 2.0 * scale.margin_m,
    )
