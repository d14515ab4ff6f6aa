"""The distilled allocator's arithmetic as compiled loops (numba): the vehicles' expected
starts (`expected_starts`), the legs (`leg_blocks`, or `start_blocks` and
`task_blocks_cached` with the legs between tasks kept from epoch to epoch), the candidate
features of an epoch (`candidate_features`), the flat candidate list (`flat_candidates`),
the pick rule (`pick_order`), the deferrals (`busy_reach`, `deferral_mask`, `one_each`) and
the last calls (`last_call_rule`).

Why compiled: the same arithmetic in numpy is about a thousand calls on arrays of a few
dozen numbers per decision, and numpy's per-call cost (≈ 1.7 µs each on the 2-core CI
machine) then dominates — 2.3 ms a decision at N = 50 against the 1 ms asked for. As loops
compiled once per machine (`cache=True` keeps the machine code beside the module), the
whole of it takes a few microseconds. The first call in a fresh environment compiles
(a few seconds); `warm_up()` does it ahead, on a tiny epoch.

The numpy formulation these loops replaced is kept in tests/test_distill_epoch.py, and
the two are held equal there on recorded episodes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple, TypeVar, cast

import numba
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]
F = TypeVar("F", bound=Callable[..., Any])


def compiled(f: F) -> F:
    """numba's `njit`, cached on disk, with the function's own signature for the type checker."""
    return cast(F, numba.njit(cache=True, nogil=True)(f))


@compiled
def _scaled(x: float, time_scale_s: float, clip: float) -> float:
    return min(max(x / time_scale_s, -clip), clip)


@compiled
def _keep_two_least(least: FloatArray, j: int, k: int, v: float) -> None:
    """Fold vehicle k's value v into `least[j]` = (the least so far, the first vehicle
    holding it, the least over the other vehicles): one pass over a column then gives the
    least of the column without any one vehicle k_self — the second if k_self is that
    first vehicle, else the first — what the pair-by-pair loop this replaced computed."""
    if v < least[j, 0]:
        least[j, 2] = least[j, 0]
        least[j, 0], least[j, 1] = v, float(k)
    elif v < least[j, 2]:
        least[j, 2] = v


@compiled
def _no_least(nt: int) -> FloatArray:
    """`_keep_two_least`'s rows before any value: (inf, −1, inf) per task."""
    least = np.empty((nt, 3))
    for j in range(nt):
        least[j, 0], least[j, 1], least[j, 2] = math.inf, -1.0, math.inf
    return least


@compiled
def _excluding(least: FloatArray, j: int, k_self: int) -> float:
    """The least of a column over its vehicles but `k_self`, from `_two_least`'s row
    `least[j]` = (least, its first vehicle, the least over the others)."""
    return float(least[j, 2] if int(least[j, 1]) == k_self else least[j, 0])


@compiled
def candidate_features(
    rows: IntArray,
    free: BoolArray,
    start_time_s: FloatArray,
    leg_s: FloatArray,
    leg_j: FloatArray,
    home_j: FloatArray,
    budget_j: FloatArray,
    capacity_j: FloatArray,
    soc: FloatArray,
    on_ground: BoolArray,
    window_open_s: FloatArray,
    window_close_s: FloatArray,
    service_s: FloatArray,
    task_leg_s: FloatArray,
    priority: FloatArray,
    time_s: float,
    time_scale_s: float,
    clip: float,
    slack_tolerance_s: float,
    n_task_features: int,
    feats: FloatArray,
    mask: BoolArray,
) -> None:
    """Fill `feats` (free vehicles, tasks + 1, features; zeros on entry) and `mask` (False on
    entry) as `features.candidates` documents: the "no task" flag, `TASK_FEATURES` in order,
    then `CONTEXT_FEATURES`, for the free starts `rows` of the epoch.

    One function of ~100 lines on purpose: it is one compiled loop over (vehicle, task), and a
    split would pass the same 25 arrays through every part without making any part readable
    alone."""
    nv, nt = leg_s.shape
    nf = rows.shape[0]
    arrive = np.empty((nv, nt))
    begin = np.empty((nv, nt))
    ok = np.zeros((nv, nt), dtype=np.bool_)
    arrive_ok = np.full((nv, nt), math.inf)
    leg_ok = np.full((nv, nt), math.inf)
    end_j = np.full(nt, math.inf)
    for k in range(nv):
        for j in range(nt):
            a = start_time_s[k] + leg_s[k, j]
            b = max(a, window_open_s[j])
            arrive[k, j], begin[k, j] = a, b
            need = leg_j[k, j] + home_j[j]
            if window_close_s[j] - b >= -slack_tolerance_s and need <= budget_j[k] and math.isfinite(a):
                ok[k, j] = True
                arrive_ok[k, j], leg_ok[k, j] = a, leg_s[k, j]
                end_j[j] = min(end_j[j], b)
    follow = np.zeros(nt)
    nearest = np.full(nt, math.inf)
    for j in range(nt):
        end = end_j[j] + service_s[j]
        for j2 in range(nt):
            if j2 != j:
                if end + task_leg_s[j, j2] <= window_close_s[j2]:
                    follow[j] += 1.0
                nearest[j] = min(nearest[j], task_leg_s[j, j2])
    # Per task, the best arrival and the shortest leg over everyone and over the free
    # vehicles, each with its runner-up: "the best other than me" is then a lookup.
    arrive_all, arrive_free = _no_least(nt), _no_least(nt)
    leg_all, leg_free = _no_least(nt), _no_least(nt)
    for k in range(nv):
        for j in range(nt):
            _keep_two_least(arrive_all, j, k, arrive_ok[k, j])
            _keep_two_least(leg_all, j, k, leg_ok[k, j])
            if free[k]:
                _keep_two_least(arrive_free, j, k, arrive_ok[k, j])
                _keep_two_least(leg_free, j, k, leg_ok[k, j])
    far = clip * time_scale_s
    ts, c0 = time_scale_s, 1 + n_task_features  # first context column
    for r in range(nf):
        k = rows[r]
        tightest, best_lead, feasible = clip, -clip, 0
        for j in range(nt):
            a, leg = arrive[k, j], leg_s[k, j]
            need = leg_j[k, j] + home_j[j]
            other = _excluding(arrive_all, j, k)
            other_free = _excluding(arrive_free, j, k)
            shorter = _excluding(leg_all, j, k)
            shorter_free = _excluding(leg_free, j, k)
            earlier = 0
            for k2 in range(nv):
                if arrive_ok[k2, j] < a:
                    earlier += 1
                    if earlier >= clip:  # the feature is clipped there: counting on changes nothing
                        break
            f = feats[r, j]
            f[1] = _scaled(window_close_s[j] - begin[k, j], ts, clip)
            f[2] = _scaled(leg, ts, clip)
            f[3] = _scaled(max(0.0, window_open_s[j] - a), ts, clip)
            f[4] = min(max(need / max(budget_j[k], 1.0), 0.0), clip)
            f[5] = min(max((budget_j[k] - need) / capacity_j[k], -1.0), 1.0)
            f[6] = _scaled(other - a if math.isfinite(other) else far, ts, clip)
            f[7] = _scaled(other_free - a if math.isfinite(other_free) else far, ts, clip)
            f[8] = _scaled(shorter - leg if math.isfinite(shorter) else far, ts, clip)
            f[9] = _scaled(shorter_free - leg if math.isfinite(shorter_free) else far, ts, clip)
            f[10] = min(float(earlier), clip)
            f[11] = 0.0 if math.isfinite(other) else 1.0
            f[12] = _scaled(window_close_s[j] - time_s, ts, clip)
            f[13] = _scaled(service_s[j], ts, clip)
            f[14] = priority[j] / 3.0
            f[15] = min(follow[j], 10.0) / 10.0
            f[16] = _scaled(nearest[j], ts, clip)
            if ok[k, j]:
                mask[r, j] = True
                feasible += 1
                tightest = min(tightest, f[1])  # scaled: never above clip
                best_lead = max(best_lead, f[6])  # nor below −clip
        mask[r, nt] = True
        feats[r, nt, 0] = 1.0
        for j in range(nt + 1):
            f = feats[r, j]
            f[c0 + 0] = soc[k]
            f[c0 + 1] = budget_j[k] / capacity_j[k]
            f[c0 + 2] = min(float(feasible), 10.0) / 10.0
            f[c0 + 3] = (nf - 1) / max(nv, 1)
            f[c0 + 4] = nt / max(nv, 1)
            f[c0 + 5] = tightest
            f[c0 + 6] = 1.0 if on_ground[k] else 0.0
            f[c0 + 7] = best_lead


# ---------------------------------------------------------------- starts and legs


class Costs(NamedTuple):
    """The closed-form costs the kernels read (`policies.estimates.SpecCosts`, as plain floats)."""

    hover_w: float
    climb_w: float
    land_w: float
    cruise_w: float
    max_w: float
    cruise_airspeed_m_s: float
    max_airspeed_m_s: float
    cruise_alt_m: float
    climb_rate_m_s: float
    descent_rate_m_s: float
    landing_s: float
    landing_j: float
    takeoff_j: float
    min_ground_speed_m_s: float
    j_per_wh: float


@compiled
def leg_s(
    e0: float, n0: float, e1: float, n1: float, airspeed: float, we: float, wn: float, c: Costs
) -> float:
    """`routing.leg_time_s`: one leg's duration in the wind (s; inf if unflyable)."""
    de, dn = e1 - e0, n1 - n0
    dist = math.hypot(de, dn)
    if dist <= 0.0:
        return 0.0
    ue, un = de / dist, dn / dist
    cross = ue * wn - un * we
    disc = airspeed * airspeed - cross * cross
    if disc <= 0.0:
        return math.inf
    vg = ue * we + un * wn + math.sqrt(disc)
    return dist / vg if vg > c.min_ground_speed_m_s else math.inf


@compiled
def charge_time_s(soc_from: float, soc_to: float, capacity_wh: float, power_w: float, knee: float,
                  swap_s: float, c: Costs) -> float:  # fmt: skip
    """`mock_vehicle.physics.charging.charge_time_s` (swap_s < 0: a charger, not a swap)."""
    if soc_to <= soc_from:
        return 0.0
    if swap_s >= 0.0:
        return swap_s
    rate = power_w / (capacity_wh * c.j_per_wh)
    t = 0.0
    if soc_from < knee:
        top = min(soc_to, knee)
        t += (top - soc_from) / rate
        soc_from = top
    if soc_to > soc_from:
        t += (1.0 - knee) / rate * math.log((1.0 - soc_from) / (1.0 - soc_to))
    return t


@compiled
def _costs(cv: FloatArray) -> Costs:
    """The `Costs` of their array form (`Costs` order): an array crosses into compiled code
    in a fraction of the time a tuple of 15 floats takes."""
    return Costs(cv[0], cv[1], cv[2], cv[3], cv[4], cv[5], cv[6], cv[7], cv[8], cv[9], cv[10], cv[11],
                 cv[12], cv[13], cv[14])  # fmt: skip


FREE, SERVING, TO_TASK, STATION, OTHER = range(5)  # a vehicle's kind, for `expected_starts`


@compiled
def expected_starts(
    now: float, kind: IntArray, g: FloatArray, fleet: FloatArray, stations: FloatArray,
    charge_target_soc: float, we: float, wn: float, cv: FloatArray, out: FloatArray,
) -> None:  # fmt: skip
    """`routing.expected_start` of each vehicle r, written into `out[:, r]` = (time, east,
    north, alt, soc). `g[r]` is `epoch._Gathered`'s row (kind, fast, target east, north,
    service, landed, rest, station, charge target, landing, charging); `fleet[:, r]` =
    (east, north, alt, soc, capacity Wh, velocity east, north); `stations[k]` = (east,
    north, when a pad frees for a newcomer or −inf, swap time or −1, charge power, CV knee).
    OTHER rows are left to the caller."""
    c = _costs(cv)
    for r in range(kind.shape[0]):
        e, n, alt, soc, cap = fleet[0, r], fleet[1, r], fleet[2, r], fleet[3, r], fleet[4, r]
        k = kind[r]
        if k in (FREE, OTHER):
            out[0, r], out[1, r], out[2, r], out[3, r], out[4, r] = now, e, n, alt, soc
            continue
        fast = g[r, 1] > 0.5
        airspeed = c.max_airspeed_m_s if fast else c.cruise_airspeed_m_s
        power_w = c.max_w if fast else c.cruise_w
        te, tn, service, landed = g[r, 2], g[r, 3], g[r, 4], g[r, 5] > 0.5
        climb_s = max(0.0, c.cruise_alt_m - alt) / c.climb_rate_m_s
        if k in (SERVING, TO_TASK):
            if k == SERVING:
                rest = service if math.isnan(g[r, 6]) else max(g[r, 6] - now, 0.1 * service)
                t = now + min(rest, service)
                used_j = 0.0 if landed else (t - now) * c.hover_w
            else:
                leg = leg_s(e, n, te, tn, airspeed, we, wn, c)
                if not math.isfinite(leg):
                    leg = math.hypot(te - e, tn - n) / max(1.0, math.hypot(fleet[5, r], fleet[6, r]))
                stay_s = c.landing_s + service if landed else service
                stay_j = c.landing_j if landed else service * c.hover_w
                t = now + climb_s + leg + stay_s
                used_j = climb_s * c.climb_w + leg * power_w + stay_j
            soc_at = max(0.0, soc - used_j / (cap * c.j_per_wh))
            out[0, r], out[1, r], out[2, r], out[3, r] = t, te, tn, 0.0 if landed else c.cruise_alt_m
            out[4, r] = soc_at
            continue
        # Bound for, queued at or charging at station s.
        s = int(g[r, 7])
        t, used_j = now, 0.0
        if g[r, 9] > 0.5:  # landing
            t += alt / c.descent_rate_m_s
            used_j += c.land_w * alt / c.descent_rate_m_s
        elif alt > 0.0:
            leg = leg_s(e, n, te, tn, airspeed, we, wn, c)
            if not math.isfinite(leg):
                leg = leg_s(e, n, te, tn, c.max_airspeed_m_s, we, wn, c)
            t += climb_s + leg + c.landing_s
            used_j += climb_s * c.climb_w + leg * power_w + c.landing_j
        soc_at = max(0.0, soc - used_j / (cap * c.j_per_wh))
        if g[r, 10] < 0.5:  # not charging yet: the wait for a pad
            t += max(0.0, stations[s, 2] - t)
        swap_s = stations[s, 3]
        target = g[r, 8]
        if math.isnan(target):
            target = 1.0 if swap_s >= 0.0 else charge_target_soc
        if soc_at < target:
            to = target if swap_s >= 0.0 else min(target, 0.99)
            t += charge_time_s(soc_at, to, cap, stations[s, 4], stations[s, 5], swap_s, c)
            soc_at = target
        out[0, r], out[1, r], out[2, r], out[3, r], out[4, r] = t, te, tn, 0.0, soc_at


@compiled
def leg_blocks(
    start: FloatArray, tasks: FloatArray, stations: FloatArray, airspeed: float, power_w: float,
    time_margin: float, energy_margin: float, we: float, wn: float, cv: FloatArray,
    travel: FloatArray, energy: FloatArray, home_j: FloatArray,
) -> None:  # fmt: skip
    """The instance's blocks (`routing._assemble`) into `travel` (starts + tasks, tasks),
    `energy` (starts, tasks) and `home_j` (tasks). `start[k]` = (east, north, alt);
    `tasks[j]` = (east, north, service incl. a landing, landed); `stations[s]` = (east, north)."""
    c = _costs(cv)
    nv, nt = start.shape[0], tasks.shape[0]
    climb_full = c.cruise_alt_m / c.climb_rate_m_s
    for i in range(nv + nt):
        if i < nv:
            e, n = start[i, 0], start[i, 1]
            climb, hover_j = max(0.0, c.cruise_alt_m - start[i, 2]) / c.climb_rate_m_s, 0.0
        else:
            e, n = tasks[i - nv, 0], tasks[i - nv, 1]
            landed = tasks[i - nv, 3] > 0.5
            climb = climb_full if landed else 0.0
            hover_j = c.landing_j if landed else tasks[i - nv, 2] * c.hover_w
        for j in range(nt):
            if i == nv + j:
                travel[i, j] = 0.0
                continue
            leg = leg_s(e, n, tasks[j, 0], tasks[j, 1], airspeed, we, wn, c)
            up = climb if leg > 0.0 else 0.0
            travel[i, j] = leg * time_margin + up
            if i < nv:
                energy[i, j] = (hover_j + up * c.climb_w + leg * power_w) * energy_margin
        if i >= nv:
            home_s = math.inf
            for s in range(stations.shape[0]):
                to_s = leg_s(e, n, stations[s, 0], stations[s, 1], c.cruise_airspeed_m_s, we, wn, c)
                home_s = min(home_s, to_s)
            way_home = home_s * c.cruise_w + c.landing_j + (c.takeoff_j if tasks[i - nv, 3] > 0.5 else 0.0)
            home_j[i - nv] = (hover_j + way_home) * energy_margin


@compiled
def _task_home_j(e: float, n: float, landed: bool, hover_j: float, stations: FloatArray, energy_margin: float,
                 we: float, wn: float, c: Costs) -> float:  # fmt: skip
    """`leg_blocks`' way home of one task: its service, the leg to the nearest station at
    cruise, the landing, and a take-off first if the task is served landed."""
    home_s = math.inf
    for s in range(stations.shape[0]):
        to_s = leg_s(e, n, stations[s, 0], stations[s, 1], c.cruise_airspeed_m_s, we, wn, c)
        home_s = min(home_s, to_s)
    way_home = home_s * c.cruise_w + c.landing_j + (c.takeoff_j if landed else 0.0)
    return (hover_j + way_home) * energy_margin


@compiled
def task_blocks_cached(
    tasks: FloatArray, slots: IntArray, stations: FloatArray, airspeed: float, time_margin: float,
    energy_margin: float, we: float, wn: float, cv: FloatArray, known: FloatArray, pair_s: FloatArray,
    home_of: FloatArray, travel: FloatArray, home_j: FloatArray,
) -> None:  # fmt: skip
    """`leg_blocks`' task rows — `travel[nv + i, j]` between tasks i and j, and `home_j[i]` —
    through a cache of every pair seen: task i sits in row `slots[i]` of `pair_s` (tasks
    seen, tasks seen; NaN: not computed), `home_of` (NaN: not computed) and `known` (the
    (east, north, service, landed) it was computed for). A slot whose task no longer
    matches `known` is computed afresh. The same arithmetic as `leg_blocks`, so the same
    numbers: each pair's leg depends only on the two tasks and the costs, wind and margins
    (the caller keeps one cache per such setting)."""
    c = _costs(cv)
    nv, nt = travel.shape[0] - tasks.shape[0], tasks.shape[0]
    climb_full = c.cruise_alt_m / c.climb_rate_m_s
    for i in range(nt):
        si = slots[i]
        same = True
        for q in range(4):
            same = same and known[si, q] == tasks[i, q]
        if not same:
            for q in range(4):
                known[si, q] = tasks[i, q]
            pair_s[si, :] = math.nan
            pair_s[:, si] = math.nan
            home_of[si] = math.nan
    for i in range(nt):
        si = slots[i]
        e, n = tasks[i, 0], tasks[i, 1]
        landed = tasks[i, 3] > 0.5
        climb = climb_full if landed else 0.0
        hover_j = c.landing_j if landed else tasks[i, 2] * c.hover_w
        for j in range(nt):
            if i == j:
                travel[nv + i, j] = 0.0
                continue
            sj = slots[j]
            t = pair_s[si, sj]
            if math.isnan(t):
                leg = leg_s(e, n, tasks[j, 0], tasks[j, 1], airspeed, we, wn, c)
                up = climb if leg > 0.0 else 0.0
                t = leg * time_margin + up
                pair_s[si, sj] = t
            travel[nv + i, j] = t
        h = home_of[si]
        if math.isnan(h):
            h = _task_home_j(e, n, landed, hover_j, stations, energy_margin, we, wn, c)
            home_of[si] = h
        home_j[i] = h


@compiled
def start_blocks(
    start: FloatArray, tasks: FloatArray, airspeed: float, power_w: float, time_margin: float,
    energy_margin: float, we: float, wn: float, cv: FloatArray, travel: FloatArray, energy: FloatArray,
) -> None:  # fmt: skip
    """`leg_blocks`' start rows: `travel[k]` and `energy[k]` from each start to each task.
    Vehicles often start from the same place (queued or charging at one station, waiting
    on its ground): a start equal to an earlier one copies that one's rows, the same
    numbers from the same inputs."""
    c = _costs(cv)
    for i in range(start.shape[0]):
        e, n = start[i, 0], start[i, 1]
        same = -1
        for i2 in range(i):
            if start[i2, 0] == e and start[i2, 1] == n and start[i2, 2] == start[i, 2]:
                same = i2
                break
        if same >= 0:
            travel[i, :] = travel[same, :]
            energy[i, :] = energy[same, :]
            continue
        climb = max(0.0, c.cruise_alt_m - start[i, 2]) / c.climb_rate_m_s
        for j in range(tasks.shape[0]):
            leg = leg_s(e, n, tasks[j, 0], tasks[j, 1], airspeed, we, wn, c)
            up = climb if leg > 0.0 else 0.0
            travel[i, j] = leg * time_margin + up
            energy[i, j] = (0.0 + up * c.climb_w + leg * power_w) * energy_margin


# ---------------------------------------------------------------- the pick rule


@compiled
def pick_order(score: FloatArray, rows: IntArray, cols: IntArray, stop_margin: float, out: IntArray) -> int:
    """`DistilledPolicy.choose`'s rule: while a (vehicle, task) entry is alive, compare the
    log-mass of the alive pair entries with that of the alive "no task" entries (cols < 0)
    plus `stop_margin`; stop when stopping weighs as much, else take the top pair (the first
    on ties) into `out`, drop every entry of its vehicle and its task, and go on. Returns
    how many picks `out` holds."""
    n = score.shape[0]
    alive = np.ones(n, dtype=np.bool_)
    count = 0
    while True:
        best, top_pair, top_stop = -1, -math.inf, -math.inf
        for i in range(n):
            if alive[i]:
                if cols[i] >= 0:
                    if score[i] > top_pair:
                        best, top_pair = i, score[i]
                else:
                    top_stop = max(top_stop, score[i])
        if best < 0:
            return count
        if top_stop > -math.inf:
            pair_mass, stop_mass = 0.0, 0.0
            for i in range(n):
                if alive[i]:
                    if cols[i] >= 0:
                        pair_mass += math.exp(score[i] - top_pair)
                    else:
                        stop_mass += math.exp(score[i] - top_stop)
            if top_stop + math.log(stop_mass) + stop_margin >= top_pair + math.log(pair_mass):
                return count
        out[count] = best
        count += 1
        for i in range(n):
            if rows[i] == rows[best] or cols[i] == cols[best]:
                alive[i] = False


@compiled
def _before(a: float, b: float) -> bool:
    """a sorts before b in numpy's ascending order (NaN last)."""
    return a == a and (b != b or a < b)


@compiled
def flat_candidates(
    features: FloatArray, mask: BoolArray, travel_col: int, per_vehicle: int
) -> tuple[FloatArray, IntArray, IntArray]:
    """`candidates.flatten`: (features, rows, cols) of the entries — per free row, its
    offered tasks, at most `per_vehicle` of them, those of the least `features[..., travel_col]`
    (ties to the lower column, as a stable sort leaves them), in column order — then one
    "no task" entry per row (column −1, the features' last column). The least are found by
    repeated scans, not a sort: a few of a few dozen (and numba compiles a sort slowly)."""
    nf, nt = mask.shape[0], mask.shape[1] - 1
    chosen = np.zeros((nf, nt), dtype=np.bool_)
    counts = np.zeros(nf, dtype=np.int64)
    for r in range(nf):
        offered = 0
        for j in range(nt):
            if mask[r, j]:
                chosen[r, j] = True
                offered += 1
        if offered > per_vehicle:
            taken = np.zeros(nt, dtype=np.bool_)
            for _ in range(per_vehicle):
                best = -1
                for j in range(nt):
                    if not chosen[r, j] or taken[j]:
                        continue
                    if best < 0 or _before(features[r, j, travel_col], features[r, best, travel_col]):
                        best = j
                taken[best] = True
            for j in range(nt):
                chosen[r, j] = taken[j]
            offered = per_vehicle
        counts[r] = offered
    n = int(counts.sum()) + nf
    feats = np.empty((n, features.shape[2]))
    rows, cols = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
    e = 0
    for r in range(nf):
        for j in range(nt):
            if chosen[r, j]:
                rows[e], cols[e] = r, j
                e += 1
    for r in range(nf):
        rows[e], cols[e] = r, -1
        e += 1
    for e in range(n):
        j = cols[e] if cols[e] >= 0 else nt
        for q in range(features.shape[2]):
            feats[e, q] = features[rows[e], j, q]
    return feats, rows, cols


@compiled
def energy_limited_rows(
    starts: IntArray, start_time_s: FloatArray, leg_s: FloatArray, leg_j: FloatArray, home_j: FloatArray,
    budget_j: FloatArray, window_close_s: FloatArray, out: BoolArray,
) -> None:  # fmt: skip
    """`Epoch.energy_limited` of each start in `starts`, into `out`: some task is reachable
    in time but not on the charge."""
    for i in range(starts.shape[0]):
        k = starts[i]
        out[i] = False
        for j in range(leg_s.shape[1]):
            if start_time_s[k] + leg_s[k, j] <= window_close_s[j] and leg_j[k, j] + home_j[j] > budget_j[k]:
                out[i] = True
                break


# ---------------------------------------------------------------- deferrals and last calls


@compiled
def _maximum(a: float, b: float) -> float:
    """`np.maximum` of two floats: NaN if either is."""
    if a != a or b != b:
        return math.nan
    return a if a >= b else b


@compiled
def _row_least(legs_s: FloatArray, b: int, kept: FloatArray) -> int:
    """The column of row b's least finite leg among the tasks not kept yet (the first on
    ties; −1: none)."""
    at, least = -1, math.inf
    for j in range(legs_s.shape[1]):
        leg = legs_s[b, j]
        if leg < least and not math.isfinite(kept[j]):
            at, least = j, leg
    return at


@compiled
def one_each(legs_s: FloatArray, kept: FloatArray) -> None:
    """`policy._one_each` as it was: into `kept` (tasks; inf on entry), per task the leg of
    the busy vehicle it is left to when each busy vehicle keeps one task at most, the
    finite pairs taken shortest leg first, ties in row-major order (a stable sort of the
    pairs by leg). Equivalently, and without sorting them all: take the least (leg, row,
    column) pair of an unused row and a task not kept, again and again; each row's least
    is kept at hand and rescanned only when its task is taken."""
    nb = legs_s.shape[0]
    used = np.zeros(nb, dtype=np.bool_)
    least = np.empty(nb, dtype=np.int64)
    for b in range(nb):
        least[b] = _row_least(legs_s, b, kept)
    while True:
        pick = -1
        for b in range(nb):  # strict <: the lower row on ties
            j = least[b]
            if not used[b] and j >= 0 and (pick < 0 or legs_s[b, j] < legs_s[pick, least[pick]]):
                pick = b
        if pick < 0:
            return
        j = least[pick]
        used[pick], kept[j] = True, legs_s[pick, j]
        for b in range(nb):
            if not used[b] and least[b] == j:
                least[b] = _row_least(legs_s, b, kept)


@compiled
def busy_reach(
    busy: IntArray, start_time_s: FloatArray, leg_s: FloatArray, leg_j: FloatArray, home_j: FloatArray,
    budget_j: FloatArray, window_open_s: FloatArray, window_close_s: FloatArray,
    slack_out: FloatArray, on_charge_out: BoolArray,
) -> None:  # fmt: skip
    """`policy._busy_reach` for the busy starts `busy`, into (busy, tasks) arrays: the time
    to spare at the close flown from the expected free time and place, and whether the leg,
    the service and the way home fit the charge (the legs are `leg_s[busy]`)."""
    for r in range(busy.shape[0]):
        k = busy[r]
        for j in range(leg_s.shape[1]):
            arrive = _maximum(start_time_s[k] + leg_s[k, j], window_open_s[j])
            slack_out[r, j] = window_close_s[j] - arrive
            on_charge_out[r, j] = leg_j[k, j] + home_j[j] <= budget_j[k]


@compiled
def deferral_mask(
    busy: IntArray, on_task: BoolArray, starts: IntArray, leg_s: FloatArray, slack_s: FloatArray,
    on_charge: BoolArray, defer_s: float, defer_task_s: float, mask: BoolArray,
) -> None:  # fmt: skip
    """`DistilledPolicy.deferred`'s rule on `mask` (free rows, tasks + 1), in place: a pair
    is dropped when a busy vehicle reaches the task over a shorter leg and keeps `defer_s`
    to spare on its charge; or, with `defer_task_s` (NaN: off), when a busy vehicle bound
    for or over a task (`on_task`, per busy row) keeps it with `defer_task_s` to spare, one
    task per such vehicle (`one_each`). `slack_s`, `on_charge`: `busy_reach`'s."""
    nb, nt = slack_s.shape
    busy_leg = np.full(nt, math.inf)
    for r in range(nb):
        for j in range(nt):
            leg = leg_s[busy[r], j]
            if slack_s[r, j] >= defer_s and on_charge[r, j] and leg < busy_leg[j]:
                busy_leg[j] = leg
    if not math.isnan(defer_task_s):
        tight = np.full((int(on_task.sum()), nt), math.inf)
        t = 0
        for r in range(nb):
            if on_task[r]:
                for j in range(nt):
                    if slack_s[r, j] >= defer_task_s and on_charge[r, j]:
                        tight[t, j] = leg_s[busy[r], j]
                t += 1
        kept = np.full(nt, math.inf)
        one_each(tight, kept)
        for j in range(nt):
            busy_leg[j] = min(busy_leg[j], kept[j])
    for f in range(starts.shape[0]):
        for j in range(nt):
            if busy_leg[j] < leg_s[starts[f], j]:
                mask[f, j] = False


@compiled
def covered_tasks(
    busy: IntArray, leg_s: FloatArray, slack_s: FloatArray, on_charge: BoolArray, wanted: BoolArray,
    last_call_s: float, out: BoolArray,
) -> None:  # fmt: skip
    """`DistilledPolicy._covered` into `out` (tasks): the `wanted` tasks a busy vehicle
    reaches `last_call_s` before the close on its charge, one task per busy vehicle."""
    nb, nt = slack_s.shape
    legs = np.full((nb, nt), math.inf)
    for r in range(nb):
        for j in range(nt):
            if slack_s[r, j] >= last_call_s and on_charge[r, j] and wanted[j]:
                legs[r, j] = leg_s[busy[r], j]
    kept = np.full(nt, math.inf)
    one_each(legs, kept)
    for j in range(nt):
        out[j] = math.isfinite(kept[j])


@compiled
def idle_slack(
    starts: IntArray, offered: BoolArray, start_time_s: FloatArray, leg_s: FloatArray,
    window_open_s: FloatArray, window_close_s: FloatArray, out: FloatArray,
) -> None:  # fmt: skip
    """`DistilledPolicy.last_calls`' slack of the idle starts `starts` (idle, tasks): the
    time to spare at the close, −inf where the task is not `offered` to that vehicle."""
    for i in range(starts.shape[0]):
        k = starts[i]
        for j in range(leg_s.shape[1]):
            if offered[i, j]:
                arrive = _maximum(start_time_s[k] + leg_s[k, j], window_open_s[j])
                out[i, j] = window_close_s[j] - arrive
            else:
                out[i, j] = -math.inf


@compiled
def last_call_picks(slack_s: FloatArray, covered: BoolArray, due_by_s: float, calls: IntArray) -> float:
    """`DistilledPolicy.last_calls`' rule: into `calls` (idle; −1 on entry) the task sent to
    each idle vehicle — tasks tightest first (ties by column), each not covered and due
    (its best slack in (−inf, `due_by_s`]) to the idle vehicle with the most slack left
    (the first on ties); returns the least best slack above `due_by_s` over the tasks,
    counting the idle vehicles left (inf: none), which sets the idle vehicles' wake-up."""
    ni, nt = slack_s.shape
    best = np.full(nt, -math.inf)
    for j in range(nt):
        for i in range(ni):
            best[j] = _maximum(best[j], slack_s[i, j])
    used = np.zeros(ni, dtype=np.bool_)
    for j in np.argsort(best, kind="mergesort"):  # stable
        if covered[j] or not -math.inf < best[j] <= due_by_s:
            continue
        top = -math.inf  # the most slack left, NaN-propagating as `np.max`
        for i in range(ni):
            top = _maximum(top, -math.inf if used[i] else slack_s[i, j])
        if math.isfinite(top):
            at = 0
            while used[at] or slack_s[at, j] != top:  # the first that holds it (`np.argmax`)
                at += 1
            used[at] = True
            calls[at] = j
    later = math.inf
    for j in range(nt):
        left = -math.inf
        for i in range(ni):
            if not used[i]:
                left = _maximum(left, slack_s[i, j])
        if math.isfinite(left) and left > due_by_s:
            later = min(later, left)
    return later


@compiled
def last_call_rule(
    idle: IntArray, starts: IntArray, picked: IntArray, mask: BoolArray, start_time_s: FloatArray,
    leg_s: FloatArray, window_open_s: FloatArray, window_close_s: FloatArray, busy: IntArray,
    busy_slack_s: FloatArray, busy_on_charge: BoolArray, last_call_s: float, due_by_s: float,
    calls: IntArray,
) -> float:  # fmt: skip
    """`DistilledPolicy.last_calls` in one call: the idle free rows `idle` (starts
    `starts[idle]`) are offered what `mask` offers them but the tasks `picked`; their slack
    (`idle_slack`), the tasks a busy vehicle covers (`covered_tasks`, over the tasks some
    idle row is offered) and the picks (`last_call_picks`, into `calls`; the return value)."""
    ni, nt = idle.shape[0], mask.shape[1] - 1
    offered = np.empty((ni, nt), dtype=np.bool_)
    wanted = np.zeros(nt, dtype=np.bool_)
    for i in range(ni):
        for j in range(nt):
            offered[i, j] = mask[idle[i], j]
        for col in picked:
            offered[i, col] = False
        for j in range(nt):
            wanted[j] = wanted[j] or offered[i, j]
    slack_s = np.empty((ni, nt))
    idle_slack(starts[idle], offered, start_time_s, leg_s, window_open_s, window_close_s, slack_s)
    covered = np.zeros(nt, dtype=np.bool_)
    if busy.shape[0] > 0:
        covered_tasks(busy, leg_s, busy_slack_s, busy_on_charge, wanted, last_call_s, covered)
    return last_call_picks(slack_s, covered, due_by_s, calls)


def warm_up() -> None:
    """Compile (or load from the on-disk cache) every kernel, on a tiny epoch with the
    argument types real calls use (C-contiguous float64, int64 and bool arrays), so that no
    decision pays for it: a daemon's first decision is as fast as its hundredth."""
    costs = np.ones(len(Costs._fields))
    one_f, one_b, one_i = np.zeros(1), np.ones(1, dtype=np.bool_), np.zeros(1, dtype=np.int64)
    grid = np.zeros((1, 1))
    # The real width: `candidate_features` writes its 16 task columns and 8 context columns
    # whatever it is given, and compiled code checks no bounds (a narrower array is overrun).
    n_task, n_context = 16, 8
    feats, mask = np.zeros((1, 2, 1 + n_task + n_context)), np.zeros((1, 2), dtype=np.bool_)
    candidate_features(one_i, one_b, one_f, grid, grid, one_f, one_f, one_f + 1.0, one_f, one_b, one_f,
                       one_f, one_f, grid, one_f, 0.0, 600.0, 4.0, 0.0, n_task, feats, mask)  # fmt: skip
    g = np.zeros((1, 11))
    expected_starts(0.0, one_i + SERVING, g, np.ones((7, 1)), np.zeros((1, 6)), 0.9, 0.0, 0.0, costs,
                    np.zeros((5, 1)))  # fmt: skip
    leg_blocks(np.zeros((1, 3)), np.ones((1, 4)), np.ones((1, 2)), 10.0, 100.0, 1.0, 1.0, 0.0, 0.0, costs,
               np.zeros((2, 1)), grid.copy(), one_f.copy())  # fmt: skip
    pick_order(np.zeros(2), np.zeros(2, dtype=np.int64), np.array([0, -1], dtype=np.int64), 0.0,
               np.zeros(2, dtype=np.int64))  # fmt: skip
    flat_candidates(feats, mask, 2, 8)
    tasks, slots = np.ones((1, 6)), np.zeros(1, dtype=np.int64)
    start_blocks(np.zeros((1, 3)), tasks, 10.0, 100.0, 1.0, 1.0, 0.0, 0.0, costs, np.zeros((2, 1)),
                 grid.copy())  # fmt: skip
    task_blocks_cached(tasks, slots, np.ones((1, 2)), 10.0, 1.0, 1.0, 0.0, 0.0, costs, np.zeros((1, 4)),
                       np.zeros((1, 1)), one_f.copy(), np.zeros((2, 1)), one_f.copy())  # fmt: skip
    energy_limited_rows(one_i, one_f, grid, grid, one_f, one_f, one_f, one_b.copy())
    slack, on_charge = np.zeros((1, 1)), np.ones((1, 1), dtype=np.bool_)
    busy_reach(one_i, one_f, grid, grid, one_f, one_f, one_f, one_f, slack, on_charge)
    deferral_mask(one_i, one_b, one_i, grid, slack, on_charge, 0.0, 0.0, mask.copy())
    covered_tasks(one_i, grid, slack, on_charge, one_b, 0.0, one_b.copy())
    idle_slack(one_i, np.ones((1, 1), dtype=np.bool_), one_f, grid, one_f, one_f, slack.copy())
    last_call_picks(slack, one_b, 0.0, one_i.copy())
    last_call_rule(one_i, one_i, one_i[:0], mask, one_f, grid, one_f, one_f, one_i, slack, on_charge, 0.0,
                   0.0, one_i.copy())  # fmt: skip
