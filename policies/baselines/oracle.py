"""`oracle`: a clairvoyant plan — every task of the episode known at t = 0, solved once.

The simulator calls `plan_episode(scenario)` once before the first decision (the
`ClairvoyantPolicy` protocol of `policies.interface`; no online policy has it). The
oracle builds the shared routing instance (`policies.planning.routing`) over *all* the
episode's tasks, with every vehicle at its initial place and charge, and solves it once
with OR-Tools (`policies.baselines.ortools_policy.RoutingModel`) for `limit` seconds
(60 s by default): time windows, the energy dimension with the way home, dropped tasks
penalised, and station visits inside routes (`copies` copies of each station per
vehicle; a visit refills the charge to greedy's target and lasts the charge time from
the reserve), so a vehicle flies several trips.

What the plan relaxes (so its planned value is **not** an upper bound — and being a
heuristic search with a time limit, not a proven optimum, it would not be one anyway;
it is a strong plan with hindsight):

- pads: station capacity and queues are not modelled (any number of vehicles charge at
  once); the charge time is the full reserve-to-target charge, whatever the arrival soc;
- waiting: a vehicle may not leave for a task before its release (it cannot be sent to
  an unreleased task); the solve has that rule exactly (`depart_after_release`). The
  hover while waiting for a release is not charged to the energy budget; in flight a
  vehicle that cannot afford the hover lands at a station meanwhile. The plan is then
  checked visit by visit with `schedule_route` (the rounded integer model can be off by
  a second) and what breaks a window or the budget is dropped;
- wind: legs in the mean wind with greedy's margins; the gusts are not known.

`planned` (after `plan_episode`) holds the planned value: tasks in the raw solve and in
the repaired plan. Flying it (`decide`): each free vehicle takes the next item of its
route — a task once it is released (it holds until then, landing at a station first if
hovering would cost charge it does not have), skipped when it is taken, gone, or no
longer reachable in time or energy; a station visit as a Charge. With its route done it
follows greedy's idle rule (land, top up).
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from mock_vehicle.physics.battery import usable_capacity_wh
from mock_vehicle.physics.charging import charge_time_s
from mock_vehicle.physics.leg import J_PER_WH
from mock_vehicle.scenarios.model import Scenario
from policies.baselines.ortools_policy import OrtoolsConfig, OrtoolsPolicy, RoutingModel, SolvedPlan
from policies.estimates import spec_costs
from policies.interface import (
    Charge,
    FleetArrays,
    FleetSnapshot,
    Hold,
    MacroAction,
    Serve,
    SpeedLevel,
    StationView,
    TaskView,
    VehicleStatus,
    VehicleView,
)
from policies.options import check_known, get_choice, get_float, get_int
from policies.planning.idle import idle_action
from policies.planning.margins import RoutingConfig
from policies.planning.routing import RoutingInstance, build_instance, schedule_route
from policies.planning.starts import VehicleStart, expected_start

log = logging.getLogger(__name__)

_STATION = "@"  # route items: a task id, or "@" + a station id
MAX_TRIPS = 8


@dataclass(frozen=True)
class OracleConfig:
    limit_s: float = 60.0
    station_copies: int = 3
    method: str = "trips"  # trips | visits | rolling (see the module docstring)
    trip_s: float = 900.0  # trips: the longest trip, so that vehicles charge and go again
    replan_limit_s: float = 0.5
    lookahead_s: float = math.inf  # replan: plan the tasks released within this many seconds
    routing: RoutingConfig = field(default_factory=RoutingConfig)


@dataclass(frozen=True)
class PlannedValue:
    """What the plan promises: tasks served by the raw solve and by the repaired plan."""

    tasks_total: int
    tasks_solved: int
    tasks_planned: int
    station_visits: int
    solve_s: float

    @property
    def planned_completion(self) -> float:
        return self.tasks_planned / self.tasks_total if self.tasks_total else 1.0


def scenario_snapshot(scenario: Scenario) -> FleetSnapshot:
    """The fleet at t = 0 as a snapshot, with every task of the episode (released or not)."""
    spec = scenario.fleet.spec
    stations = tuple(
        StationView(s.id, s.east_m, s.north_m, s.pads, 0, 0, s.charge_power_w, s.swap_time_s, s.cv_knee_soc)
        for s in scenario.stations
    )

    def at_station(e: float, n: float) -> str | None:
        return next((s.id for s in stations if abs(s.east_m - e) < 1.0 and abs(s.north_m - n) < 1.0), None)

    views = [
        VehicleView(
            v.id,
            v.east_m,
            v.north_m,
            0.0,
            v.soc,
            v.state_of_health,
            usable_capacity_wh(spec.battery, v.state_of_health),
            VehicleStatus.LANDED,
            True,
            station_id=at_station(v.east_m, v.north_m),
        )
        for v in scenario.fleet.vehicles
    ]
    tasks = tuple(
        TaskView(
            t.id,
            t.east_m,
            t.north_m,
            t.release_s,
            t.deadline_s,
            t.service_s,
            t.priority,
            service_landed=t.service_mode == "landed",
        )
        for t in sorted(scenario.tasks, key=lambda t: (t.release_s, t.id))
    )
    return FleetSnapshot(
        time_s=0.0,
        fleet=FleetArrays.from_views(views),
        tasks=tasks,
        stations=stations,
        spec=spec,
        wind_east_m_s=scenario.wind.mean_east_m_s,
        wind_north_m_s=scenario.wind.mean_north_m_s,
        gust_std_m_s=scenario.wind.gust_std_m_s,
    )


def repair_route(inst: RoutingInstance, k: int, route: Sequence[int], hover_wait_w: float = 0.0) -> list[int]:
    """The longest prefix-greedy sub-route that `schedule_route` accepts: each visit is kept
    only if the route so far still meets every window, the budget and the way home."""
    kept: list[int] = []
    for node in route:
        if inst.is_station(node) and (not kept or inst.is_station(kept[-1])):
            continue  # a charge right after a charge (or first, at a full start) adds nothing
        if schedule_route(inst, k, [*kept, node], hover_wait_w).feasible:
            kept.append(node)
    while kept and inst.is_station(kept[-1]):
        kept.pop()  # a last charge serves no task
    return kept


class OraclePolicy:
    """Clairvoyant: plans the whole episode once in `plan_episode`, then flies the plan."""

    name = "oracle"

    def __init__(self, config: OracleConfig | None = None) -> None:
        self.config = config or OracleConfig()
        self.idle_config = self.config.routing.greedy_config()  # the idle (charging) rule's margins
        self.reset(0)

    def reset(self, seed: int) -> None:
        self.routes: dict[str, deque[str]] = {}
        self.planned: PlannedValue | None = None
        self._releases: dict[str, float] = {}
        self._rolling: ClairvoyantRolling | None = None

    # ---- the plan

    def plan_episode(self, scenario: Scenario) -> None:
        started = time.perf_counter()
        snap = scenario_snapshot(scenario)
        self._releases = {t.id: t.release_s for t in snap.tasks}
        inst = build_instance(snap, self.config.routing, tasks=snap.tasks)
        method = self.config.method
        if method == "rolling":
            self._rolling = ClairvoyantRolling(
                OrtoolsConfig(limit_s=self.config.replan_limit_s, routing=self.config.routing),
                snap.tasks,
                self.config.lookahead_s,
            )
            seeded = self._rolling.seed_plan(inst, self.config.limit_s)
            routes0 = seeded.routes if seeded is not None else ()
            served = sum(1 for r in routes0 for x in r if inst.is_task(x))
            self.planned = PlannedValue(len(inst.tasks), served, served, 0, time.perf_counter() - started)
        elif method == "trips":
            items, solved = self._plan_trips(snap, inst, started + self.config.limit_s)
            self.routes = {vid: deque(r) for vid, r in items.items()}
            self.planned = PlannedValue(
                tasks_total=len(inst.tasks),
                tasks_solved=solved,
                tasks_planned=sum(1 for r in items.values() for x in r if not x.startswith(_STATION)),
                station_visits=sum(1 for r in items.values() for x in r if x.startswith(_STATION)),
                solve_s=time.perf_counter() - started,
            )
        else:
            self._plan_visits(inst, started)
        log.info("oracle plan: %s", self.planned)

    def _plan_visits(self, inst: RoutingInstance, started: float) -> None:
        """One model with station visits inside routes and pad capacity."""
        model = RoutingModel(inst, "time", self.config.station_copies, depart_after_release=True)
        plan = model.solve(self.config.limit_s)
        raw = plan.routes if plan is not None else tuple(() for _ in inst.starts)
        routes = [repair_route(inst, k, r) for k, r in enumerate(raw)]
        self.routes = {
            s.vehicle_id: deque(
                inst.task_of(x).id if inst.is_task(x) else _STATION + inst.station_of(x).id for x in r
            )
            for s, r in zip(inst.starts, routes, strict=True)
        }
        self.planned = PlannedValue(
            tasks_total=len(inst.tasks),
            tasks_solved=sum(1 for r in raw for x in r if inst.is_task(x)),
            tasks_planned=sum(1 for r in routes for x in r if inst.is_task(x)),
            station_visits=sum(1 for r in routes for x in r if inst.is_station(x)),
            solve_s=time.perf_counter() - started,
        )

    def _plan_trips(
        self, snap: FleetSnapshot, inst0: RoutingInstance, deadline: float
    ) -> tuple[dict[str, list[str]], int]:
        """Trip by trip: route every vehicle on one charge over the tasks left, then send each
        to charge at the station it reaches first (pads booked first come, first served, the
        charge from its planned arrival soc), and route the next trip from there."""
        cfg = self.config.routing
        hover_w = spec_costs(snap.spec).hover_w
        remaining = list(snap.tasks)
        starts = list(inst0.starts)
        items: dict[str, list[str]] = {s.vehicle_id: [] for s in starts}
        pads = {st.id: [0.0] * st.pads for st in snap.stations}
        solved = 0
        # Enough trips to reach the last deadline even when some start late.
        last_deadline = max((t.deadline_s for t in remaining), default=0.0)
        trips = max(MAX_TRIPS, 2 * math.ceil(last_deadline / self.config.trip_s))
        for trip in range(trips):
            if not remaining:
                break
            starts = self._wait_for_releases(starts, remaining)
            inst = build_instance(snap, cfg, tasks=remaining, starts=starts)
            share = max(0.05, (deadline - time.perf_counter()) / (trips - trip))
            model = RoutingModel(inst, "time", 0, depart_after_release=True, max_span_s=self.config.trip_s)
            plan = model.solve(share)
            if plan is None:
                break
            solved += sum(1 for r in plan.routes for x in r if inst.is_task(x))
            served: set[str] = set()
            next_starts = []
            for k, start in enumerate(starts):
                route = repair_route(inst, k, plan.routes[k], hover_w)
                items[start.vehicle_id].extend(inst.task_of(x).id for x in route)
                served.update(inst.task_of(x).id for x in route)
                nxt = self._recharged(snap, inst, k, route, hover_w, pads)
                if nxt is not None and nxt.station_id is not None:
                    items[start.vehicle_id].append(_STATION + nxt.station_id)
                next_starts.append(nxt if nxt is not None else start)
            if not served and next_starts == self._wait_for_releases(next_starts, remaining):
                break  # nothing served, and no later start would reach more
            remaining = [t for t in remaining if t.id not in served]
            starts = next_starts
        for seq in items.values():
            while seq and seq[-1].startswith(_STATION):
                seq.pop()  # a last charge serves no task
        return items, solved

    def _wait_for_releases(
        self, starts: list[VehicleStart], remaining: Sequence[TaskView]
    ) -> list[VehicleStart]:
        """Starts moved on in time (waiting where they are) when the next release is more than
        half a trip away: a trip spans at most `trip_s` from its start, so a fleet that
        entered it long before the first release would plan an empty trip and stop there
        (an instance whose tasks all appear late, a vehicle left idle by the last trip)."""
        if not remaining:
            return starts
        begin = min(t.release_s for t in remaining) - 0.5 * self.config.trip_s
        return [replace(s, time_s=begin) if s.time_s < begin else s for s in starts]

    @staticmethod
    def _recharged(
        snap: FleetSnapshot,
        inst: RoutingInstance,
        k: int,
        route: Sequence[int],
        hover_w: float,
        pads: dict[str, list[float]],
    ) -> VehicleStart | None:
        """Start k after its route and a charge (None: nothing to charge for)."""
        start, cfg = inst.starts[k], inst.config
        cap_j = start.capacity_wh * J_PER_WH
        if route:
            sched = schedule_route(inst, k, route, hover_w)
            last = route[-1]
            ready = sched.arrival_s[-1] + float(inst.service_s[last])
            left_j = sched.energy_left_j[-1]
        else:
            if start.soc >= cfg.charge_target_soc - 0.01:
                return None
            last, ready, left_j = k, start.time_s, float(inst.energy_budget_j[k])
        best: tuple[float, int] | None = None
        for node in inst.station_nodes:
            arrive = ready + float(inst.travel_s[last, node])
            if math.isfinite(arrive) and (best is None or arrive < best[0]):
                best = (arrive, node)
        if best is None:
            return None
        arrive, node = best
        station = inst.station_of(node)
        target = float(inst.station_target_soc[node - inst.station_nodes.start])
        soc = min(1.0, max(0.0, cfg.reserve_soc + (left_j - float(inst.energy_j[last, node])) / cap_j))
        free = pads[station.id]
        p = int(np.argmin(free))
        begin = max(arrive, free[p])
        done = begin + charge_time_s(
            soc,
            min(target, 0.99) if station.swap_time_s is None else target,
            start.capacity_wh,
            station.charger,
        )
        free[p] = done
        return VehicleStart(
            start.vehicle_id,
            start.fleet_index,
            False,
            done,
            station.east_m,
            station.north_m,
            0.0,
            max(soc, target),
            start.capacity_wh,
            station.id,
        )

    # ---- flying it

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        if self._rolling is not None:
            return self._rolling.decide(snapshot)
        actions: dict[str, MacroAction] = {}
        claims: dict[str, int] = {}
        for i in np.flatnonzero(snapshot.fleet.free):
            vid = snapshot.fleet.ids[int(i)]
            action = self._next(snapshot, int(i), self.routes.setdefault(vid, deque()), claims)
            if isinstance(action, Charge):
                claims[action.station_id] = claims.get(action.station_id, 0) + 1
            actions[vid] = action
        return actions

    def _next(self, snap: FleetSnapshot, i: int, route: deque[str], claims: dict[str, int]) -> MacroAction:
        view = snap.fleet.view(i)
        open_ids = {t.id: t for t in snap.tasks if t.assigned_to is None}
        while route:
            item = route[0]
            if item.startswith(_STATION):
                route.popleft()
                station = snap.station(item[len(_STATION) :])
                target = 1.0 if station.swap_time_s is not None else self.config.routing.charge_target_soc
                if view.station_id == station.id and not view.airborne and view.soc >= target - 0.01:
                    continue
                return Charge(station.id, target)
            task = open_ids.get(item)
            if task is None:
                if any(t.id == item for t in snap.tasks) or self._released(snap, item):
                    route.popleft()  # taken, or terminal already
                    continue
                return self._wait_for(snap, i, view, item, claims)
            verdict = self._reach(snap, i, task)
            if verdict == "late":
                route.popleft()
                continue
            if verdict == "energy":
                return idle_action(snap, view, True, claims, self.idle_config)
            route.popleft()
            return Serve(task.id, SpeedLevel.CRUISE)
        return idle_action(snap, view, False, claims, self.idle_config)

    def _released(self, snap: FleetSnapshot, task_id: str) -> bool:
        """Released before now. A task released at this very instant may not be in the
        snapshot yet (the world's first epoch at t = 0 comes before the releases at 0): it
        is waited for, not taken for terminal."""
        release = self._releases.get(task_id)
        return release is None or release < snap.time_s - 1e-6

    def _reach(self, snap: FleetSnapshot, i: int, task: TaskView) -> str:
        """'ok', 'late' (cannot make the deadline from here) or 'energy' (not without a charge)."""
        start = expected_start(snap, i, self.config.routing)
        if start is None:
            return "late"
        inst = build_instance(snap, self.config.routing, tasks=[task], starts=[start])
        sched = schedule_route(inst, 0, [inst.node_of_task(task.id)])
        if sched.feasible:
            return "ok"
        return "late" if sched.arrival_s[0] > inst.window_close_s[inst.node_of_task(task.id)] else "energy"

    def _wait_for(
        self, snap: FleetSnapshot, i: int, view: VehicleView, task_id: str, claims: dict[str, int]
    ) -> MacroAction:
        """Hold until the next task's release: hovering only if the charge allows it."""
        release = self._releases[task_id]
        if view.airborne:
            c = spec_costs(snap.spec)
            hover_j = (release - snap.time_s) * c.hover_w * self.config.routing.energy_margin
            spare_j = (view.soc - self.config.routing.reserve_soc) * view.usable_capacity_wh * J_PER_WH
            if not math.isfinite(hover_j) or hover_j > 0.5 * spare_j:
                return idle_action(snap, view, True, claims, self.idle_config)  # land (and charge) meanwhile
        return Hold(until_s=release)


class ClairvoyantRolling(OrtoolsPolicy):
    """The `ortools` rolling horizon, shown the tasks still to come: each epoch plans the open
    tasks and every future one (a vehicle leaves for a task no earlier than its release),
    warm-started from the last plan; charging by greedy's rule."""

    name = "oracle"

    def __init__(self, config: OrtoolsConfig, tasks: Sequence[TaskView], lookahead_s: float) -> None:
        super().__init__(config)
        self.lookahead_s = lookahead_s
        self.future = sorted(tasks, key=lambda t: t.release_s)

    def _plan_tasks(self, snapshot: FleetSnapshot) -> Sequence[TaskView] | None:
        now = snapshot.time_s
        known = [t for t in snapshot.tasks if t.assigned_to is None]
        ahead = now + self.lookahead_s
        return known + [t for t in self.future if now + 1e-6 < t.release_s <= ahead]

    def _solve(self, inst: RoutingInstance, previous: Sequence[Sequence[int]]) -> SolvedPlan | None:
        future = any(t.release_s > inst.time_s + 1e-6 for t in inst.tasks)
        model = RoutingModel(inst, self.config.cost, 0, depart_after_release=future)
        return model.solve(self.config.limit_s, previous, self.config.search)

    def seed_plan(self, inst: RoutingInstance, limit_s: float) -> SolvedPlan | None:
        """The long solve at t = 0; its routes warm-start the first epoch."""
        plan = RoutingModel(inst, self.config.cost, 0, depart_after_release=True).solve(limit_s)
        if plan is not None:
            self._plan = {
                s.vehicle_id: self._ids(inst, r) for s, r in zip(inst.starts, plan.routes, strict=True)
            }
        return plan


OPTIONS = (
    "limit",
    "copies",
    "method",
    "trip",
    "replan_limit",
    "lookahead",
    "reserve",
    "energy_margin",
    "time_margin",
)


def config_from_options(options: Mapping[str, str]) -> OracleConfig:
    check_known(options, OPTIONS, "oracle")
    base = OracleConfig()
    r = base.routing
    return OracleConfig(
        limit_s=get_float(options, "limit", base.limit_s, min_value=0.1, max_value=3600.0),
        station_copies=get_int(options, "copies", base.station_copies, min_value=0),
        method=get_choice(options, "method", base.method, ("trips", "visits", "rolling")),
        trip_s=get_float(options, "trip", base.trip_s, min_value=60.0),
        replan_limit_s=get_float(
            options, "replan_limit", base.replan_limit_s, min_value=0.01, max_value=60.0
        ),
        lookahead_s=get_float(options, "lookahead", base.lookahead_s, min_value=0.0),
        routing=RoutingConfig(
            reserve_soc=get_float(options, "reserve", r.reserve_soc, min_value=0.0, max_value=0.5),
            energy_margin=get_float(options, "energy_margin", r.energy_margin, min_value=1.0, max_value=3.0),
            time_margin=get_float(options, "time_margin", r.time_margin, min_value=1.0, max_value=3.0),
            charge_target_soc=r.charge_target_soc,
        ),
    )


def make_policy(options: Mapping[str, str]) -> OraclePolicy:
    """`oracle[:limit=S,copies=K,method=trips|visits|rolling,replan_limit=S,reserve=SOC,energy_margin=X,time_margin=X]`."""
    return OraclePolicy(config_from_options(options))
