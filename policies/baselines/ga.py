"""`ga` and `ga-replan`: a genetic algorithm (DEAP) that assigns and orders tasks per vehicle.

The plan covers the tasks known at the start: those open at the first decision epoch
that has any (t = 0 for a static scenario, e.g. an E-VRPTW instance imported with
`--release zero`). It is built on the shared routing instance
(`policies.planning.routing`: every vehicle at its expected free time, place and
charge; legs in the mean wind at cruise; greedy's margins, reserve and way home), so
its times and energies are the project's estimates (`policies.estimates`).

Encoding (random keys): one float per task in [0, V) for V vehicles; the integer part
names the vehicle, the order of the keys is the order of the visits. Decoding walks
each vehicle's tasks in order, like `routing.schedule_route`: a task joins the route
when it can be reached within its window with the way home still in hand; when the
energy is what stops it, the **charging rule** inserts the station that gets the
vehicle there earliest (a visit charges to greedy's target and lasts the charge time
from the reserve); a task reachable neither way is left out. Fitness, compared
lexicographically: tasks served (more is better), then the planned chemical energy
(less is better). Evolution: tournament selection (3), two-point crossover, Gaussian
mutation of the keys (clamped to [0, V)), elitism (2), `population` × `generations`
(stopping early after 10 generations without a better best);
the initial population holds the greedy-insertion individual (each task in deadline
order to the vehicle that reaches it earliest) and random ones.

`ga` flies its plan as is: a free vehicle takes the next item of its route (Serve a
task, or Charge at a planned station), skipping a task that is gone or taken; with its
route done it follows greedy's idle rule (land, top up). Tasks released later are never
planned. `ga-replan` (`replan=true`) evolves a new plan whenever open tasks appear that
the plan does not know, warm-started from the current plan (its individual, and
mutated copies of it, seed the population) for `replan_generations` generations.

Randomness: DEAP's operators draw from Python's `random`; each run seeds it from
(`seed` option, the episode seed of `reset`, the run's index) and restores the global
state afterwards, so an episode is reproducible and nothing else is disturbed.
"""

from __future__ import annotations

import math
import random
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from deap import base, tools  # type: ignore[import-untyped]

from policies.interface import Charge, FleetSnapshot, MacroAction, Serve, SpeedLevel
from policies.options import check_known, get_bool, get_int
from policies.planning.idle import idle_action
from policies.planning.margins import RoutingConfig
from policies.planning.routing import RoutingInstance, build_instance, commitment_for
from policies.planning.starts import Commitment

TOURNAMENT = 3
ELITE = 2
CX_PROB = 0.7
MUT_PROB = 0.4
MUT_SIGMA = 0.5  # in vehicles: a mutated key often moves a task to a neighbouring vehicle
MUT_INDPB = 0.15
STALL_GENERATIONS = 10  # stop early after this many generations without a better best
EPS = 1e-6
_STATION = "@"  # plan items: a task id, or "@" + a station id


@dataclass(frozen=True)
class GaConfig:
    population: int = 30
    generations: int = 60
    seed: int = 0
    replan: bool = False
    replan_generations: int = 10
    routing: RoutingConfig = field(default_factory=RoutingConfig)

    def __post_init__(self) -> None:
        if self.population < 2:
            raise ValueError(f"population must be at least 2, got {self.population}")
        if self.generations < 0 or self.replan_generations < 0:
            raise ValueError("generations must not be negative")


@dataclass(frozen=True)
class Decoded:
    """A decoded individual: routes (instance nodes per start), tasks served, planned energy (J)."""

    routes: tuple[tuple[int, ...], ...]
    served: int
    energy_j: float


class _Fitness(base.Fitness):  # type: ignore[misc]
    weights = (1.0, -1.0)  # tasks served, planned energy


class _Individual(list[float]):
    def __init__(self, keys: Sequence[float]) -> None:
        super().__init__(keys)
        self.fitness = _Fitness()


# ---------------------------------------------------------------- decoding


@dataclass(frozen=True)
class _Tables:
    """The instance's matrices as nested lists: decoding reads them element by element."""

    travel: list[list[float]]
    energy: list[list[float]]
    service: list[float]
    w_open: list[float]
    w_close: list[float]
    budget: list[float]
    charged: list[float]
    start_s: list[float]
    stations: range
    end: int
    first_task: int

    @classmethod
    def of(cls, inst: RoutingInstance) -> _Tables:
        return cls(
            inst.travel_s.tolist(),
            inst.energy_j.tolist(),
            inst.service_s.tolist(),
            inst.window_open_s.tolist(),
            inst.window_close_s.tolist(),
            inst.energy_budget_j.tolist(),
            inst.charge_budget_j.tolist(),
            [s.time_s for s in inst.starts],
            inst.station_nodes,
            inst.end_node,
            inst.task_nodes.start,
        )

    def visit(self, prev: int, node: int, ready_s: float, left_j: float) -> tuple[float, float] | None:
        """(arrival, energy left) flying prev → node leaving at `ready_s` (not before node's
        window opens), or None if the window is missed or the budget goes negative."""
        arrive = max(ready_s, self.w_open[node]) + self.travel[prev][node]
        left = left_j - self.energy[prev][node]
        if not math.isfinite(arrive) or arrive > self.w_close[node] + EPS or left < -EPS:
            return None
        return arrive, left

    def home_ok(self, node: int, left_j: float) -> bool:
        return left_j - self.energy[node][self.end] >= -EPS


def _decode_vehicle(tab: _Tables, k: int, order: Sequence[int]) -> tuple[list[int], int, float]:
    route: list[int] = []
    prev, ready, left, used, served = k, tab.start_s[k], tab.budget[k], 0.0, 0
    for node in order:
        direct = tab.visit(prev, node, ready, left)
        if direct is not None and tab.home_ok(node, direct[1]):
            route.append(node)
            used += left - direct[1]
            ready, left, prev = direct[0] + tab.service[node], direct[1], node
            served += 1
            continue
        if prev in tab.stations:
            continue  # just charged: a station will not help
        best: tuple[float, int, float, float] | None = None  # (arrival at node, station, left, used)
        for s in tab.stations:
            there = tab.visit(prev, s, ready, left)
            if there is None:
                continue
            then = tab.visit(s, node, there[0] + tab.service[s], tab.charged[k])
            if then is None or not tab.home_ok(node, then[1]) or (best is not None and then[0] >= best[0]):
                continue
            best = (then[0], s, then[1], left - there[1] + tab.charged[k] - then[1])
        if best is None:
            continue
        arrive, s, left, spent = best
        route += [s, node]
        used += spent
        ready, prev = arrive + tab.service[node], node
        served += 1
    if route:
        used += tab.energy[prev][tab.end]
    return route, served, used


def _decode(tab: _Tables, nv: int, keys: Sequence[float]) -> Decoded:
    # Sorted by key, the tasks come grouped by vehicle (⌊key⌋) and in visit order.
    order = sorted(range(len(keys)), key=keys.__getitem__)
    routes: list[tuple[int, ...]] = [()] * nv
    served, energy = 0, 0.0
    i = 0
    while i < len(order):
        k = min(nv - 1, max(0, int(keys[order[i]])))
        j = i
        while j < len(order) and min(nv - 1, max(0, int(keys[order[j]]))) == k:
            j += 1
        route, n, used = _decode_vehicle(tab, k, [tab.first_task + t for t in order[i:j]])
        routes[k] = tuple(route)
        served += n
        energy += used
        i = j
    return Decoded(tuple(routes), served, energy)


def decode(inst: RoutingInstance, keys: Sequence[float]) -> Decoded:
    """Routes of an individual: key ⌊x⌋ is the vehicle, the order of the keys the visit order."""
    return _decode(_Tables.of(inst), inst.n_vehicles, keys)


def _greedy_keys(tab: _Tables, nv: int, n_tasks: int) -> list[float]:
    """Each task, in order of its window's close, to the vehicle that reaches it earliest
    (after the tasks it already has); its key places it after them."""
    state = [(k, tab.start_s[k], tab.budget[k]) for k in range(nv)]
    counts = [0] * nv
    keys = [0.0] * n_tasks
    nodes = range(tab.first_task, tab.first_task + n_tasks)
    for node in sorted(nodes, key=lambda x: tab.w_close[x]):
        best: tuple[float, int, float] | None = None
        for k, (prev, ready, left) in enumerate(state):
            got = tab.visit(prev, node, ready, left)
            if got is not None and tab.home_ok(node, got[1]) and (best is None or got[0] < best[0]):
                best = (got[0], k, got[1])
        j = node - tab.first_task
        if best is None:
            keys[j] = j % nv + 0.999  # left out here; the decoder may fit it with a charge
            continue
        arrive, k, left = best
        state[k] = (node, arrive + tab.service[node], left)
        counts[k] += 1
        keys[j] = k + min(0.998, counts[k] / (n_tasks + 1.0))
    return keys


def plan_keys(inst: RoutingInstance, routes: Mapping[int, Sequence[str]]) -> list[float | None]:
    """Keys that reproduce per-start routes (task ids in order); None for a task in none."""
    first = inst.task_nodes.start
    keys: list[float | None] = [None] * len(inst.tasks)
    for k, items in routes.items():
        tasks = [inst.node_of_task(t) for t in items if t in inst.task_node_of]
        for i, node in enumerate(tasks):
            keys[node - first] = k + (i + 1.0) / (len(tasks) + 1.0)
    return keys


# ---------------------------------------------------------------- evolution


def evolve(
    inst: RoutingInstance,
    config: GaConfig,
    generations: int,
    rng_seed: int,
    warm: Sequence[float | None] | None = None,
) -> Decoded:
    """The best individual after `generations` generations (reproducible for `rng_seed`)."""
    n, nv = len(inst.tasks), inst.n_vehicles
    if n == 0 or nv == 0:
        return Decoded(tuple(() for _ in range(nv)), 0, 0.0)
    saved = random.getstate()
    random.seed(rng_seed)
    try:
        return _evolve(inst, config, generations, warm)
    finally:
        random.setstate(saved)


def _evolve(
    inst: RoutingInstance, config: GaConfig, generations: int, warm: Sequence[float | None] | None
) -> Decoded:
    n, nv = len(inst.tasks), inst.n_vehicles
    high = nv - 1e-9
    tab = _Tables.of(inst)

    memo: dict[tuple[float, ...], tuple[float, float]] = {}

    def evaluate(ind: _Individual) -> None:
        key = tuple(ind)
        got = memo.get(key)
        if got is None:
            d = _decode(tab, nv, ind)
            got = memo[key] = (float(d.served), d.energy_j)
        ind.fitness.values = got

    def clamp(ind: _Individual) -> None:
        for i, x in enumerate(ind):
            ind[i] = min(high, max(0.0, x))

    seeds: list[list[float]] = [_greedy_keys(tab, nv, n)]
    if warm is not None:
        seeds.insert(0, [x if x is not None else random.uniform(0.0, nv) for x in warm])
    pop = [_Individual(s) for s in seeds]
    while len(pop) < config.population:
        if warm is not None and len(pop) < config.population // 2:
            child = _Individual(seeds[0])
            tools.mutGaussian(child, 0.0, MUT_SIGMA, MUT_INDPB)
            clamp(child)
        else:
            child = _Individual([random.uniform(0.0, nv) for _ in range(n)])
        pop.append(child)
    pop = pop[: config.population]
    for ind in pop:
        evaluate(ind)
    best_so_far, stalled = max(ind.fitness for ind in pop), 0
    for _ in range(generations):
        if stalled >= STALL_GENERATIONS:
            break
        elite = tools.selBest(pop, ELITE)
        chosen = tools.selTournament(pop, len(pop) - ELITE, TOURNAMENT)
        offspring = [_Individual(ind) for ind in chosen]
        for a, b in zip(offspring[::2], offspring[1::2], strict=False):
            if n > 1 and random.random() < CX_PROB:
                tools.cxTwoPoint(a, b)
        for ind in offspring:
            if random.random() < MUT_PROB:
                tools.mutGaussian(ind, 0.0, MUT_SIGMA, MUT_INDPB)
                clamp(ind)
        for ind in offspring:
            evaluate(ind)
        pop = [_Individual(e) for e in elite] + offspring
        for ind, e in zip(pop, elite, strict=False):
            ind.fitness.values = e.fitness.values
        best_now = max(ind.fitness for ind in pop)
        stalled = stalled + 1 if not best_now > best_so_far else 0
        best_so_far = max(best_now, best_so_far)
    return _decode(tab, nv, tools.selBest(pop, 1)[0])


# ---------------------------------------------------------------- the policy


class GaPolicy:
    """Plans with the GA once (or on every arrival of unknown tasks), then flies the plan."""

    def __init__(self, config: GaConfig | None = None) -> None:
        self.config = config or GaConfig()
        self.name = "ga-replan" if self.config.replan else "ga"
        self.idle_config = self.config.routing.greedy_config()  # the idle (charging) rule's margins
        self.reset(0)

    def reset(self, seed: int) -> None:
        self.episode_seed = seed
        self.runs = 0
        self.planned = False
        self.known: set[str] = set()
        self.plan: dict[str, deque[str]] = {}
        self.commitments: dict[str, Commitment] = {}
        self.last: Decoded | None = None
        self._inst: RoutingInstance | None = None

    def _rng_seed(self) -> int:
        return int(
            np.random.SeedSequence([self.config.seed, self.episode_seed, self.runs]).generate_state(1)[0]
        )

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        open_tasks = [t for t in snapshot.tasks if t.assigned_to is None]
        unknown = [t for t in open_tasks if t.id not in self.known]
        if open_tasks and (not self.planned or (self.config.replan and unknown)):
            self._plan(snapshot)
        actions: dict[str, MacroAction] = {}
        claims: dict[str, int] = {}
        open_ids = {t.id for t in open_tasks}
        for i in np.flatnonzero(snapshot.fleet.free):
            view = snapshot.fleet.view(int(i))
            action = self._next(snapshot, view.id, open_ids, claims)
            if action is None:
                action = idle_action(snapshot, view, False, claims, self.idle_config)
            if isinstance(action, Charge):
                claims[action.station_id] = claims.get(action.station_id, 0) + 1
            if isinstance(action, Serve):
                open_ids.discard(action.task_id)
            actions[view.id] = action
        return actions

    def _plan(self, snapshot: FleetSnapshot) -> None:
        inst = build_instance(snapshot, self.config.routing, self.commitments)
        warm = None
        generations = self.config.generations
        if self.planned:
            index = {s.vehicle_id: k for k, s in enumerate(inst.starts)}
            warm = plan_keys(inst, {index[v]: list(q) for v, q in self.plan.items() if v in index})
            generations = self.config.replan_generations
        best = evolve(inst, self.config, generations, self._rng_seed(), warm)
        self.runs += 1
        self.planned = True
        self.last = best
        self.known |= {t.id for t in inst.tasks}
        self.plan = {
            s.vehicle_id: deque(
                inst.task_of(x).id if inst.is_task(x) else _STATION + inst.station_of(x).id for x in route
            )
            for s, route in zip(inst.starts, best.routes, strict=True)
        }
        self._inst = inst

    def _next(
        self, snap: FleetSnapshot, vid: str, open_ids: set[str], claims: dict[str, int]
    ) -> MacroAction | None:
        route = self.plan.get(vid)
        view = snap.vehicle(vid)
        while route:
            item = route.popleft()
            if item.startswith(_STATION):
                station = snap.station(item[len(_STATION) :])
                target = 1.0 if station.swap_time_s is not None else self.config.routing.charge_target_soc
                if view.station_id == station.id and not view.airborne and view.soc >= target - 0.01:
                    continue  # charged already where it sits
                return Charge(station.id, target)
            if item in open_ids:
                action = Serve(item, SpeedLevel.CRUISE)
                self._commit(snap, vid, action)
                return action
        return None

    def _commit(self, snap: FleetSnapshot, vid: str, action: Serve) -> None:
        inst = self._inst
        if inst is None or action.task_id not in inst.task_node_of:
            return
        k = inst.start_index(vid)
        if k is not None and inst.starts[k].free and math.isclose(inst.time_s, snap.time_s):
            self.commitments[vid] = commitment_for(inst, k, [inst.node_of_task(action.task_id)], action)


OPTIONS = ("population", "generations", "seed", "replan", "replan_generations")


def config_from_options(options: Mapping[str, str], defaults: GaConfig | None = None) -> GaConfig:
    check_known(options, OPTIONS, "ga")
    base_cfg = defaults or GaConfig()
    return GaConfig(
        population=get_int(options, "population", base_cfg.population, min_value=2),
        generations=get_int(options, "generations", base_cfg.generations, min_value=0),
        seed=get_int(options, "seed", base_cfg.seed),
        replan=get_bool(options, "replan", base_cfg.replan),
        replan_generations=get_int(options, "replan_generations", base_cfg.replan_generations, min_value=0),
        routing=base_cfg.routing,
    )


def make_policy(options: Mapping[str, str]) -> GaPolicy:
    """`ga[:population=P,generations=G,seed=S,replan=true|false,replan_generations=G]`."""
    return GaPolicy(config_from_options(options))
