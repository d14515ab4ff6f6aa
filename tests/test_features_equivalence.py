"""The optimised featurizer and decoder against frozen copies of the code they replaced.

`reference_*` below are the featurize / global_state / select_slots / slots_to_actions of
observation spec v1 as they were before the vectorised rewrite (commit 16cbddd), kept
verbatim apart from their names. The current functions must give the same outputs,
bit for bit, on a few hundred real snapshots (greedy and random-action episodes of every
built-in scenario, several feature configurations). If the observation spec changes on
purpose (OBS_SPEC_VERSION bumped), `test_reference_is_of_the_current_spec` fails until the
reference below is refreshed to the new spec and REFERENCE_OBS_SPEC_VERSION bumped with it:
a spec change must not switch this comparison off unnoticed.
benchmarks/bench_decision.py --reference times these copies.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping

import numpy as np
import pytest
from numpy.typing import NDArray

from mock_vehicle.physics.leg import J_PER_WH
from mock_vehicle.scenarios import generate
from policies import observation as features
from policies.decode import select_slots, slots_to_actions
from policies.estimates import leg_durations_s, spec_costs
from policies.greedy import GreedyPolicy
from policies.interface import Charge, FleetSnapshot, Hold, MacroAction, Serve, SpeedLevel, VehicleStatus
from policies.observation import (
    _BIG_WAIT_S,
    _BUSY_KINDS,
    CLOCK_SCALE_S,
    DISTANCE_SCALE_M,
    OBS_SPEC_VERSION,
    OWN_DIM_BASE,
    STATION_DIM,
    TASK_DIM,
    TIME_SCALE_S,
    WIND_SCALE_M_S,
    FeatureConfig,
    Observation,
    featurize,
    global_state,
)
from policies.sim import EventSimulator

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

REFERENCE_OBS_SPEC_VERSION = 1


def test_reference_is_of_the_current_spec() -> None:
    assert OBS_SPEC_VERSION == REFERENCE_OBS_SPEC_VERSION, (
        f"the observation spec is v{OBS_SPEC_VERSION}, the frozen reference here is "
        f"v{REFERENCE_OBS_SPEC_VERSION}: refresh the reference functions of this file to the new "
        "spec and bump REFERENCE_OBS_SPEC_VERSION"
    )


# ---- the frozen reference (spec v1, before the rewrite) ----------------------------------------


def _reference_expected_wait_s(
    pads: int, busy: int, queue: int, frees: tuple[float, ...], arrive: F64
) -> F64:
    free_now = pads - busy
    if queue < free_now:
        return np.zeros_like(arrive)
    k = queue - free_now
    ordered = sorted(frees)
    if k < len(ordered):
        return np.maximum(0.0, ordered[k] - arrive)
    return np.full_like(arrive, _BIG_WAIT_S)


def reference_featurize(snap: FleetSnapshot, cfg: FeatureConfig) -> Observation:
    c = spec_costs(snap.spec)
    fleet = snap.fleet
    n = len(fleet)
    k_slots, m_slots = cfg.k_tasks, cfg.m_stations
    now = snap.time_s
    we, wn = snap.wind_east_m_s, snap.wind_north_m_s
    obs = np.zeros((n, cfg.obs_dim), dtype=np.float32)
    avail = np.zeros((n, cfg.n_actions), dtype=np.bool_)
    free = fleet.free.copy()
    alive = np.array([s is not VehicleStatus.LOST for s in fleet.status], dtype=np.bool_)
    free &= alive
    open_tasks = [t for t in snap.tasks if t.assigned_to is None]
    n_free = int(free.sum())

    # ---- own state (every agent) ----
    airborne = fleet.alt_m > 0.0
    at_station = np.array([sid is not None for sid in fleet.station_id]) & ~airborne
    busy_kind = np.zeros((n, 4), dtype=np.float32)
    for i, st in enumerate(fleet.status):
        kind = _BUSY_KINDS.get(st)
        if kind is not None and not free[i]:
            busy_kind[i, kind] = 1.0
    own = obs[:, : OWN_DIM_BASE + cfg.id_width]
    own[:, 0] = fleet.soc
    own[:, 1] = fleet.state_of_health
    own[:, 2] = fleet.usable_capacity_wh / snap.spec.battery_capacity_wh
    own[:, 3] = airborne
    own[:, 4] = at_station
    own[:, 5] = free
    own[:, 6:10] = busy_kind
    own[:, 10] = fleet.east_m / DISTANCE_SCALE_M
    own[:, 11] = fleet.north_m / DISTANCE_SCALE_M
    own[:, 12] = we / WIND_SCALE_M_S
    own[:, 13] = wn / WIND_SCALE_M_S
    own[:, 14] = snap.gust_std_m_s / WIND_SCALE_M_S
    own[:, 15] = len(open_tasks) / max(n, 1)
    own[:, 16] = n_free / max(n, 1)
    if cfg.id_width:
        own[np.arange(n), OWN_DIM_BASE + np.arange(n) % cfg.id_width] = 1.0

    avail[~free, cfg.continue_action] = True
    avail[free, cfg.hold_action] = True
    task_slots: list[tuple[str | None, ...]] = [(None,) * k_slots] * n
    station_slots: list[tuple[str | None, ...]] = [(None,) * m_slots] * n
    slot_eta = np.full((n, k_slots), np.inf)
    free_idx = np.flatnonzero(free)

    if free_idx.size:
        fe = fleet.east_m[free_idx]
        fn = fleet.north_m[free_idx]
        soc = fleet.soc[free_idx]
        cap_j = fleet.usable_capacity_wh[free_idx] * J_PER_WH
        climb_s = np.maximum(0.0, c.cruise_alt_m - fleet.alt_m[free_idx]) / c.climb_rate_m_s
        climb_j = climb_s * c.climb_w
        st_e = np.array([s.east_m for s in snap.stations])
        st_n = np.array([s.north_m for s in snap.stations])
        base = OWN_DIM_BASE + cfg.id_width

        # ---- tasks ----
        if open_tasks:
            tk_e = np.array([t.east_m for t in open_tasks])
            tk_n = np.array([t.north_m for t in open_tasks])
            deadline = np.array([t.deadline_s for t in open_tasks])
            release = np.array([t.release_s for t in open_tasks])
            service = np.array([t.service_s for t in open_tasks])
            priority = np.array([t.priority for t in open_tasks], dtype=np.float64)
            home_s, _ = leg_durations_s(
                tk_e[:, None], tk_n[:, None], st_e[None, :], st_n[None, :], c.cruise_airspeed_m_s, we, wn
            )
            exit_j = home_s.min(axis=1) * c.cruise_w + c.landing_j
            leg_s, dist = leg_durations_s(
                fe[:, None], fn[:, None], tk_e[None, :], tk_n[None, :], c.cruise_airspeed_m_s, we, wn
            )
            fast_s, _ = leg_durations_s(
                fe[:, None], fn[:, None], tk_e[None, :], tk_n[None, :], c.max_airspeed_m_s, we, wn
            )
            arrival = now + climb_s[:, None] + leg_s
            slack = deadline[None, :] - arrival - service[None, :]
            on_time = now + climb_s[:, None] + fast_s + service[None, :] <= deadline[None, :]
            travel_j = (climb_j[:, None] + leg_s * c.cruise_w) * cfg.energy_margin
            need_j = travel_j + (service[None, :] * c.hover_w + exit_j[None, :]) * cfg.energy_margin
            avail_j = np.maximum(0.0, soc - cfg.reserve_soc) * cap_j
            reach = need_j <= avail_j[:, None]
            arrive_ok = soc[:, None] - travel_j / cap_j[:, None] >= cfg.arrival_soc_floor
            flyable = np.isfinite(leg_s) & np.isfinite(fast_s)
            feasible = on_time & reach & arrive_ok & flyable
            if not cfg.masking:
                feasible = flyable
            # Rank of this vehicle among the free ones by arrival at each task (0: first there).
            order = np.argsort(np.where(flyable, arrival, np.inf), axis=0, kind="stable")
            rank = np.empty_like(order)
            np.put_along_axis(rank, order, np.arange(order.shape[0])[:, None], axis=0)
            key = np.where(feasible, arrival, arrival + 1e7)
            key = np.where(flyable, key, np.inf)
            n_take = min(k_slots, len(open_tasks))
            top = np.argsort(key, axis=1, kind="stable")[:, :n_take]
            rows = np.arange(free_idx.size)[:, None]
            t_feat = np.zeros((free_idx.size, k_slots, TASK_DIM), dtype=np.float32)
            sel_ok = np.isfinite(key[rows, top])
            t_feat[:, :n_take, 0] = sel_ok
            t_feat[:, :n_take, 1] = (tk_e[top] - fe[:, None]) / DISTANCE_SCALE_M
            t_feat[:, :n_take, 2] = (tk_n[top] - fn[:, None]) / DISTANCE_SCALE_M
            t_feat[:, :n_take, 3] = dist[rows, top] / DISTANCE_SCALE_M
            eta = np.where(sel_ok, arrival[rows, top] - now, 0.0)
            t_feat[:, :n_take, 4] = np.minimum(eta, 3 * TIME_SCALE_S) / TIME_SCALE_S
            t_feat[:, :n_take, 5] = np.clip(np.where(sel_ok, slack[rows, top], 0.0) / TIME_SCALE_S, -3, 3)
            t_feat[:, :n_take, 6] = np.minimum(need_j[rows, top] / np.maximum(avail_j[:, None], 1.0), 3.0)
            t_feat[:, :n_take, 7] = priority[top] / 3.0
            window = np.maximum(deadline - release, 1e-6)
            t_feat[:, :n_take, 8] = np.clip((now - release[top]) / window[top], 0.0, 1.5)
            t_feat[:, :n_take, 9] = rank[rows, top] / max(n_free - 1, 1)
            t_feat[:, :n_take] *= sel_ok[:, :, None]
            obs[free_idx, base : base + k_slots * TASK_DIM] = t_feat.reshape(free_idx.size, -1)
            avail[free_idx[:, None], np.arange(n_take)[None, :]] = feasible[rows, top] & sel_ok
            ids = [t.id for t in open_tasks]
            for r, vi in enumerate(free_idx.tolist()):
                task_slots[vi] = tuple(ids[j] if sel_ok[r, s] else None for s, j in enumerate(top[r])) + (
                    None,
                ) * (k_slots - n_take)
                slot_eta[vi, :n_take] = np.where(sel_ok[r], arrival[r, top[r]], np.inf)

        # ---- stations ----
        if snap.stations:
            leg_st, _ = leg_durations_s(
                fe[:, None], fn[:, None], st_e[None, :], st_n[None, :], c.cruise_airspeed_m_s, we, wn
            )
            arrive_st = now + climb_s[:, None] + leg_st + c.landing_s
            need_st = (climb_j[:, None] + leg_st * c.cruise_w + c.landing_j) * cfg.energy_margin
            here = np.array(
                [[fleet.station_id[i] == s.id and not airborne[i] for s in snap.stations] for i in free_idx]
            )
            arrive_st = np.where(here, now, arrive_st)
            need_st = np.where(here, 0.0, need_st)
            reach_st = (need_st <= (soc * cap_j)[:, None]) & np.isfinite(leg_st)
            wait = np.stack(
                [
                    _reference_expected_wait_s(
                        s.pads, s.pads_busy, s.queue_length, s.pad_free_at_s, arrive_st[:, k]
                    )
                    for k, s in enumerate(snap.stations)
                ],
                axis=1,
            )
            # Algorithm 1's safety shield lifted to the macro level: an airborne vehicle that
            # could not hover through one more hold and still reach a station above the
            # reserve may not hold or take a task; it must go to charge.
            hold_j = cfg.hold_s * c.hover_w * cfg.energy_margin
            spare_j = (soc - cfg.reserve_soc) * cap_j - need_st.min(axis=1) - hold_j
            must_charge = airborne[free_idx] & (spare_j < 0.0)
            if cfg.masking and must_charge.any():
                shielded = free_idx[must_charge]
                avail[shielded, : cfg.k_tasks] = False
                avail[shielded, cfg.hold_action] = False
            full = here & (soc[:, None] >= cfg.charge_target_soc - 0.01)
            usable = reach_st & ~full
            if not cfg.masking:
                usable = np.isfinite(leg_st) & ~full
            # Nothing reachable and airborne: the nearest station stays open, a last resort.
            stranded = ~usable.any(axis=1) & airborne[free_idx]
            nearest = np.argmin(np.where(np.isfinite(arrive_st), arrive_st, np.inf), axis=1)
            usable[stranded, nearest[stranded]] = True
            key_st = np.where(usable, arrive_st + wait, 1e9 + arrive_st)
            m_take = min(m_slots, len(snap.stations))
            top_st = np.argsort(key_st, axis=1, kind="stable")[:, :m_take]
            rows = np.arange(free_idx.size)[:, None]
            pads = np.array([s.pads for s in snap.stations], dtype=np.float64)
            busy = np.array([s.pads_busy for s in snap.stations], dtype=np.float64)
            queue = np.array([s.queue_length for s in snap.stations], dtype=np.float64)
            s_feat = np.zeros((free_idx.size, m_slots, STATION_DIM), dtype=np.float32)
            s_feat[:, :m_take, 0] = 1.0
            s_feat[:, :m_take, 1] = (st_e[top_st] - fe[:, None]) / DISTANCE_SCALE_M
            s_feat[:, :m_take, 2] = (st_n[top_st] - fn[:, None]) / DISTANCE_SCALE_M
            s_feat[:, :m_take, 3] = np.minimum(arrive_st[rows, top_st] - now, 3 * TIME_SCALE_S) / TIME_SCALE_S
            s_feat[:, :m_take, 4] = np.minimum(wait[rows, top_st], 3 * TIME_SCALE_S) / TIME_SCALE_S
            s_feat[:, :m_take, 5] = queue[top_st] / pads[top_st]
            s_feat[:, :m_take, 6] = (pads[top_st] - busy[top_st]) / pads[top_st]
            s_feat[:, :m_take, 7] = usable[rows, top_st]
            off = base + k_slots * TASK_DIM
            obs[free_idx, off : off + m_slots * STATION_DIM] = s_feat.reshape(free_idx.size, -1)
            avail[free_idx[:, None], k_slots + np.arange(m_take)[None, :]] = usable[rows, top_st]
            # Never an empty mask: a shielded vehicle with no usable station slot holds.
            empty = ~avail[free_idx].any(axis=1)
            avail[free_idx[empty], cfg.hold_action] = True
            st_ids = [s.id for s in snap.stations]
            for r, vi in enumerate(free_idx.tolist()):
                station_slots[vi] = tuple(st_ids[j] for j in top_st[r]) + (None,) * (m_slots - m_take)

    return Observation(
        obs=obs,
        avail=avail,
        state=reference_global_state(snap, free, airborne, busy_kind),
        free=free,
        task_slots=tuple(task_slots),
        station_slots=tuple(station_slots),
        slot_eta_s=slot_eta,
    )


def reference_global_state(snap: FleetSnapshot, free: BoolArray, airborne: BoolArray, busy_kind: F32) -> F32:
    """The mixer's state S_K: every vehicle, every station, the open work (size fixed by N and stations)."""
    fleet = snap.fleet
    n = len(fleet)
    per_vehicle = np.zeros((n, 9), dtype=np.float32)
    per_vehicle[:, 0] = fleet.soc
    per_vehicle[:, 1] = fleet.east_m / DISTANCE_SCALE_M
    per_vehicle[:, 2] = fleet.north_m / DISTANCE_SCALE_M
    per_vehicle[:, 3] = airborne
    per_vehicle[:, 4] = free
    per_vehicle[:, 5:9] = busy_kind
    per_station = np.array(
        [[s.pads_busy / s.pads, s.queue_length / s.pads, s.pads / 4.0] for s in snap.stations],
        dtype=np.float32,
    ).reshape(-1)
    open_tasks = [t for t in snap.tasks if t.assigned_to is None]
    slack = [t.deadline_s - snap.time_s for t in open_tasks]
    summary = np.array(
        [
            snap.time_s / CLOCK_SCALE_S,
            len(open_tasks) / max(n, 1),
            (len(snap.tasks) - len(open_tasks)) / max(n, 1),
            (min(slack) / TIME_SCALE_S) if slack else 3.0,
        ],
        dtype=np.float32,
    )
    return np.concatenate([per_vehicle.reshape(-1), per_station, summary]).astype(np.float32)


def reference_select_slots(
    q: F32,
    obs: Observation,
    cfg: FeatureConfig,
    epsilon: float = 0.0,
    rng: np.random.Generator | None = None,
) -> IntArray:
    """One slot per agent (busy agents: continue). `q` is [N, n_actions]."""
    n = q.shape[0]
    avail = obs.avail
    slots = np.full(n, cfg.continue_action, dtype=np.int64)
    masked = np.where(avail, q, -np.inf)
    best = masked.max(axis=1)
    explore = np.zeros(n, dtype=np.bool_)
    if epsilon > 0.0:
        if rng is None:
            raise ValueError("exploration needs a random generator")
        explore = np.asarray(rng.random(n) < epsilon, dtype=np.bool_)
    taken: set[str] = set()
    k = cfg.k_tasks
    for i in np.argsort(-best, kind="stable").tolist():
        if not obs.free[i]:
            continue
        row_avail = avail[i].copy()
        for s, tid in enumerate(obs.task_slots[i]):
            if tid is not None and tid in taken:
                row_avail[s] = False
        row_avail[cfg.continue_action] = False
        if not row_avail.any():
            row_avail[cfg.hold_action] = True
        if explore[i] and rng is not None:
            choice = int(rng.choice(np.flatnonzero(row_avail)))
        else:
            choice = int(np.argmax(np.where(row_avail, q[i], -np.inf)))
        slots[i] = choice
        if choice < k:
            tid = obs.task_slots[i][choice]
            if tid is not None:
                taken.add(tid)
    return slots


def reference_slots_to_actions(
    slots: IntArray,
    obs: Observation,
    vehicle_ids: tuple[str, ...],
    time_s: float,
    cfg: FeatureConfig,
    speeds: dict[int, SpeedLevel] | None = None,
) -> dict[str, MacroAction]:
    """The macro actions of the free agents (busy agents continue: no entry)."""
    out: dict[str, MacroAction] = {}
    k, m = cfg.k_tasks, cfg.m_stations
    for i, a in enumerate(slots.tolist()):
        if not obs.free[i] or a == cfg.continue_action:
            continue
        speed = (speeds or {}).get(i, SpeedLevel.CRUISE)
        if a < k:
            tid = obs.task_slots[i][a]
            out[vehicle_ids[i]] = Serve(tid, speed) if tid is not None else Hold(time_s + cfg.hold_s)
        elif a < k + m:
            sid = obs.station_slots[i][a - k]
            out[vehicle_ids[i]] = (
                Charge(sid, cfg.charge_target_soc, speed) if sid is not None else Hold(time_s + cfg.hold_s)
            )
        else:
            out[vehicle_ids[i]] = Hold(time_s + cfg.hold_s)
    return out


# ---- snapshots ----------------------------------------------------------------------------------


class _Recorder:
    """A policy that keeps every snapshot it is asked about: greedy, or random actions
    (which strand vehicles, lose some, fill station queues: the corners of the featurizer)."""

    name = "recorder"

    def __init__(self, seed: int, random_actions: bool) -> None:
        self.greedy = GreedyPolicy()
        self.random_actions = random_actions
        self.rng = np.random.default_rng(seed)
        self.snapshots: list[FleetSnapshot] = []

    def reset(self, seed: int) -> None:
        self.greedy.reset(seed)

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        self.snapshots.append(snapshot)
        if not self.random_actions:
            return self.greedy.decide(snapshot)
        open_ids = [t.id for t in snapshot.tasks if t.assigned_to is None]
        out: dict[str, MacroAction] = {}
        for v in snapshot.free_vehicles:
            pick = self.rng.random()
            if pick < 0.5 and open_ids:
                out[v.id] = Serve(open_ids.pop(int(self.rng.integers(len(open_ids)))))
            elif pick < 0.8 and snapshot.stations:
                out[v.id] = Charge(snapshot.stations[int(self.rng.integers(len(snapshot.stations)))].id)
            else:
                out[v.id] = Hold(snapshot.time_s + 30.0)
        return out


def _episode(scenario: str, n: int, seed: int, random_actions: bool) -> list[FleetSnapshot]:
    recorder = _Recorder(seed, random_actions)
    EventSimulator(generate(scenario, n, seed), recorder, seed).run()
    return recorder.snapshots


@pytest.fixture(scope="module")
def snapshots() -> list[FleetSnapshot]:
    snaps: list[FleetSnapshot] = []
    for scenario, n, seed, random_actions in (
        ("multi_constraint", 50, 0, False),
        ("multi_constraint", 10, 1, False),
        ("multi_constraint", 12, 2, True),
        ("baseline", 15, 3, False),
        ("baseline", 8, 4, True),
        ("temporal", 10, 5, False),
        ("temporal", 6, 6, True),
    ):
        snaps += _episode(scenario, n, seed, random_actions)
    return snaps


def _edge_cases(snaps: list[FleetSnapshot]) -> Iterator[FleetSnapshot]:
    """Snapshots the simulator never asks about: nobody free, no open task, everyone free."""
    from dataclasses import replace

    for snap in snaps[::40]:
        fleet = snap.fleet
        yield replace(snap, fleet=replace(fleet, free=np.zeros(len(fleet), dtype=np.bool_)))
        yield replace(snap, tasks=())
        yield replace(snap, tasks=tuple(replace(t, assigned_to="someone") for t in snap.tasks))
        yield replace(snap, fleet=replace(fleet, free=np.ones(len(fleet), dtype=np.bool_)))
        # Everyone "at" the first station: the landed ones are there, the airborne ones are not.
        if snap.stations:
            sid = snap.stations[0].id
            yield replace(snap, fleet=replace(fleet, station_id=(sid,) * len(fleet)))


CONFIGS = {
    "default": FeatureConfig(),
    "no-masking": FeatureConfig(masking=False),
    "wide": FeatureConfig(k_tasks=64, m_stations=16, id_width=0),
    "narrow": FeatureConfig(k_tasks=1, m_stations=1, id_width=3, reserve_soc=0.4, hold_s=600.0),
}


def assert_same_observation(got: Observation, want: Observation) -> None:
    for name in ("obs", "avail", "state", "free", "slot_eta_s"):
        a, b = getattr(got, name), getattr(want, name)
        assert a.dtype == b.dtype, name
        assert a.shape == b.shape, name
        assert a.tobytes() == b.tobytes(), f"{name} differs at {np.argwhere(a != b)[:5].tolist()}"
    assert got.task_slots == want.task_slots
    assert got.station_slots == want.station_slots


# ---- featurize ------------------------------------------------------------------------------------


def test_the_snapshots_reach_the_corners(snapshots: list[FleetSnapshot]) -> None:
    """The comparison below means something only if these cases occur in it."""
    lost = sum(VehicleStatus.LOST in s.fleet.status for s in snapshots)
    several_free = sum(int(s.fleet.free.sum()) > 1 for s in snapshots)
    at_station = sum(
        any(
            sid is not None and alt <= 0.0 for sid, alt in zip(s.fleet.station_id, s.fleet.alt_m, strict=True)
        )
        for s in snapshots
    )
    queued = sum(any(st.queue_length >= st.pads - st.pads_busy for st in s.stations) for s in snapshots)
    low = sum(bool((s.fleet.soc[s.fleet.free] < 0.2).any()) for s in snapshots)
    assert len(snapshots) >= 300
    assert min(lost, several_free, at_station, queued, low) > 0, (lost, several_free, at_station, queued, low)


@pytest.mark.parametrize("name", list(CONFIGS))
def test_featurize_matches_the_reference(
    snapshots: list[FleetSnapshot], name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = CONFIGS[name]
    sample = snapshots if name == "default" else snapshots[::2]
    for snap in [*sample, *_edge_cases(snapshots)]:
        want = reference_featurize(snap, cfg)
        # Slots built by numpy only, as shipped (plain floats for a few free vehicles), plain floats only.
        for small_pairs in (0, features._SMALL_PAIRS, 10**9):
            with monkeypatch.context() as patch:
                patch.setattr(features, "_SMALL_PAIRS", small_pairs)
                assert_same_observation(featurize(snap, cfg), want)


def test_the_exit_energy_memo_is_transparent(snapshots: list[FleetSnapshot]) -> None:
    cfg = FeatureConfig()
    features._EXIT_MEMO.clear()
    cold = [featurize(s, cfg) for s in snapshots[::7]]
    warm = [featurize(s, cfg) for s in snapshots[::7]]
    for a, b, snap in zip(cold, warm, snapshots[::7], strict=True):
        assert_same_observation(a, b)
        assert_same_observation(a, reference_featurize(snap, cfg))


def test_the_exit_energy_memo_evicts_without_changing_anything(
    snapshots: list[FleetSnapshot], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(features, "_EXIT_MEMO", {})
    monkeypatch.setattr(features, "_EXIT_MEMO_SIZE", 5)
    monkeypatch.setattr(features, "_EXIT_MEMO_CONTEXTS", 1)
    cfg = FeatureConfig()
    for snap in snapshots[::11]:
        assert_same_observation(featurize(snap, cfg), reference_featurize(snap, cfg))
    assert len(features._EXIT_MEMO) == 1  # one scenario's context at a time


def test_global_state_matches_the_reference(snapshots: list[FleetSnapshot]) -> None:
    cfg = FeatureConfig()
    for snap in snapshots[::5]:
        obs = featurize(snap, cfg)
        airborne = snap.fleet.alt_m > 0.0
        busy_kind = obs.obs[:, 6:10].copy()
        want = reference_global_state(snap, obs.free, airborne, busy_kind)
        assert global_state(snap, obs.free, airborne, busy_kind).tobytes() == want.tobytes()
        assert obs.state.tobytes() == want.tobytes()


def test_leg_times_match_leg_durations() -> None:
    rng = np.random.default_rng(0)
    origins = rng.uniform(-3000, 3000, size=(2, 7, 1))
    dests = rng.uniform(-3000, 3000, size=(2, 1, 9))
    dests[:, 0, 0] = origins[:, 3, 0]  # a zero-length leg
    for we, wn in ((0.0, 0.0), (4.5, -3.2), (14.0, 9.0), (-30.0, 2.0)):  # the last: unflyable upwind
        durs, dist = features._leg_times(origins, dests, (12.0, 18.0), we, wn)
        for k, airspeed in enumerate((12.0, 18.0)):
            want, want_dist = leg_durations_s(origins[0], origins[1], dests[0], dests[1], airspeed, we, wn)
            assert durs[k].tobytes() == want.tobytes()
            assert dist.tobytes() == want_dist.tobytes()


# ---- decode ------------------------------------------------------------------------------------


def _utilities(rng: np.random.Generator, n: int, n_actions: int) -> F32:
    # Coarse values: ties between agents and between slots are frequent.
    return np.round(rng.normal(size=(n, n_actions)), 1).astype(np.float32)


@pytest.mark.parametrize("epsilon", [0.0, 0.3, 1.0])
def test_select_slots_matches_the_reference(snapshots: list[FleetSnapshot], epsilon: float) -> None:
    cfg = FeatureConfig()
    rng = np.random.default_rng(1)
    speeds = {i: SpeedLevel.FAST for i in range(0, 50, 3)}
    for j, snap in enumerate([*snapshots[::2], *_edge_cases(snapshots)]):
        obs = featurize(snap, cfg)
        q = _utilities(rng, len(snap.fleet), cfg.n_actions)
        rng_a, rng_b = np.random.default_rng(j), np.random.default_rng(j)
        got = select_slots(q, obs, cfg, epsilon, rng_a if epsilon else None)
        want = reference_select_slots(q, obs, cfg, epsilon, rng_b if epsilon else None)
        assert got.dtype == want.dtype
        assert got.tolist() == want.tolist()
        assert rng_a.bit_generator.state == rng_b.bit_generator.state
        ids = snap.fleet.ids
        assert slots_to_actions(got, obs, ids, snap.time_s, cfg) == reference_slots_to_actions(
            want, obs, ids, snap.time_s, cfg
        )
        assert slots_to_actions(got, obs, ids, snap.time_s, cfg, speeds) == reference_slots_to_actions(
            want, obs, ids, snap.time_s, cfg, speeds
        )
        # Every slot, every agent (holds from empty slots, charges, continue from free agents).
        every = np.arange(len(ids), dtype=np.int64) % cfg.n_actions
        assert list(slots_to_actions(every, obs, ids, snap.time_s, cfg).items()) == list(
            reference_slots_to_actions(every, obs, ids, snap.time_s, cfg).items()
        )


def test_select_slots_still_needs_a_generator_to_explore(snapshots: list[FleetSnapshot]) -> None:
    cfg = FeatureConfig()
    obs = featurize(snapshots[0], cfg)
    q = np.zeros((len(snapshots[0].fleet), cfg.n_actions), dtype=np.float32)
    with pytest.raises(ValueError, match="random generator"):
        select_slots(q, obs, cfg, epsilon=0.1)
