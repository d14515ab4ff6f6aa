"""`pyvrp`: the `ortools` rolling horizon, each epoch's instance solved with PyVRP instead.

PyVRP (an open VRPTW solver: hybrid genetic search / iterated local search) gets the
same shared instance (`policies.planning.routing`) as OR-Tools, written as a
prize-collecting VRPTW:

- **clients** are the open unassigned tasks, optional (`required=False`) with a prize
  above any one task's detour cost, so the solver serves as many as it can before it minimises
  cost; their time windows are on arrival, [release, deadline − service], relative to
  now; the service duration is the task's hover;
- **depots**: one start depot per vehicle, where and when it is expected free (a busy
  vehicle enters at its expected free time, `tw_early = start_late`), and one end depot
  standing for "the quickest station": every route ends there;
- **energy is the distance**: the distance matrix holds the instance's chemical energy
  of each arc (units of 10 J; the leg, climb and landing, the hover at the arc's tail,
  and on the arc into the end the last hover and the way home to the quickest station
  with greedy's margin), so a route's distance is the energy it draws and the vehicle
  type's `max_distance` is the charge above the reserve: a planned route keeps the way
  home in hand. (Routing.py charges each hover on the arc leaving the task; on a route
  the sum is the same as charging it on the incoming arc.)
- the **objective** is energy (`cost=energy`, the default: `unit_distance_cost`) or
  flight time (`cost=time`: `unit_duration_cost`) after the prizes.

Recharging inside a route is not modelled (PyVRP's reloads refill load, not distance):
charging follows greedy's rule as `ortools`' default does. Everything else — which
vehicles are sent, commitments for busy vehicles, plan reuse when nothing changed,
the speed rule, the idle rule — is `OrtoolsPolicy`'s (this class overrides its solve).
Each solve stops after `limit` seconds (`MaxRuntime`), or after `iters` iterations when
given (deterministic: tests and reproducible runs); the seed is the episode's plus the
solve count. A returned route that the instance's own schedule finds infeasible is cut
to its feasible prefix.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pyvrp import (
    Activity,
    ActivityType,
    Client,
    Depot,
    Location,
    PenaltyParams,
    ProblemData,
    Route,
    Solution,
    VehicleType,
)
from pyvrp import solve as pyvrp_solve
from pyvrp.solve import SolveParams
from pyvrp.stop import MaxIterations, MaxRuntime, StoppingCriterion

from policies.baselines.ortools_policy import OrtoolsConfig, OrtoolsPolicy, SolvedPlan
from policies.options import check_known, get_choice, get_float, get_int
from policies.planning.margins import RoutingConfig
from policies.planning.routing import RoutingInstance, schedule_route

ENERGY_UNIT_J = 10.0
# A task's prize: above any one task's detour cost (a vehicle's whole budget, < 30 000 energy
# units at 80 Wh; an episode's seconds), so serving a task comes first — yet not so far above
# that an infeasible route (a late arrival, an over-spent budget: penalised per unit by PyVRP,
# up to MAX_PENALTY) becomes worth its prize. With 10^7 PyVRP returned time-warped routes on
# temporal (validation seeds): their penalty stayed below the prize.
PRIZE = 100_000
MAX_PENALTY = 1e9
_UNREACHABLE = 1_000_000_000  # an arc that cannot be flown

I64 = NDArray[np.int64]


@dataclass(frozen=True)
class PyvrpData:
    """A PyVRP instance of a `RoutingInstance` and how to read its clients back."""

    data: ProblemData
    task_nodes: tuple[int, ...]  # client c is instance node task_nodes[c]
    unservable: tuple[int, ...]  # task nodes whose window closed: left out of the instance


def _int_matrix(values: NDArray[np.float64], unit: float) -> I64:
    out = np.where(np.isfinite(values), np.ceil(values / unit), _UNREACHABLE)
    out = np.minimum(out, _UNREACHABLE).astype(np.int64)
    np.fill_diagonal(out, 0)
    return out


def build_pyvrp_data(inst: RoutingInstance, cost: str = "energy") -> PyvrpData:
    """Locations: the starts, the servable tasks, the end; depots: each start and the end."""
    nv, now = inst.n_vehicles, inst.time_s
    open_s = np.maximum(0, np.ceil(inst.window_open_s - now))
    close_s = np.floor(np.minimum(inst.window_close_s - now, 1e12))
    servable = [j for j in inst.task_nodes if close_s[j] >= open_s[j]]
    unservable = tuple(j for j in inst.task_nodes if close_s[j] < open_s[j])
    nodes = np.array([*range(nv), *servable, inst.end_node], dtype=np.int64)
    sub = np.ix_(nodes, nodes)
    distance = _int_matrix(inst.energy_j[sub], ENERGY_UNIT_J)
    duration = _int_matrix(inst.travel_s[sub], 1.0)
    locations = [Location(0.0, 0.0) for _ in nodes]  # positions live in the matrices
    end_loc = len(nodes) - 1
    depots = [*(Depot(k) for k in range(nv)), Depot(end_loc)]
    clients = [
        Client(
            nv + c,
            service_duration=math.ceil(float(inst.service_s[j])),
            tw_early=int(open_s[j]),
            tw_late=int(close_s[j]),
            prize=PRIZE,
            required=False,
        )
        for c, j in enumerate(servable)
    ]
    vehicle_types = []
    for k, start in enumerate(inst.starts):
        t0 = max(0, round(start.time_s - now))
        vehicle_types.append(
            VehicleType(
                1,
                start_depot=k,
                end_depot=nv,
                tw_early=t0,
                start_late=t0,
                max_distance=int(max(0.0, float(inst.energy_budget_j[k])) // ENERGY_UNIT_J),
                unit_distance_cost=1 if cost == "energy" else 0,
                unit_duration_cost=1 if cost == "time" else 0,
            )
        )
    # PyVRP's stubs type a matrix as ndarray[int]; ours are int64 arrays, which it reads.
    matrices: tuple[Any, Any] = (distance, duration)
    data = ProblemData(locations, clients, depots, vehicle_types, [matrices[0]], [matrices[1]])
    return PyvrpData(data, tuple(servable), unservable)


def _initial(pd: PyvrpData, previous: Sequence[Sequence[int]]) -> Solution | None:
    """The last plan (its tasks that are still servable) as a starting solution."""
    client_of = {node: c for c, node in enumerate(pd.task_nodes)}
    routes = []
    for k, route in enumerate(previous):
        visits = [Activity(ActivityType.CLIENT, client_of[x]) for x in route if x in client_of]
        if visits:
            routes.append(Route(pd.data, visits, k))
    if not routes:
        return None
    try:
        return Solution(pd.data, routes)
    except (ValueError, IndexError):  # a stale plan PyVRP refuses: start from scratch
        return None


def _feasible_prefix(inst: RoutingInstance, k: int, route: tuple[int, ...]) -> tuple[int, ...]:
    while route and not schedule_route(inst, k, route).feasible:
        route = route[:-1]
    return route


def solve_pyvrp(
    inst: RoutingInstance,
    stop: StoppingCriterion,
    seed: int = 0,
    cost: str = "energy",
    previous: Sequence[Sequence[int]] | None = None,
) -> SolvedPlan:
    """One PyVRP solve of the instance: a route per start (instance nodes), feasible."""
    empty = tuple(() for _ in inst.starts)
    if inst.n_vehicles == 0:
        return SolvedPlan(empty, 0, tuple(inst.task_nodes))
    pd = build_pyvrp_data(inst, cost)
    if not pd.task_nodes:
        return SolvedPlan(empty, 0, tuple(inst.task_nodes))
    initial = _initial(pd, previous) if previous else None
    params = SolveParams(penalty=PenaltyParams(max_penalty=MAX_PENALTY))
    result = pyvrp_solve(
        pd.data,
        stop,
        seed=seed,
        collect_stats=False,
        display=False,
        params=params,
        initial_solution=initial,
    )
    routes: list[tuple[int, ...]] = [() for _ in inst.starts]
    for r in result.best.routes():
        k = int(r.vehicle_type())
        routes[k] = tuple(pd.task_nodes[a.idx] for a in r if a.is_client())
    if not result.best.is_feasible():
        routes = [_feasible_prefix(inst, k, route) for k, route in enumerate(routes)]
    served = {x for route in routes for x in route}
    dropped = tuple(j for j in inst.task_nodes if j not in served)
    objective = int(result.cost()) if math.isfinite(result.cost()) else -1
    return SolvedPlan(tuple(routes), objective, dropped)


@dataclass(frozen=True)
class PyvrpConfig:
    limit_s: float = 0.2
    iterations: int | None = None  # a deterministic stop instead of the time limit
    cost: str = "energy"  # energy | time


class PyvrpPolicy(OrtoolsPolicy):
    """`OrtoolsPolicy`'s rolling horizon, each solve done by PyVRP."""

    name = "pyvrp"

    def __init__(self, config: PyvrpConfig, rolling: OrtoolsConfig) -> None:
        self.pyvrp_config = config
        self._seed = 0
        super().__init__(rolling)

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._seed = seed

    def _solve(self, inst: RoutingInstance, previous: Sequence[Sequence[int]]) -> SolvedPlan | None:
        cfg = self.pyvrp_config
        stop: StoppingCriterion = (
            MaxIterations(cfg.iterations) if cfg.iterations is not None else MaxRuntime(cfg.limit_s)
        )
        seed = (self._seed * 1_000_003 + self.solves) % (2**31)
        return solve_pyvrp(inst, stop, seed, cfg.cost, previous)


OPTIONS = ("limit", "iters", "cost", "speed", "fast_slack", "reserve", "energy_margin", "time_margin")


def make_policy(options: Mapping[str, str]) -> PyvrpPolicy:
    """`pyvrp[:limit=S,iters=K,cost=energy|time,speed=cruise|fast|slack,fast_slack=S,
    reserve=SOC,energy_margin=X,time_margin=X]`."""
    check_known(options, OPTIONS, "pyvrp")
    base = PyvrpConfig()
    r = RoutingConfig()
    routing = RoutingConfig(
        reserve_soc=get_float(options, "reserve", r.reserve_soc, min_value=0.0, max_value=0.5),
        energy_margin=get_float(options, "energy_margin", r.energy_margin, min_value=1.0, max_value=3.0),
        time_margin=get_float(options, "time_margin", r.time_margin, min_value=1.0, max_value=3.0),
    )
    limit = get_float(options, "limit", base.limit_s, min_value=0.01, max_value=600.0)
    iters = get_int(options, "iters", 0, min_value=1) if "iters" in options else None
    config = PyvrpConfig(limit, iters, get_choice(options, "cost", base.cost, ("energy", "time")))
    rolling = OrtoolsConfig(
        limit_s=limit,
        # The same speed rule as `ortools` by default (fast where the slack needs it): with
        # cruise, its old default, every leg was planned and flown slow and temporal's
        # tight windows cost it 0.12 of completion against ortools (docs/baselines.md).
        speed=get_choice(options, "speed", OrtoolsConfig().speed, ("cruise", "fast", "slack")),
        fast_slack_s=get_float(options, "fast_slack", 60.0, min_value=0.0),
        routing=routing,
    )
    return PyvrpPolicy(config, rolling)
