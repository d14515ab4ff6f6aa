"""The distilled allocator as a policy: the solver's rolling-horizon view, a learned score
per (free vehicle, task), no search.

At an epoch it builds the same `RoutingInstance` the `ortools` baseline plans on, scores
every candidate (`candidates.py`, `model.py`) — each free vehicle's soonest-arriving offered
tasks, and a "no task" entry per vehicle — and picks the top (vehicle, task) entry,
removes that vehicle and that task, and picks again, until the "no task" entries together
outweigh the pairs left (`DistilledPolicy.choose`). A vehicle
without a task follows the charging rule `ortools` uses (greedy's idle rule,
`policies.planning.idle`), so the student and its teacher differ only in what is learned:
which task, and how fast. The instance, the expected starts, the idle rule and the slack rule
come from `policies.planning`, the package the solver baselines plan with.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path

import numpy as np

from policies.distill.candidates import Candidates, FlatCandidates, candidates, flatten
from policies.distill.epoch import Epoch, TaskLegs, epoch_of, lean_epoch
from policies.distill.kernels import (
    busy_reach,
    deferral_mask,
    energy_limited_rows,
    last_call_rule,
    pick_order,
    warm_up,
)
from policies.distill.model import AllocatorNet, load
from policies.estimates import spec_costs
from policies.interface import BoolArray, Charge, FleetSnapshot, Hold, MacroAction, Serve, SpeedLevel
from policies.micro import MicroHook, with_micro_speed
from policies.options import check_known, get_choice, get_float
from policies.planning.idle import holds_at_station, idle_action
from policies.planning.legs import leg_time_s
from policies.planning.margins import RoutingConfig
from policies.planning.routing import RoutingInstance, build_instance
from policies.planning.slack import cruise_delay_s, flies_fast
from policies.planning.starts import Commitment

PER_VEHICLE = 8  # tasks offered to each free vehicle: its soonest-arriving offered ones
# A last call is due within this much of its moment: the epoch a hold's wake-up brings comes
# at that moment, give or take rounding, and must find the call due (or it would hold again
# until the same moment, for ever).
LAST_CALL_TOLERANCE_S = 1.0
DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[1] / "pretrained" / "distilled"


class DistilledPolicy:
    """Scores candidates with a trained `AllocatorNet` (see the module docstring)."""

    name = "distilled"

    def __init__(
        self,
        net: AllocatorNet,
        routing: RoutingConfig | None = None,
        per_vehicle: int = PER_VEHICLE,
        stop_margin: float = 0.0,
        speed: str = "learned",
        fast_slack_s: float = 60.0,
        micro: MicroHook | None = None,
        lean: bool = True,
        defer_s: float | None = None,
        defer_task_s: float | None = None,
        last_call_s: float | None = None,
    ) -> None:
        if speed not in SPEED_RULES:
            raise ValueError(f"speed must be one of {', '.join(SPEED_RULES)}, not {speed!r}")
        self.net = net
        self.speed = speed
        self.fast_slack_s = fast_slack_s
        self.per_vehicle = per_vehicle
        # Added to the stop mass's log before the comparison (< 0: serve more readily). A
        # missed stop costs little (a task flown that a busier vehicle would have taken), a
        # wrong stop costs a task; the checkpoint's manifest carries the value tuned on the
        # validation seeds.
        self.stop_margin = stop_margin
        # Legs planned at maximum airspeed, as the teacher plans them (ortools speed=slack).
        self.routing_config = replace(routing or RoutingConfig(), speed=SpeedLevel.FAST)
        self.idle_config = self.routing_config.greedy_config()  # the idle (charging) rule's margins
        # A checkpoint's learned micro level (`micro=CKPT`): the simulators fly each task leg
        # with it, checkpoint by checkpoint, and its choice at the leg's start is the Serve's
        # speed (`micro.with_micro_speed`, as `greedy+micro` does), which the daemon flies.
        self.micro = micro
        # False: read the epoch off the whole built instance, as DAgger does (the reference
        # the lean path is held equal to; `distilled:path=instance` in the benchmark).
        self.lean = lean
        # `defer=S`: leave a task to a busy vehicle that reaches it over a shorter leg than
        # the free one, S seconds before its window closes, on its charge (what the
        # teacher's "no task" often means). The shipped manifest gives 600 s, tuned on the
        # validation seeds (docs/distilled.md).
        self.defer_s = defer_s
        # `defer_task=S`: besides, a vehicle bound for or over a task (its free time a leg
        # and a service away) keeps one task at most that closes sooner, down to S before
        # the close. The shipped manifest gives 30 s, with the last call behind it (alone it
        # cost temporal completion; docs/distilled.md); None: off.
        self.defer_task_s = defer_task_s
        # `last_call=S`: an open task nobody was sent to, which the best placed idle free
        # vehicle still reaches with less than S s to spare, is sent to it now; idle vehicles
        # hold until the next such moment. The deferrals and the network's own "no task"
        # bet on a busy vehicle taking the task when it frees up; nothing else makes it so
        # (docs/distilled.md). None: off.
        self.last_call_s = last_call_s
        warm_up()  # compiled now, not at the first decision
        self.reset(0)

    def reset(self, seed: int) -> None:
        self.commitments: dict[str, Commitment] = {}
        self.task_legs = TaskLegs()  # the legs between tasks, kept from epoch to epoch
        self._reach: tuple[Epoch, np.ndarray, np.ndarray, BoolArray] | None = None

    def instance(self, snapshot: FleetSnapshot) -> RoutingInstance:
        """The teacher's whole instance of this epoch (the policy itself reads `epoch`)."""
        return build_instance(snapshot, self.routing_config, self.commitments)

    def epoch(self, snapshot: FleetSnapshot) -> Epoch:
        """What the allocator reads of the instance, computed directly (`lean_epoch`)."""
        if not self.lean:
            return epoch_of(self.instance(snapshot))
        return lean_epoch(snapshot, self.routing_config, self.commitments, self.task_legs)

    def logits(self, flat: FlatCandidates) -> tuple[np.ndarray, np.ndarray]:
        """(score, fast) logits of every entry of the flat candidate list."""
        x = self.net.normalise(flat.features)
        return self.net.score(x), self.net.fast(x)

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        if not snapshot.fleet.free.any():
            return {}
        epoch = self.epoch(snapshot)
        return self.act(snapshot, epoch, candidates(epoch))

    def _on_task(self, snapshot: FleetSnapshot | None, epoch: Epoch, busy: np.ndarray) -> np.ndarray:
        """Which busy vehicles are bound for or over a task (the rest: for or on a pad)."""
        if snapshot is None:
            return np.zeros(busy.size, dtype=bool)
        fleet, ids = snapshot.fleet, epoch.vehicle_ids
        if ids is fleet.ids:  # the lean epoch of a fleet with none lost: rows are fleet rows
            return np.array([fleet.task_id[k] is not None for k in busy.tolist()], dtype=bool)
        task_of = dict(zip(fleet.ids, fleet.task_id, strict=True))
        return np.array([task_of.get(ids[k]) is not None for k in busy.tolist()], dtype=bool)

    def choose(self, flat: FlatCandidates) -> list[tuple[int, int, bool]]:
        """(vehicle row, task column, fast) picks in order. At each step the softmax over what
        is left splits into "pick some (vehicle, task)" (the mass of every pair entry) and
        "stop" (the mass of every "no task" entry): as trained (`dagger.fit`), stop when
        stopping weighs more, else take the top pair, drop its vehicle and task, go on."""
        score, fast = self.logits(flat)
        order = np.empty(len(score), dtype=np.int64)
        count = pick_order(score.astype(np.float64), flat.rows, flat.cols, self.stop_margin, order)
        return [(int(flat.rows[e]), int(flat.cols[e]), bool(fast[e] > 0.0)) for e in order[:count]]

    def deferred(self, epoch: Epoch, cands: Candidates, snapshot: FleetSnapshot | None = None) -> Candidates:
        """The candidates without the pairs left to a busy vehicle: `defer_s` before the
        window's close for any busy vehicle and any number of tasks; with `defer_task_s`,
        also one task per vehicle on a task, down to `defer_task_s` before the close
        (`kernels.deferral_mask`)."""
        if self.defer_s is None or not epoch.tasks:
            return cands
        busy, slack_s, on_charge = self._busy_reach(epoch)
        if busy.size == 0:
            return cands
        on_task = self._on_task(snapshot, epoch, busy) if self.defer_task_s is not None else busy < 0
        mask = cands.mask.copy()
        starts = np.asarray(cands.starts, dtype=np.int64)
        defer_task_s = math.nan if self.defer_task_s is None else self.defer_task_s
        deferral_mask(busy, on_task, starts, epoch.leg_s, slack_s, on_charge, self.defer_s, defer_task_s,
                      mask)  # fmt: skip
        return replace(cands, mask=mask)

    def last_calls(
        self, epoch: Epoch, cands: Candidates, picks: Mapping[int, tuple[int, bool]]
    ) -> tuple[dict[int, int], float | None]:
        """With `last_call_s`: the idle rows (free vehicles not picked) sent now to open tasks
        not picked, not covered by a busy vehicle (its expected free place and time reach the
        task `last_call_s` before the close on its charge, each busy vehicle counted for one
        task), that the best placed of them still reaches with under `last_call_s` to spare
        (tightest task first, each to the idle vehicle that arrives first); and when the next
        such task comes to that point, for the idle vehicles' hold (None: none does). A
        covered task is not called now, but still sets the wake-up: the busy vehicle's
        estimate may slide past it without any event to say so. Compiled:
        `kernels.last_call_rule`."""
        if self.last_call_s is None or not epoch.tasks:
            return {}, None
        rows = [r for r in range(len(cands.starts)) if r not in picks]
        if not rows:
            return {}, None
        idle = np.array(rows, dtype=np.int64)
        picked = np.array([col for col, _ in picks.values()], dtype=np.int64)
        busy, slack_s, on_charge = self._busy_reach(epoch)
        calls_at = np.full(idle.size, -1, dtype=np.int64)
        later = last_call_rule(idle, np.asarray(cands.starts, dtype=np.int64), picked, cands.mask,
                               epoch.start_time_s, epoch.leg_s, epoch.window_open_s, epoch.window_close_s,
                               busy, slack_s, on_charge, self.last_call_s,
                               self.last_call_s + LAST_CALL_TOLERANCE_S, calls_at)  # fmt: skip
        calls = {rows[i]: int(calls_at[i]) for i in np.flatnonzero(calls_at >= 0).tolist()}
        wake_s = epoch.time_s + later - self.last_call_s if math.isfinite(later) else None
        return calls, wake_s

    def _busy_reach(self, epoch: Epoch) -> tuple[np.ndarray, np.ndarray, BoolArray]:
        """The busy starts of the epoch and, for each and every task (busy, tasks), the time
        to spare at the close when flown from the expected free time and place, and whether
        the leg, the service and the way home fit the charge (`kernels.busy_reach`). The
        deferrals and the last calls both read them: computed once per epoch."""
        memo = self._reach
        if memo is not None and memo[0] is epoch:
            return memo[1], memo[2], memo[3]
        busy = np.flatnonzero(~epoch.free)
        shape = (busy.size, len(epoch.tasks))
        slack_s, on_charge = np.empty(shape), np.empty(shape, dtype=np.bool_)
        busy_reach(busy, epoch.start_time_s, epoch.leg_s, epoch.leg_j, epoch.home_j, epoch.energy_budget_j,
                   epoch.window_open_s, epoch.window_close_s, slack_s, on_charge)  # fmt: skip
        self._reach = (epoch, busy, slack_s, on_charge)
        return busy, slack_s, on_charge

    def act(self, snapshot: FleetSnapshot, epoch: Epoch, cands: Candidates) -> dict[str, MacroAction]:
        offered = self.deferred(epoch, cands, snapshot)
        picks = {row: (col, fast) for row, col, fast in self.choose(flatten(offered, self.per_vehicle))}
        calls, wake_s = self.last_calls(epoch, cands, picks)
        picks.update({row: (col, True) for row, col in calls.items()})
        actions: dict[str, MacroAction] = {}
        claims: dict[str, int] = {}
        limited = self._energy_limited(epoch, cands).tolist()
        fleet = snapshot.fleet
        same_rows = epoch.vehicle_ids is fleet.ids  # none lost: the epoch's rows are the fleet's
        index = {} if same_rows else {vid: i for i, vid in enumerate(fleet.ids)}
        station_ids = {st.id for st in snapshot.stations}
        for row, k in enumerate(cands.starts):
            vid = epoch.vehicle_ids[k]
            action: MacroAction
            if row in picks:
                col, fast = picks[row]
                fast = self._fast(snapshot, epoch, k, col, fast)
                action = Serve(epoch.tasks[col].id, SpeedLevel.FAST if fast else SpeedLevel.CRUISE)
                if self.micro is not None:
                    action = with_micro_speed(self.micro, snapshot, vid, action)
                self.commitments[vid] = epoch.commitment(k, col, action)
            else:
                i = k if same_rows else index[vid]
                if holds_at_station(fleet, i, limited[row], station_ids, self.idle_config):
                    action = Hold()  # what `idle_action` gives it, without building its view
                else:
                    action = idle_action(snapshot, fleet.view(i), limited[row], claims, self.idle_config)
                if isinstance(action, Hold) and wake_s is not None:
                    action = Hold(until_s=wake_s)
                if isinstance(action, Charge):
                    claims[action.station_id] = claims.get(action.station_id, 0) + 1
                    self.commitments[vid] = Commitment(action, epoch.time_s, epoch.time_s)
            actions[vid] = action
        return actions

    @staticmethod
    def _energy_limited(epoch: Epoch, cands: Candidates) -> BoolArray:
        """`Epoch.energy_limited` of every free row, in one compiled pass."""
        out: BoolArray = np.zeros(len(cands.starts), dtype=np.bool_)
        if epoch.tasks:
            starts = np.asarray(cands.starts, dtype=np.int64)
            energy_limited_rows(starts, epoch.start_time_s, epoch.leg_s, epoch.leg_j, epoch.home_j,
                                epoch.energy_budget_j, epoch.window_close_s, out)  # fmt: skip
        return out

    def _fast(self, snap: FleetSnapshot, epoch: Epoch, k: int, col: int, learned: bool) -> bool:
        """The leg's speed: the speed head's (`learned`), the teacher's slack rule on this one
        task (`slack`: `planning.slack`, the slack that flying it fast leaves), or fast only
        when both say so (`both`)."""
        if self.speed == "learned":
            return learned
        arrive_fast = float(epoch.start_time_s[k] + epoch.leg_s[k, col])
        slack = float(epoch.window_close_s[col]) - max(arrive_fast, float(epoch.window_open_s[col]))
        c = spec_costs(snap.spec)
        task = epoch.tasks[col]
        we, wn = snap.wind_east_m_s, snap.wind_north_m_s
        e0, n0 = float(epoch.start_east_m[k]), float(epoch.start_north_m[k])
        cruise_s, fast_s = (
            leg_time_s(c, e0, n0, task.east_m, task.north_m, v, we, wn)
            for v in (c.cruise_airspeed_m_s, c.max_airspeed_m_s)
        )
        delay = cruise_delay_s(cruise_s, fast_s, self.routing_config.time_margin)
        rule = flies_fast(slack, delay, self.fast_slack_s)
        return rule if self.speed == "slack" else (rule and learned)


SPEED_RULES = ("learned", "slack", "both")


def expert_label(inst: RoutingInstance, k: int, action: MacroAction | None) -> tuple[int, int] | None:
    """The candidate index of a teacher's action for start `k` (the last index: "no task")
    and whether it flies fast (1) or not (0); None for an action outside the candidates."""
    nt = len(inst.tasks)
    if isinstance(action, Serve):
        node = inst.task_node_of.get(action.task_id)
        if node is None:
            return None
        return node - inst.task_nodes.start, int(action.speed is SpeedLevel.FAST)
    if action is None or isinstance(action, Charge | Hold):
        return nt, 0
    return None


OPTIONS = ("checkpoint", "stop_margin", "speed", "micro", "path", "defer", "defer_task", "last_call")
PATHS = ("lean", "instance")


def make_policy(options: Mapping[str, str]) -> DistilledPolicy:
    """`distilled[:checkpoint=DIR,stop_margin=X,speed=…,micro=CKPT,path=lean|instance,defer=S|off,
    defer_task=S|off,last_call=S|off]`: the shipped checkpoint by default, and the stop margin,
    deferrals and last call its manifest gives (tuned on the validation seeds) unless one is
    given; `micro=CKPT` flies the legs with an AH-SMDP checkpoint's micro level (`pretrained`:
    the shipped one); `path=instance` reads each epoch off the solver's whole instance instead
    of the lean arrays (same numbers)."""
    check_known(options, OPTIONS, "distilled")
    path = Path(options.get("checkpoint", str(DEFAULT_CHECKPOINT)))
    if path.name == "manifest.json":
        path = path.parent
    net, manifest = load(path)
    margin = get_float(options, "stop_margin", float(manifest.get("stop_margin", 0.0)))
    speed = get_choice(options, "speed", str(manifest.get("speed", "learned")), SPEED_RULES)
    lean = get_choice(options, "path", "lean", PATHS) == "lean"
    defer = _seconds(options, manifest, "defer")
    if defer is None and options.get("defer_task", "off") != "off":
        raise ValueError("distilled: defer_task=S adds to the deferral; it needs defer on (not off)")
    defer_task = _seconds(options, manifest, "defer_task") if defer is not None else None
    policy = DistilledPolicy(
        net,
        stop_margin=margin,
        speed=speed,
        lean=lean,
        defer_s=defer,
        defer_task_s=defer_task,
        last_call_s=_seconds(options, manifest, "last_call"),
    )
    if "micro" in options:
        policy.micro = _micro_level(options["micro"])
    return policy


def _seconds(options: Mapping[str, str], manifest: Mapping[str, object], key: str) -> float | None:
    """`KEY=S` (seconds), `KEY=off`, or the checkpoint's tuned value, its manifest's `KEY_s`
    (none there: off). `defer`, `defer_task` and `last_call` read this way."""
    if options.get(key) == "off":
        return None
    if key in options:
        return get_float(options, key, 0.0, min_value=0.0)
    tuned = manifest.get(f"{key}_s")
    return float(tuned) if isinstance(tuned, int | float) else None


def _micro_level(ckpt: str) -> MicroHook:
    """The micro level of an AH-SMDP checkpoint (`pretrained`: the shipped one)."""
    # Imported here: the checkpoint reader is not on the default policy's path.
    from policies.ahsmdp.micro_level import load_micro_level

    return load_micro_level(ckpt, f"distilled: micro={ckpt!r}")
