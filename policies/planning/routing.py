"""The routing instance the solver baselines and the distilled allocator share, built from a
`FleetSnapshot`.

A rolling-horizon solver sees, at a decision epoch, a vehicle-routing problem with
time windows and an energy budget. This module builds it once, solver-independent
(OR-Tools and PyVRP read the same arrays), and turns a planned route back into the
`MacroAction` a vehicle starts now.

Nodes, in this order (`RoutingInstance` has the index ranges):

- one **start** per vehicle that is not lost: where and when it is expected free
  (`policies.planning.starts.expected_start`);
- every open, unassigned **task** (or any task list the caller passes: the clairvoyant
  plan passes all of the episode's);
- every **station** (optional recharging visits; a solver may ignore them);
- one **end** node: every route ends there; the arc into it from a task carries the
  way home.

Costs come from `policies.estimates`, the same closed forms greedy reasons with, in
the mean wind, at one planned airspeed (`RoutingConfig.speed`):

- `travel_s[i, j]`: the leg i → j (× `time_margin`), plus the climb to cruise
  altitude when i is on the ground and the landing when j is a station; arcs into
  the end take no time;
- `service_s[i]`: the hover at a task, the charge at a station (from the reserve to
  the charge target: an upper bound, pad queues not counted), 0 elsewhere; a task
  with a landed service stays for its landing and service, and the leg out of it
  climbs (its energy, the landing's and the take-off's, in place of the hover's);
- `energy_j[i, j]`: the service at i, the climb, the leg and the landing
  (× `energy_margin`); into the end from a task, the service there and the way home
  to the quickest station, landing included (`estimates.exit_energy_j`); from a start
  or a station into the end, nothing (an empty route asks nothing of a vehicle);
- `energy_budget_j[k]`: the charge above the reserve (`reserve_soc`) of start k
  when it frees up; `charge_budget_j[k]`: the same after a charge to the target.

Greedy's margins and reserve are the defaults, so a route that fits its budget
leaves a vehicle the same way home greedy would insist on.

Time windows are on arrival: a task is `window_open_s` (its release) … `window_close_s`
(its deadline minus its service, since the simulator aborts a service that cannot end
by the deadline). A vehicle can only be sent to a released task, so in a schedule it
leaves for a task no earlier than the release (`schedule_route`); in a rolling-horizon
instance every task is released already and the two readings agree.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from mock_vehicle.physics.charging import charge_time_s
from mock_vehicle.physics.leg import J_PER_WH
from policies.estimates import exit_energy_j, leg_durations_s, spec_costs
from policies.interface import (
    Charge,
    FleetSnapshot,
    FloatArray,
    Hold,
    MacroAction,
    Serve,
    SpeedLevel,
    StationView,
    TaskView,
)
from policies.planning.legs import airspeed_power
from policies.planning.margins import RoutingConfig, landed_floor_j
from policies.planning.starts import Commitment, VehicleStart, expected_start


@dataclass(frozen=True, eq=False)
class RoutingInstance:
    """One epoch's routing problem; see the module docstring for the node layout and units."""

    time_s: float
    config: RoutingConfig
    starts: tuple[VehicleStart, ...]
    tasks: tuple[TaskView, ...]
    stations: tuple[StationView, ...]
    travel_s: FloatArray  # (nodes, nodes); inf where a leg cannot be flown
    energy_j: FloatArray  # (nodes, nodes)
    service_s: FloatArray  # (nodes,)
    window_open_s: FloatArray  # (nodes,) on arrival
    window_close_s: FloatArray  # (nodes,) on arrival
    energy_budget_j: FloatArray  # (vehicles,)
    charge_budget_j: FloatArray  # (vehicles,)
    station_target_soc: FloatArray  # (stations,) the soc a station visit charges to
    task_node_of: Mapping[str, int] = field(default_factory=dict)  # task id -> node

    @property
    def n_vehicles(self) -> int:
        return len(self.starts)

    @property
    def n_nodes(self) -> int:
        return len(self.service_s)

    @property
    def task_nodes(self) -> range:
        v = len(self.starts)
        return range(v, v + len(self.tasks))

    @property
    def station_nodes(self) -> range:
        first = len(self.starts) + len(self.tasks)
        return range(first, first + len(self.stations))

    @property
    def end_node(self) -> int:
        return self.n_nodes - 1

    def is_task(self, node: int) -> bool:
        return node in self.task_nodes

    def is_station(self, node: int) -> bool:
        return node in self.station_nodes

    def task_of(self, node: int) -> TaskView:
        return self.tasks[node - len(self.starts)]

    def station_of(self, node: int) -> StationView:
        return self.stations[node - len(self.starts) - len(self.tasks)]

    def node_of_task(self, task_id: str) -> int:
        return self.task_node_of[task_id]

    def start_index(self, vehicle_id: str) -> int | None:
        for k, s in enumerate(self.starts):
            if s.vehicle_id == vehicle_id:
                return k
        return None


# ---------------------------------------------------------------- the instance


def build_instance(
    snap: FleetSnapshot,
    config: RoutingConfig | None = None,
    commitments: Mapping[str, Commitment] | None = None,
    tasks: Sequence[TaskView] | None = None,
    starts: Sequence[VehicleStart] | None = None,
) -> RoutingInstance:
    """The routing problem of this epoch.

    `tasks` defaults to the snapshot's open, unassigned tasks; `starts` to
    `expected_start` of every vehicle not lost (with `commitments` as hints)."""
    cfg = config or RoutingConfig()
    hints = commitments or {}
    if starts is None:
        found = (expected_start(snap, i, cfg, hints.get(vid)) for i, vid in enumerate(snap.fleet.ids))
        starts = [s for s in found if s is not None]
    if tasks is None:
        tasks = [t for t in snap.tasks if t.assigned_to is None]
    return _assemble(snap, cfg, tuple(starts), tuple(tasks))


def _assemble(
    snap: FleetSnapshot, cfg: RoutingConfig, starts: tuple[VehicleStart, ...], tasks: tuple[TaskView, ...]
) -> RoutingInstance:
    c = spec_costs(snap.spec)
    stations = snap.stations
    nv, nt, ns = len(starts), len(tasks), len(stations)
    n_real = nv + nt + ns
    we, wn = snap.wind_east_m_s, snap.wind_north_m_s
    pe = np.array([s.east_m for s in starts] + [t.east_m for t in tasks] + [s.east_m for s in stations])
    pn = np.array([s.north_m for s in starts] + [t.north_m for t in tasks] + [s.north_m for s in stations])
    airspeed, power_w = airspeed_power(c, cfg.speed)
    leg_s, _ = leg_durations_s(pe[:, None], pn[:, None], pe[None, :], pn[None, :], airspeed, we, wn)
    climb_s = np.zeros(n_real)
    climb_s[:nv] = [max(0.0, c.cruise_alt_m - s.alt_m) / c.climb_rate_m_s for s in starts]
    climb_s[nv + nt :] = c.cruise_alt_m / c.climb_rate_m_s
    # A landed service (Task.service_mode "landed") leaves the vehicle on the ground: the leg
    # out of the task climbs, and the landing is part of the stay there.
    landed = np.array([t.service_landed for t in tasks], dtype=np.bool_)
    climb_s[nv : nv + nt] = np.where(landed, c.cruise_alt_m / c.climb_rate_m_s, 0.0)
    to_station = np.zeros(n_real, dtype=bool)
    to_station[nv + nt :] = True
    moving = leg_s > 0.0  # no climb nor landing for a zero-length arc (i → i, or start at a station)
    land_s = np.where(to_station[None, :] & moving, c.landing_s, 0.0)
    land_j = np.where(to_station[None, :] & moving, c.landing_j, 0.0)
    up_s = np.where(moving, climb_s[:, None], 0.0)

    caps = np.array([s.capacity_wh for s in starts])
    target = np.array([1.0 if s.swap_time_s is not None else cfg.charge_target_soc for s in stations])
    cap_ref = float(caps.max()) if nv else snap.spec.battery_capacity_wh
    service = np.zeros(n_real + 1)
    service[nv : nv + nt] = np.array([t.service_s for t in tasks]) + np.where(landed, c.landing_s, 0.0)
    service[nv + nt : n_real] = [
        charge_time_s(
            cfg.reserve_soc, min(float(target[k]), 0.99) if s.swap_time_s is None else 1.0, cap_ref, s.charger
        )
        for k, s in enumerate(stations)
    ]
    hover_j = np.zeros(n_real)
    hover_j[nv : nv + nt] = np.where(landed, c.landing_j, service[nv : nv + nt] * c.hover_w)

    travel = np.zeros((n_real + 1, n_real + 1))
    travel[:n_real, :n_real] = leg_s * cfg.time_margin + up_s + land_s
    energy = np.zeros((n_real + 1, n_real + 1))
    energy[:n_real, :n_real] = (
        hover_j[:, None] + up_s * c.climb_w + leg_s * power_w + land_j
    ) * cfg.energy_margin
    st_e = np.array([s.east_m for s in stations])
    st_n = np.array([s.north_m for s in stations])
    if nt:
        home = exit_energy_j(pe[nv : nv + nt], pn[nv : nv + nt], st_e, st_n, c, we, wn)
        home = home + np.where(landed, c.takeoff_j, 0.0)
        energy[nv : nv + nt, n_real] = (hover_j[nv : nv + nt] + home) * cfg.energy_margin
        # Every arc out of a landed task keeps the landing and the charge up to the arming
        # floor (`margins.landed_floor_j`): energy only grows along a route between charges,
        # so no route reaches a landed task below the floor, where it could not take off.
        floor_j = landed_floor_j(cfg, c.landing_j, cap_ref)
        if floor_j > 0.0 and landed.any():
            rows = nv + np.flatnonzero(landed)
            energy[rows, :] = np.maximum(energy[rows, :], floor_j)
    np.fill_diagonal(travel, 0.0)
    np.fill_diagonal(energy, 0.0)

    w_open = np.zeros(n_real + 1)
    w_close = np.full(n_real + 1, math.inf)
    w_open[:nv] = w_close[:nv] = [s.time_s for s in starts]
    w_open[nv : nv + nt] = [t.release_s for t in tasks]
    w_close[nv : nv + nt] = np.array([t.deadline_s for t in tasks]) - service[nv : nv + nt]
    soc = np.array([s.soc for s in starts])
    budget = np.maximum(0.0, soc - cfg.reserve_soc) * caps * J_PER_WH
    charged = np.maximum(0.0, np.maximum(soc, cfg.charge_target_soc) - cfg.reserve_soc) * caps * J_PER_WH
    return RoutingInstance(
        time_s=snap.time_s,
        config=cfg,
        starts=starts,
        tasks=tasks,
        stations=stations,
        travel_s=travel,
        energy_j=energy,
        service_s=service,
        window_open_s=w_open,
        window_close_s=w_close,
        energy_budget_j=budget,
        charge_budget_j=charged,
        station_target_soc=target,
        task_node_of={t.id: nv + j for j, t in enumerate(tasks)},
    )


# ---------------------------------------------------------------- reading a route


@dataclass(frozen=True)
class RouteSchedule:
    """A route flown as planned: arrival at each visit, the energy left above the reserve
    after it (J, margins included), and what breaks it (empty when feasible)."""

    arrival_s: tuple[float, ...]
    energy_left_j: tuple[float, ...]
    end_energy_left_j: float
    violations: tuple[str, ...]

    @property
    def feasible(self) -> bool:
        return not self.violations


def schedule_route(
    inst: RoutingInstance, k: int, route: Sequence[int], hover_wait_w: float = 0.0
) -> RouteSchedule:
    """Fly start `k`'s route (task and station nodes, start and end excluded) through the
    instance's matrices: leave each node when its service ends, but not before the next
    task's release; arrive within the window; a station visit charges to its target.
    With `hover_wait_w` (W, chemical), waiting airborne for a release (at a task, or at an
    airborne start) draws that power, with the energy margin; waiting landed is free."""
    prev, ready = k, inst.starts[k].time_s
    airborne = not inst.starts[k].on_ground
    left = float(inst.energy_budget_j[k])
    arrivals: list[float] = []
    lefts: list[float] = []
    problems: list[str] = []
    for node in route:
        if not (inst.is_task(node) or inst.is_station(node)):
            problems.append(f"node {node} is neither a task nor a station")
            break
        depart = max(ready, float(inst.window_open_s[node]))
        arrive = depart + float(inst.travel_s[prev, node])
        left -= float(inst.energy_j[prev, node])
        if airborne and depart > ready:
            left -= (depart - ready) * hover_wait_w * inst.config.energy_margin
        if not math.isfinite(arrive):
            problems.append(f"leg {prev} → {node} cannot be flown")
        elif arrive > inst.window_close_s[node] + 1e-6:
            problems.append(f"node {node} reached at {arrive:.0f} s, after its window closes")
        if left < -1e-6:
            problems.append(f"node {node}: energy short by {-left:.0f} J")
        if inst.is_station(node):
            left = float(inst.charge_budget_j[k])
        arrivals.append(float(arrive))
        lefts.append(left)
        ready = arrive + float(inst.service_s[node])
        prev = node
        airborne = inst.is_task(node)
    end_left = left - float(inst.energy_j[prev, inst.end_node])
    if end_left < -1e-6:
        problems.append(f"no way home after node {prev}: short by {-end_left:.0f} J")
    return RouteSchedule(tuple(arrivals), tuple(lefts), end_left, tuple(problems))


def first_action(
    inst: RoutingInstance, route: Sequence[int], speed: SpeedLevel, k: int | None = None
) -> MacroAction | None:
    """The macro action that starts a route now (None for an empty route: the caller's
    idle rule applies). A task not yet released is waited for, landed or hovering. With
    the route's start `k`, a first station visit where that vehicle already sits charged
    to the target is skipped (the simulator refuses such a Charge)."""
    if not route:
        return None
    node = route[0]
    if k is not None and inst.is_station(node):
        start, target = inst.starts[k], float(inst.station_target_soc[node - inst.station_nodes.start])
        if start.station_id == inst.station_of(node).id and start.soc >= target - 0.01:
            return first_action(inst, route[1:], speed, k)
    if inst.is_task(node):
        task = inst.task_of(node)
        if task.release_s > inst.time_s + 1e-6:
            return Hold(until_s=task.release_s)
        return Serve(task.id, speed)
    if inst.is_station(node):
        k = node - inst.station_nodes.start
        return Charge(inst.station_of(node).id, float(inst.station_target_soc[k]), speed)
    raise ValueError(f"route starts at node {node}, which is neither a task nor a station")


def energy_limited(inst: RoutingInstance, k: int) -> bool:
    """Greedy's test for start `k`: some open task could be reached on time but not within
    the charge (what makes its idle rule send a vehicle to charge)."""
    tasks = np.asarray(inst.task_nodes, dtype=np.int64)
    if tasks.size == 0:
        return False
    start = inst.starts[k]
    on_time = start.time_s + inst.travel_s[k, tasks] <= inst.window_close_s[tasks]
    need = inst.energy_j[k, tasks] + inst.energy_j[tasks, inst.end_node]
    return bool((on_time & (need > inst.energy_budget_j[k])).any())


def commitment_for(inst: RoutingInstance, k: int, route: Sequence[int], action: MacroAction) -> Commitment:
    """The record a policy keeps of `action`, sent to start k now: when it expects it free
    (for a Serve: the planned arrival plus the service; otherwise now, unknown)."""
    free_at = inst.time_s
    node = inst.task_node_of.get(action.task_id) if isinstance(action, Serve) else None
    if node is not None:
        sched = schedule_route(inst, k, [node])
        free_at = sched.arrival_s[0] + float(inst.service_s[node])
    return Commitment(action, inst.time_s, free_at)
