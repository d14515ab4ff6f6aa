"""Routes in an E-VRPTW instance's own model (Schneider, Stenger & Goeke 2014).

A route is a sequence of node ids from the depot back to the depot. Travel
between two nodes takes distance / v time units and r · distance energy
units; a customer's service starts no earlier than its ReadyTime (waiting is
allowed) and no later than its DueDate and lasts its ServiceTime; a visit to a
recharging station (or the depot mid-route) recharges the tank fully, taking
g time units per energy unit recharged; the load served is at most C; the
route ends at the depot by the depot's DueDate.

`check_route` walks one route through these rules; the import's guarantee
(docs/scenarios.md, "Landed service") is that a route it accepts stays
feasible when flown in the imported scenario.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from mock_vehicle.scenarios.evrptw import EvrptwInstance, EvrptwNode

# Tolerance for energy and time comparisons in instance units (float sums along a route).
EPS = 1e-9


@dataclass(frozen=True)
class RouteCheck:
    """The walk of one route: feasible or the first rule it breaks (`reason`), with
    its length, the start of each customer's service and the energy each
    segment (between two recharges) uses, all in instance units."""

    feasible: bool
    reason: str | None
    distance: float
    end_time: float
    service_start: dict[str, float]
    segment_energy: tuple[float, ...]
    segment_customers: tuple[int, ...]


def _dist(a: EvrptwNode, b: EvrptwNode) -> float:
    return math.hypot(a.x - b.x, a.y - b.y)


def check_route(instance: EvrptwInstance, route: Sequence[str]) -> RouteCheck:
    """Walk `route` (node ids, depot first and last) through the instance's rules."""
    by_id = {n.id: n for n in instance.nodes}
    depot = instance.depot
    unknown = [i for i in route if i not in by_id]
    if unknown:
        raise ValueError(f"route names unknown node(s) {', '.join(map(repr, unknown))}")
    if len(route) < 2 or route[0] != depot.id or route[-1] != depot.id:
        raise ValueError(f"a route starts and ends at the depot {depot.id!r}, got {list(route)}")
    q, r, g, v = (
        instance.tank_capacity,
        instance.consumption_rate,
        instance.inverse_recharge_rate,
        instance.velocity,
    )
    t, tank, load, distance = 0.0, q, 0.0, 0.0
    starts: dict[str, float] = {}
    segments: list[float] = []
    counts: list[int] = []
    used, served = 0.0, 0
    reason: str | None = None
    last = len(route) - 1
    for k in range(1, len(route)):
        prev_id, node_id = route[k - 1], route[k]
        node = by_id[node_id]
        d = _dist(by_id[prev_id], node)
        distance += d
        t += d / v
        tank -= r * d
        used += r * d
        if tank < -EPS:
            reason = f"runs out of energy before {node_id} ({tank:.6g} left)"
            break
        if node.type == "c":
            if node_id in starts:
                reason = f"serves {node_id} twice"
                break
            t = max(t, node.ready_time)
            if t > node.due_date + EPS:
                reason = f"reaches {node_id} at {t:.6g}, after its DueDate {node.due_date:g}"
                break
            starts[node_id] = t
            t += node.service_time
            load += node.demand
            served += 1
            continue
        segments.append(used)
        counts.append(served)
        used, served = 0.0, 0
        if k < last:  # a station, or the depot mid-route: a full recharge
            t += g * (q - tank)
            tank = q
    if reason is None and instance.load_capacity is not None and load > instance.load_capacity + EPS:
        reason = f"carries {load:g}, over the load capacity {instance.load_capacity:g}"
    if reason is None and t > depot.due_date + EPS:
        reason = f"returns at {t:.6g}, after the depot's DueDate {depot.due_date:g}"
    return RouteCheck(
        feasible=reason is None,
        reason=reason,
        distance=distance,
        end_time=t,
        service_start=starts,
        segment_energy=tuple(segments),
        segment_customers=tuple(counts),
    )
