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
- Tasks. One per customer, id = StringID, priority 1, at the cruise altitude:
  service_s = ServiceTime·s; release_s = ReadyTime·s (``release="ready"``) or
  0 (``release="zero"``); deadline_s = DueDate·s + service_s, because DueDate
  is the latest *start* of service in the format while our deadline is the end
  of service. Demand is not modelled (we model no payload); it only sizes the
  default fleet.
- Battery. The instance's range Q/r units is Q/r·k metres; the capacity is the
  chemical energy our drone draws flying that far at cruise in still air,
  E = battery_drain_rate_w(forward_power_w(V))·(Q/r·k/V) + E_takeoff + E_landing,
  so the discharge efficiency is included and one take-off and one landing
  (which the instance does not have) do not eat into the range. It replaces
  `spec.battery_capacity_wh`; the rest of `spec` (airframe, speeds, cells,
  resistance) is kept.
- Stations. The depot is a station with id ``"depot"``; each ``f`` node is a
  station with its StringID, except one at exactly the depot's coordinates,
  which merges into the depot. All get `pads` pads (default 2). A full
  recharge takes Q·g time units, so charge_power_w = E / (Q·g·s). Stations'
  own time windows are ignored.
- Fleet. `n_vehicles` defaults to max(1, ceil(total demand / C)); vehicles
  ``uav0``… start landed at the depot with soc 1.0 and state of health 1.0.
- horizon_s = depot DueDate·s; calm wind.

What the mapping does not carry over: take-off and landing cost time here
(their energy is added to the battery), hovering in service costs time and
energy here but none in the instance; charging above the
CC–CV knee (0.8) is slower than the instance's linear rate. An instance that
is just feasible may therefore be infeasible as a scenario.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path
from typing import Literal

from pydantic import ValidationError

from mock_vehicle.physics.battery import battery_drain_rate_w
from mock_vehicle.physics.leg import J_PER_WH
from mock_vehicle.physics.power import forward_power_w
from mock_vehicle.physics.vertical import landing, takeoff
from mock_vehicle.scenarios.io import ScenarioError, format_validation_error
from mock_vehicle.scenarios.model import (
    Area,
    Fleet,
    Scenario,
    Station,
    Task,
    VehicleConfig,
    VehicleSpec,
    Wind,
)

NodeType = Literal["d", "f", "c"]
ReleaseMode = Literal["ready", "zero"]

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
DEFAULT_PADS = 2
DEPOT_STATION_ID = "depot"
SAMPLE_INSTANCE = "evrptw_sample.txt"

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
    """How instance units map onto the scenario (see the module docstring)."""

    metres_per_unit: float
    seconds_per_unit: float
    x_min: float
    y_min: float
    margin_m: float
    battery_capacity_wh: float
    charge_power_w: float

    def position_m(self, x: float, y: float) -> tuple[float, float]:
        return (
            self.margin_m + (x - self.x_min) * self.metres_per_unit,
            self.margin_m + (y - self.y_min) * self.metres_per_unit,
        )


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


def evrptw_scaling(
    instance: EvrptwInstance, spec: VehicleSpec, metres_per_unit: float | None = None
) -> EvrptwScaling:
    """The unit conversions, battery capacity and charge power for `instance` flown with `spec`."""
    xs = [n.x for n in instance.nodes]
    ys = [n.y for n in instance.nodes]
    x_min, y_min = min(xs), min(ys)
    side_units = max(max(xs) - x_min, max(ys) - y_min)
    if metres_per_unit is None:
        if side_units <= 0.0:
            raise ScenarioError(
                f"{instance.source}: all nodes share one position, so there is no default scale; "
                "pass metres_per_unit"
            )
        metres_per_unit = DEFAULT_SIDE_M / side_units
    elif not (math.isfinite(metres_per_unit) and metres_per_unit > 0.0):
        raise ValueError(f"metres_per_unit must be positive and finite, got {metres_per_unit}")
    cruise = spec.cruise_airspeed_m_s
    seconds_per_unit = instance.velocity * metres_per_unit / cruise
    margin = max(MARGIN_FRACTION * side_units * metres_per_unit, MIN_MARGIN_M)

    range_m = instance.range_units * metres_per_unit
    try:
        drain_w = float(battery_drain_rate_w(forward_power_w(cruise, spec.rotorcraft), spec.battery))
    except ValueError as err:
        raise ScenarioError(f"{instance.source}: the vehicle spec cannot cruise: {err}") from err
    # The instance has no take-off or landing; we add one of each so the full
    # range is still there in cruise between two stations.
    vertical_j = float(
        battery_drain_rate_w(
            takeoff(spec.cruise_alt_m, spec.climb_rate_m_s, spec.rotorcraft).power_w, spec.battery
        )
    ) * (spec.cruise_alt_m / spec.climb_rate_m_s) + float(
        battery_drain_rate_w(
            landing(spec.cruise_alt_m, spec.descent_rate_m_s, spec.rotorcraft).power_w, spec.battery
        )
    ) * (spec.cruise_alt_m / spec.descent_rate_m_s)
    capacity_wh = (drain_w * (range_m / cruise) + vertical_j) / J_PER_WH
    full_recharge_s = instance.tank_capacity * instance.inverse_recharge_rate * seconds_per_unit
    charge_power_w = capacity_wh * J_PER_WH / full_recharge_s
    return EvrptwScaling(
        metres_per_unit=metres_per_unit,
        seconds_per_unit=seconds_per_unit,
        x_min=x_min,
        y_min=y_min,
        margin_m=margin,
        battery_capacity_wh=capacity_wh,
        charge_power_w=charge_power_w,
    )


def _default_fleet_size(instance: EvrptwInstance) -> int:
    if instance.load_capacity is None:
        raise ScenarioError(f"{instance.source}: no load capacity C to size the fleet from; pass n_vehicles")
    # Rounded first so that a float sum a hair above a whole number of loads does not add a vehicle.
    return max(1, math.ceil(round(instance.total_demand / instance.load_capacity, 9)))


def _load(path_or_text: str | os.PathLike[str] | EvrptwInstance) -> EvrptwInstance:
    if isinstance(path_or_text, EvrptwInstance):
        return path_or_text
    if isinstance(path_or_text, str) and "\n" in path_or_text:
        return parse_evrptw(path_or_text)
    return read_evrptw(path_or_text)


def import_evrptw(
    path_or_text: str | os.PathLike[str] | EvrptwInstance,
    *,
    n_vehicles: int | None = None,
    metres_per_unit: float | None = None,
    spec: VehicleSpec | None = None,
    release: ReleaseMode = "ready",
    name: str | None = None,
    pads: int = DEFAULT_PADS,
) -> Scenario:
    """Build a scenario from an E-VRPTW instance (mapping in the module docstring).

    `path_or_text` is a path, instance text (a string with a line break in it)
    or an already parsed `EvrptwInstance`. `spec` gives the airframe and
    speeds (default `VehicleSpec()`); its battery capacity is replaced by the
    one derived from Q/r. Raises `ScenarioError` for a malformed instance or
    one that does not make a valid scenario.
    """
    if release not in ("ready", "zero"):
        raise ValueError(f"release must be 'ready' or 'zero', got {release!r}")
    if n_vehicles is not None and n_vehicles < 1:
        raise ValueError(f"n_vehicles must be at least 1, got {n_vehicles}")
    if pads < 1:
        raise ValueError(f"pads must be at least 1, got {pads}")
    instance = _load(path_or_text)
    base_spec = spec if spec is not None else VehicleSpec()
    scale = evrptw_scaling(instance, base_spec, metres_per_unit)
    if n_vehicles is None:
        n_vehicles = _default_fleet_size(instance)
    depot = instance.depot
    spu = scale.seconds_per_unit
    horizon_s = depot.due_date * spu
    if horizon_s <= 0.0:
        raise _fail(
            instance.source,
            depot.line,
            f"the depot's DueDate must be positive, got {depot.due_date:g}",
        )

    try:
        # Validated afresh, not model_copy'd: a copy could keep a stale cached `battery`.
        vehicle_spec = VehicleSpec.model_validate(
            {**base_spec.model_dump(), "battery_capacity_wh": scale.battery_capacity_wh}
        )
        depot_east, depot_north = scale.position_m(depot.x, depot.y)
        stations = [
            Station(
                id=DEPOT_STATION_ID,
                east_m=depot_east,
                north_m=depot_north,
                pads=pads,
                charge_power_w=scale.charge_power_w,
            )
        ]
        for node in instance.stations:
            if (node.x, node.y) == (depot.x, depot.y):
                continue  # merged into the depot's station
            east, north = scale.position_m(node.x, node.y)
            stations.append(
                Station(
                    id=node.id,
                    east_m=east,
                    north_m=north,
                    pads=pads,
                    charge_power_w=scale.charge_power_w,
                )
            )
        tasks = []
        for node in instance.customers:
            east, north = scale.position_m(node.x, node.y)
            service_s = node.service_time * spu
            tasks.append(
                Task(
                    id=node.id,
                    east_m=east,
                    north_m=north,
                    alt_m=vehicle_spec.cruise_alt_m,
                    release_s=node.ready_time * spu if release == "ready" else 0.0,
                    # due·s + service_s rather than (due + service)·s: it rounds like the model's
                    # window check, so due == ready never fails by an ulp.
                    deadline_s=node.due_date * spu + service_s,
                    service_s=service_s,
                    priority=1,
                )
            )
        vehicles = [
            VehicleConfig(id=f"uav{i}", east_m=depot_east, north_m=depot_north, soc=1.0, state_of_health=1.0)
            for i in range(n_vehicles)
        ]
        xs = [n.x for n in instance.nodes]
        ys = [n.y for n in instance.nodes]
        area = Area(
            width_m=(max(xs) - scale.x_min) * scale.metres_per_unit + 2.0 * scale.margin_m,
            height_m=(max(ys) - scale.y_min) * scale.metres_per_unit + 2.0 * scale.margin_m,
        )
        from_file = instance.source != "<text>"
        return Scenario(
            name=name or (Path(instance.source).stem if from_file else "evrptw"),
            description=(
                f"E-VRPTW instance {Path(instance.source).name if from_file else '(text)'}: "
                f"{len(tasks)} customers, {len(instance.stations)} recharging stations; "
                f"a distance unit is {scale.metres_per_unit:.6g} m, "
                f"a time unit {spu:.6g} s (cruise {vehicle_spec.cruise_airspeed_m_s:g} m/s)."
            ),
            area=area,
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
