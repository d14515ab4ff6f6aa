"""`ortools`: a rolling-horizon vehicle-routing plan with OR-Tools, re-solved at decision epochs.

At an epoch the policy builds the shared routing instance (`policies.planning.routing`:
every vehicle enters at its expected free time and place, open unassigned tasks with
their windows, legs in the mean wind at the planned airspeed, the way home with
greedy's reserve and margins) and solves a VRPTW with OR-Tools' routing library:

- a **time** dimension: arrival within [release, deadline − service]; waiting allowed;
- an **energy** dimension: each vehicle's budget is its charge above the reserve when it
  frees up; the arc into the end carries the last service and the way home, so every
  planned route keeps that way home in hand;
- a **disjunction** per task with a drop penalty far above any route cost, so the
  solver serves as many tasks as it can and only then minimises the arc cost
  (`cost=time`: flight time, the default; `cost=energy`: chemical energy);
- **charging** by greedy's rule (`charge=rule`, the default): a vehicle whose plan is
  empty charges when energy is what keeps it from an open task, tops up at a station
  with a free pad, lands when airborne with nothing to do. `charge=visits` instead lets
  the solver put station visits inside a route (copies of each station node; a visit's
  slack on the energy dimension resets the charge to the target, its service is the
  charge time from the reserve, each station's pads a cumulative resource over the
  visits); the clairvoyant `oracle:method=visits` uses the same model.

Only the first step of each free vehicle's route is started (Serve, or Charge for a
planned station visit); busy vehicles' routes reserve tasks for them without being
sent. Speed (`speed=`): `cruise` plans and flies at cruise; `fast` plans and flies at
maximum airspeed; `slack` (the default) plans at maximum airspeed (so it takes the tasks only a fast leg
reaches) and flies a leg at cruise when the route's tightest slack (latest arrival −
planned arrival, over its visits), less the delay cruise adds on this leg, stays at or
above `fast_slack` seconds (60 by default).

Re-solving: the solve is skipped (the previous routes are reused) when neither the open
unassigned tasks nor the free vehicles and their charge (in steps of 2 %) changed since the
last one; otherwise the last plan, restricted to what still exists, warm-starts the search.
Each solve stops at the first local optimum of OR-Tools' local search (`search=descent`, the
default: it does not depend on how loaded the machine is, and usually ends well within the
limit) or runs guided local search for the whole limit (`search=gls`); `limit` caps it (0.5 s
by default, `ortools:limit=0.2`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from ortools.constraint_solver import pywrapcp, routing_enums_pb2

from mock_vehicle.scenarios.model import VehicleSpec
from policies.estimates import leg_durations_s, spec_costs
from policies.interface import Charge, FleetSnapshot, MacroAction, Serve, SpeedLevel, TaskView
from policies.options import check_known, get_choice, get_float, get_int
from policies.planning.idle import idle_action
from policies.planning.margins import RoutingConfig
from policies.planning.routing import (
    RoutingInstance,
    build_instance,
    commitment_for,
    energy_limited,
    first_action,
    schedule_route,
)
from policies.planning.slack import cruise_delay_s, flies_fast
from policies.planning.starts import Commitment

# Integer units of the OR-Tools dimensions.
TIME_UNIT_S = 1.0
ENERGY_UNIT_J = 10.0
DROP_PENALTY = 10_000_000
_BIG_TIME = 10_000_000


@dataclass(frozen=True)
class OrtoolsConfig:
    """How the policy plans; every field is an option of `make_policy`."""

    limit_s: float = 0.5
    search: str = "descent"  # descent | gls
    speed: str = "slack"  # slack | cruise | fast
    fast_slack_s: float = 60.0
    cost: str = "time"  # time | energy
    charge: str = "rule"  # rule | visits
    station_copies: int = 2  # per vehicle and station, with charge=visits
    routing: RoutingConfig = field(default_factory=RoutingConfig)


@dataclass(frozen=True)
class SolvedPlan:
    """The routes of a solve, one per start (instance node indices, start and end left out)."""

    routes: tuple[tuple[int, ...], ...]
    objective: int
    dropped: tuple[int, ...]


class RoutingModel:
    """One OR-Tools model of a `RoutingInstance`: nodes, dimensions, penalties, search."""

    def __init__(
        self,
        inst: RoutingInstance,
        cost: str = "time",
        station_copies: int = 0,
        depart_after_release: bool = False,
        max_span_s: float | None = None,
    ) -> None:
        self.inst = inst
        # Model nodes: the instance's starts and tasks, `station_copies` copies of each
        # station per vehicle, then the end.
        nv = inst.n_vehicles
        nodes = list(range(inst.station_nodes.start))
        copies = station_copies * nv
        for s in inst.station_nodes:
            nodes.extend([s] * copies)
        nodes.append(inst.end_node)
        self.node_map = np.array(nodes, dtype=np.int64)
        n = len(nodes)
        self.manager = pywrapcp.RoutingIndexManager(n, nv, list(range(nv)), [n - 1] * nv)
        self.routing = pywrapcp.RoutingModel(self.manager)
        m = self.node_map
        travel = inst.travel_s[np.ix_(m, m)]
        service = inst.service_s[m]
        t_int = np.where(
            np.isfinite(travel), np.ceil((travel + service[:, None]) / TIME_UNIT_S), _BIG_TIME
        ).astype(np.int64)
        e_int = np.ceil(inst.energy_j[np.ix_(m, m)] / ENERGY_UNIT_J).astype(np.int64)
        self._energy_cost = e_int.tolist()  # before the station refill: arc costs stay ≥ 0
        self.is_station = np.array([inst.is_station(int(x)) for x in m])
        big_e = int(math.ceil(float(inst.charge_budget_j.max(initial=0.0)) / ENERGY_UNIT_J)) + 1
        if self.is_station.any():
            e_int[self.is_station, :] -= big_e  # the slack at a station refills the budget
        self._time = t_int.tolist()
        self._energy = e_int.tolist()
        self._add_dimensions(cost, big_e)
        if depart_after_release:
            self._depart_after_release()
        if max_span_s is not None:  # every route ends within this long of its start
            for k in range(nv):
                self.time_dim.SetSpanUpperBoundForVehicle(int(max_span_s / TIME_UNIT_S), k)
        if self.is_station.any():
            self._pad_capacity()

    def _transit(self, table: list[list[int]]) -> int:
        # A matrix evaluated in C++: a Python callback would spend the time limit in the interpreter.
        return int(self.routing.RegisterTransitMatrix(table))

    def _add_dimensions(self, cost: str, big_e: int) -> None:
        inst, routing, mgr = self.inst, self.routing, self.manager
        t_cb = self._transit(self._time)
        e_cb = self._transit(self._energy)
        routing.SetArcCostEvaluatorOfAllVehicles(t_cb if cost == "time" else self._transit(self._energy_cost))
        now = inst.time_s
        horizon = int(
            max(
                float(np.nanmax(np.where(np.isfinite(inst.window_close_s), inst.window_close_s, now))) - now,
                0,
            )
            + 4 * 3600
        )
        routing.AddDimension(t_cb, horizon, horizon, False, "time")
        time_dim = routing.GetDimensionOrDie("time")
        has_station = bool(self.is_station.any())
        routing.AddDimensionWithVehicleCapacity(
            e_cb,
            big_e if has_station else 0,
            [
                int(b // ENERGY_UNIT_J)
                for b in (inst.charge_budget_j if has_station else inst.energy_budget_j)
            ],
            False,
            "energy",
        )
        energy_dim = routing.GetDimensionOrDie("energy")
        for k in range(inst.n_vehicles):
            start = routing.Start(k)
            t0 = int(round(inst.starts[k].time_s - now))
            time_dim.CumulVar(start).SetRange(t0, t0)
            used0 = (
                int(math.ceil((inst.charge_budget_j[k] - inst.energy_budget_j[k]) / ENERGY_UNIT_J))
                if has_station
                else 0
            )
            energy_dim.CumulVar(start).SetRange(used0, used0)
            if has_station:
                energy_dim.SlackVar(start).SetValue(0)
        for pos, node in enumerate(self.node_map[:-1]):
            node = int(node)
            if node < inst.n_vehicles:
                continue
            index = mgr.NodeToIndex(pos)
            if inst.is_task(node):
                lo = float(inst.window_open_s[node])
                hi = float(inst.window_close_s[node])
                lo_i = max(0, int(math.ceil(lo - now)))
                hi_i = int(math.floor(hi - now))
                if hi_i < lo_i:
                    routing.AddDisjunction([index], DROP_PENALTY)
                    routing.solver().Add(routing.ActiveVar(index) == 0)
                    continue
                time_dim.CumulVar(index).SetRange(lo_i, hi_i)
                routing.AddDisjunction([index], DROP_PENALTY)
                energy_dim.SlackVar(index).SetValue(0)
            else:  # a station copy: optional, free to skip; leaving it, the charge is full again
                routing.AddDisjunction([index], 0)
                routing.solver().Add(energy_dim.CumulVar(index) + energy_dim.SlackVar(index) == big_e)
        self.time_dim, self.energy_dim = time_dim, energy_dim

    def _depart_after_release(self) -> None:
        """A vehicle leaves for a task no earlier than its release (it cannot be sent to an
        unreleased task): departure from i = arrival + service + wait ≥ release of next(i).
        Only the clairvoyant plan needs it; online, every task is released already."""
        inst, routing, mgr = self.inst, self.routing, self.manager
        now = inst.time_s
        release = [0] * (routing.Size() + inst.n_vehicles)
        service = [0] * routing.Size()
        for index in range(routing.Size()):
            node = int(self.node_map[mgr.IndexToNode(index)])
            if inst.is_task(node):
                release[index] = max(0, int(math.ceil(inst.task_of(node).release_s - now)))
            service[index] = int(math.ceil(float(inst.service_s[node]) / TIME_UNIT_S))
        solver = routing.solver()
        for index in range(routing.Size()):
            depart = self.time_dim.CumulVar(index) + self.time_dim.SlackVar(index) + service[index]
            solver.Add(depart >= solver.Element(release, routing.NextVar(index)))

    def _pad_capacity(self) -> None:
        """A station charges at most `pads` vehicles at once: each visit holds a pad from its
        arrival for its charge time (a cumulative resource over optional intervals)."""
        inst, routing, mgr = self.inst, self.routing, self.manager
        solver = routing.solver()
        by_station: dict[int, list[object]] = {}
        for pos, node in enumerate(self.node_map[:-1]):
            if not self.is_station[pos]:
                continue
            index = mgr.NodeToIndex(pos)
            duration = int(math.ceil(float(inst.service_s[int(node)]) / TIME_UNIT_S))
            interval = solver.FixedDurationIntervalVar(
                self.time_dim.CumulVar(index), duration, routing.ActiveVar(index), f"pad{pos}"
            )
            by_station.setdefault(int(node), []).append(interval)
        for node, intervals in by_station.items():
            pads = inst.station_of(node).pads
            solver.Add(solver.Cumulative(intervals, [1] * len(intervals), pads, f"pads{node}"))

    def solve(
        self, limit_s: float, initial: Sequence[Sequence[int]] | None = None, search: str = "gls"
    ) -> SolvedPlan | None:
        """Search for at most `limit_s` seconds: guided local search (`gls`) uses all of it;
        `descent` stops at the first local optimum (load-independent, usually much sooner)."""
        params = pywrapcp.DefaultRoutingSearchParameters()
        params.first_solution_strategy = routing_enums_pb2.FirstSolutionStrategy.PARALLEL_CHEAPEST_INSERTION
        meta = routing_enums_pb2.LocalSearchMetaheuristic
        params.local_search_metaheuristic = (
            meta.GUIDED_LOCAL_SEARCH if search == "gls" else meta.GREEDY_DESCENT
        )
        params.time_limit.FromMilliseconds(max(1, int(limit_s * 1000)))
        routing = self.routing
        solution = None
        if initial:
            routing.CloseModelWithParameters(params)
            start = routing.ReadAssignmentFromRoutes(self._model_routes(initial), True)
            if start is not None:
                solution = routing.SolveFromAssignmentWithParameters(start, params)
        if solution is None:
            solution = routing.SolveWithParameters(params)
        if solution is None:
            return None
        routes: list[tuple[int, ...]] = []
        for k in range(self.inst.n_vehicles):
            index = routing.Start(k)
            visits: list[int] = []
            index = solution.Value(routing.NextVar(index))
            while not routing.IsEnd(index):
                visits.append(int(self.node_map[self.manager.IndexToNode(index)]))
                index = solution.Value(routing.NextVar(index))
            routes.append(tuple(visits))
        served = {x for r in routes for x in r}
        dropped = tuple(j for j in self.inst.task_nodes if j not in served)
        return SolvedPlan(tuple(routes), int(solution.ObjectiveValue()), dropped)

    def _model_routes(self, routes: Sequence[Sequence[int]]) -> list[list[int]]:
        """Instance-node routes as model-node routes (station visits take free copies in turn)."""
        free_copies: dict[int, list[int]] = {}
        for pos, node in enumerate(self.node_map[:-1]):
            if self.is_station[pos]:
                free_copies.setdefault(int(node), []).append(pos)
        out = []
        for route in routes:
            model_route = []
            for node in route:
                if self.inst.is_station(node):
                    pool = free_copies.get(node)
                    if pool:
                        model_route.append(pool.pop())
                else:
                    model_route.append(node)
            out.append(model_route)
        return out


def solve_instance(
    inst: RoutingInstance,
    limit_s: float,
    cost: str = "time",
    station_copies: int = 0,
    initial: Sequence[Sequence[int]] | None = None,
    search: str = "gls",
) -> SolvedPlan | None:
    """Solve once; None when OR-Tools finds no solution (it always can: every task may drop)."""
    return RoutingModel(inst, cost, station_copies).solve(limit_s, initial, search)


# The open task ids, and each free vehicle's id with its energy budget in 2 % steps.
SolveKey = tuple[frozenset[str], frozenset[tuple[str, int]]]


class OrtoolsPolicy:
    """The rolling-horizon OR-Tools dispatcher (see the module docstring)."""

    name = "ortools"

    def __init__(self, config: OrtoolsConfig | None = None) -> None:
        self.config = config or OrtoolsConfig()
        plan_speed = SpeedLevel.CRUISE if self.config.speed == "cruise" else SpeedLevel.FAST
        self.routing_config = replace(self.config.routing, speed=plan_speed)
        self.idle_config = self.routing_config.greedy_config()  # the idle (charging) rule's margins
        self._spec: VehicleSpec | None = None
        self._wind = (0.0, 0.0)
        self.reset(0)

    def reset(self, seed: int) -> None:
        self.commitments: dict[str, Commitment] = {}
        self._plan: dict[str, tuple[str, ...]] = {}  # vehicle id -> planned task / station ids
        self._key: SolveKey | None = None
        self.solves = 0

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        if not snapshot.fleet.free.any():
            return {}
        self._spec, self._wind = snapshot.spec, (snapshot.wind_east_m_s, snapshot.wind_north_m_s)
        inst = build_instance(
            snapshot, self.routing_config, self.commitments, tasks=self._plan_tasks(snapshot)
        )
        routes = self._routes(inst)
        actions: dict[str, MacroAction] = {}
        claims: dict[str, int] = {}
        for k, start in enumerate(inst.starts):
            if not start.free:
                continue
            action = first_action(inst, routes[k], self._speed(inst, k, routes[k]), k)
            if action is None:
                view = snapshot.vehicle(start.vehicle_id)
                action = idle_action(snapshot, view, energy_limited(inst, k), claims, self.idle_config)
                if isinstance(action, Charge):
                    claims[action.station_id] = claims.get(action.station_id, 0) + 1
            actions[start.vehicle_id] = action
            if isinstance(action, Serve | Charge):
                self.commitments[start.vehicle_id] = (
                    commitment_for(inst, k, routes[k], action)
                    if isinstance(action, Serve)
                    else Commitment(action, inst.time_s, inst.time_s)
                )
        return actions

    def _plan_tasks(self, snapshot: FleetSnapshot) -> Sequence[TaskView] | None:
        """The tasks to plan (None: the snapshot's open, unassigned ones; the clairvoyant
        variant adds the tasks still to come)."""
        return None

    def _routes(self, inst: RoutingInstance) -> list[tuple[int, ...]]:
        key = self._solve_key(inst)
        if key != self._key or not self._plan:
            previous = self._previous_routes(inst)
            plan = None
            if inst.tasks:
                plan = self._solve(inst, previous)
                self.solves += 1
            # No solution within the limit (a loaded machine): keep the last plan's routes.
            routes = list(plan.routes) if plan is not None else [tuple(r) for r in previous]
            self._plan = {s.vehicle_id: self._ids(inst, r) for s, r in zip(inst.starts, routes, strict=True)}
            self._key = key
            return routes
        return self._previous_routes(inst)

    @staticmethod
    def _solve_key(inst: RoutingInstance) -> SolveKey:
        """What a solve depends on that changes between epochs: the open tasks, and each free
        vehicle with its energy budget in steps of 2 % of the largest charged budget. The
        budget is in it because a vehicle that frees up again after a charge, with nothing
        else changed, must be planned with its new charge (without it, the plan that had no
        route for it, for lack of energy, was reused and the vehicle idled to the end)."""
        quantum_j = 0.02 * max(float(inst.charge_budget_j.max(initial=0.0)), 1.0)
        free = frozenset(
            (s.vehicle_id, int(float(inst.energy_budget_j[k]) // quantum_j))
            for k, s in enumerate(inst.starts)
            if s.free
        )
        return frozenset(t.id for t in inst.tasks), free

    def _solve(self, inst: RoutingInstance, previous: Sequence[Sequence[int]]) -> SolvedPlan | None:
        """One solve of the epoch's instance, warm-started from `previous` (the hook another
        solver overrides: `pyvrp` re-uses this rolling horizon with PyVRP)."""
        copies = self.config.station_copies if self.config.charge == "visits" else 0
        return solve_instance(
            inst, self.config.limit_s, self.config.cost, copies, previous, self.config.search
        )

    @staticmethod
    def _ids(inst: RoutingInstance, route: Sequence[int]) -> tuple[str, ...]:
        return tuple(inst.task_of(x).id if inst.is_task(x) else "@" + inst.station_of(x).id for x in route)

    def _previous_routes(self, inst: RoutingInstance) -> list[tuple[int, ...]]:
        """The last plan in this instance's node numbers, without what no longer exists."""
        station_node = {s.id: inst.station_nodes.start + i for i, s in enumerate(inst.stations)}
        task_ids = {t.id for t in inst.tasks}
        out = []
        for s in inst.starts:
            route = []
            for item in self._plan.get(s.vehicle_id, ()):
                if item.startswith("@"):
                    if item[1:] in station_node:
                        route.append(station_node[item[1:]])
                elif item in task_ids:
                    route.append(inst.node_of_task(item))
            out.append(tuple(route))
        return out

    def _speed(self, inst: RoutingInstance, k: int, route: Sequence[int]) -> SpeedLevel:
        if self.config.speed == "fast":
            return SpeedLevel.FAST
        if self.config.speed == "cruise" or not route or not inst.is_task(route[0]):
            return SpeedLevel.CRUISE
        # Planned at fast; flying this leg at cruise instead delays every later visit by the
        # difference, so the route's tightest slack, less that delay, decides (the slack rule).
        sched = schedule_route(inst, k, route)
        slack = min(
            float(inst.window_close_s[node]) - arrive
            for node, arrive in zip(route, sched.arrival_s, strict=False)
        )
        fast = flies_fast(slack, self._cruise_delay_s(inst, k, route[0]), self.config.fast_slack_s)
        return SpeedLevel.FAST if fast else SpeedLevel.CRUISE

    def _cruise_delay_s(self, inst: RoutingInstance, k: int, node: int) -> float:
        start, task = inst.starts[k], inst.task_of(node)
        spec = spec_costs(self._spec) if self._spec is not None else None
        if spec is None:
            return 0.0
        # numpy's legs, as the instance's matrices are computed (`leg_time_s`, the scalar
        # form the allocator uses, can differ from it in the last bit).
        cruise_s, fast_s = (
            float(
                leg_durations_s(
                    np.array(start.east_m),
                    np.array(start.north_m),
                    np.array(task.east_m),
                    np.array(task.north_m),
                    airspeed,
                    self._wind[0],
                    self._wind[1],
                )[0]
            )
            for airspeed in (spec.cruise_airspeed_m_s, spec.max_airspeed_m_s)
        )
        return cruise_delay_s(cruise_s, fast_s, self.routing_config.time_margin)


OPTIONS = (
    "limit",
    "search",
    "speed",
    "fast_slack",
    "cost",
    "charge",
    "copies",
    "reserve",
    "energy_margin",
    "time_margin",
)


def config_from_options(options: Mapping[str, str], policy: str = "ortools") -> OrtoolsConfig:
    check_known(options, OPTIONS, policy)
    base = OrtoolsConfig()
    r = base.routing
    routing = RoutingConfig(
        reserve_soc=get_float(options, "reserve", r.reserve_soc, min_value=0.0, max_value=0.5),
        energy_margin=get_float(options, "energy_margin", r.energy_margin, min_value=1.0, max_value=3.0),
        time_margin=get_float(options, "time_margin", r.time_margin, min_value=1.0, max_value=3.0),
        charge_target_soc=r.charge_target_soc,
    )
    return OrtoolsConfig(
        limit_s=get_float(options, "limit", base.limit_s, min_value=0.01, max_value=600.0),
        search=get_choice(options, "search", base.search, ("descent", "gls")),
        speed=get_choice(options, "speed", base.speed, ("cruise", "fast", "slack")),
        fast_slack_s=get_float(options, "fast_slack", base.fast_slack_s, min_value=0.0),
        cost=get_choice(options, "cost", base.cost, ("time", "energy")),
        charge=get_choice(options, "charge", base.charge, ("rule", "visits")),
        station_copies=get_int(options, "copies", base.station_copies, min_value=1),
        routing=routing,
    )


def make_policy(options: Mapping[str, str]) -> OrtoolsPolicy:
    """`ortools[:limit=S,speed=cruise|fast|slack,fast_slack=S,cost=time|energy,charge=rule|visits,
    copies=K,reserve=SOC,energy_margin=X,time_margin=X]`."""
    return OrtoolsPolicy(config_from_options(options))
