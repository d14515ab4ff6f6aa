"""The distilled allocator as a policy: the solver's rolling-horizon view, a learned score
per (free vehicle, task), no search.

At an epoch it builds the same `RoutingInstance` the `ortools` baseline plans on, scores
every candidate (`features.py`, `model.py`) — each free vehicle's soonest-arriving offered
tasks, and a "no task" entry per vehicle — and picks the top (vehicle, task) entry,
removes that vehicle and that task, and picks again, until the "no task" entries together
outweigh the pairs left (`DistilledPolicy.choose`). A vehicle
without a task follows the charging rule `ortools` uses (greedy's idle rule), so the
student and its teacher differ only in what is learned: which task, and how fast.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path

import numpy as np

from policies.baselines.options import check_known, get_choice, get_float
from policies.baselines.routing import (
    Commitment,
    RoutingConfig,
    RoutingInstance,
    build_instance,
    commitment_for,
    energy_limited,
    leg_time_s,
)
from policies.distill.features import Candidates, FlatCandidates, candidates, flatten
from policies.distill.model import AllocatorNet, load
from policies.estimates import spec_costs
from policies.greedy import GreedyPolicy
from policies.interface import Charge, FleetSnapshot, Hold, MacroAction, Serve, SpeedLevel

PER_VEHICLE = 8  # tasks offered to each free vehicle: its soonest-arriving offered ones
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
        self.greedy = GreedyPolicy(self.routing_config.greedy_config())
        self.reset(0)

    def reset(self, seed: int) -> None:
        self.commitments: dict[str, Commitment] = {}

    def instance(self, snapshot: FleetSnapshot) -> RoutingInstance:
        return build_instance(snapshot, self.routing_config, self.commitments)

    def logits(self, flat: FlatCandidates) -> tuple[np.ndarray, np.ndarray]:
        """(score, fast) logits of every entry of the flat candidate list."""
        x = self.net.normalise(flat.features)
        return self.net.score(x), self.net.fast(x)

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        if not snapshot.fleet.free.any():
            return {}
        inst = self.instance(snapshot)
        return self.act(snapshot, inst, candidates(inst))

    def choose(self, flat: FlatCandidates) -> list[tuple[int, int, bool]]:
        """(vehicle row, task column, fast) picks in order. At each step the softmax over what
        is left splits into "pick some (vehicle, task)" (the mass of every pair entry) and
        "stop" (the mass of every "no task" entry): as trained (`dagger.fit`), stop when
        stopping weighs more, else take the top pair, drop its vehicle and task, go on."""
        score, fast = self.logits(flat)
        alive = np.ones(len(score), dtype=np.bool_)
        is_pair = flat.cols >= 0
        picks: list[tuple[int, int, bool]] = []
        while (alive & is_pair).any():
            pairs = np.where(alive & is_pair, score, -np.inf)
            stops = score[alive & ~is_pair]
            if stops.size and _logsumexp(stops) + self.stop_margin >= _logsumexp(pairs[np.isfinite(pairs)]):
                break
            best = int(np.argmax(pairs))
            row, col = int(flat.rows[best]), int(flat.cols[best])
            picks.append((row, col, bool(fast[best] > 0.0)))
            alive &= (flat.rows != row) & (flat.cols != col)
        return picks

    def act(
        self, snapshot: FleetSnapshot, inst: RoutingInstance, cands: Candidates
    ) -> dict[str, MacroAction]:
        picks = {row: (col, fast) for row, col, fast in self.choose(flatten(cands, self.per_vehicle))}
        actions: dict[str, MacroAction] = {}
        claims: dict[str, int] = {}
        for row, k in enumerate(cands.starts):
            start = inst.starts[k]
            action: MacroAction
            if row in picks:
                col, fast = picks[row]
                fast = self._fast(snapshot, inst, k, col, fast)
                action = Serve(inst.tasks[col].id, SpeedLevel.FAST if fast else SpeedLevel.CRUISE)
                self.commitments[start.vehicle_id] = commitment_for(inst, k, [inst.task_nodes[col]], action)
            else:
                view = snapshot.vehicle(start.vehicle_id)
                action = self.greedy.idle_action(snapshot, view, energy_limited(inst, k), claims)
                if isinstance(action, Charge):
                    claims[action.station_id] = claims.get(action.station_id, 0) + 1
                    self.commitments[start.vehicle_id] = Commitment(action, inst.time_s, inst.time_s)
            actions[start.vehicle_id] = action
        return actions

    def _fast(self, snap: FleetSnapshot, inst: RoutingInstance, k: int, col: int, learned: bool) -> bool:
        """The leg's speed: the speed head's (`learned`), the teacher's slack rule on this one
        task (`slack`: fast when the slack left after flying it at cruise is under
        `fast_slack_s`), or fast only when both say so (`both`)."""
        if self.speed == "learned":
            return learned
        node = inst.task_nodes[col]
        start = inst.starts[k]
        arrive_fast = start.time_s + float(inst.travel_s[k, node])
        slack = float(inst.window_close_s[node]) - max(arrive_fast, float(inst.window_open_s[node]))
        c = spec_costs(snap.spec)
        task = inst.tasks[col]
        we, wn = snap.wind_east_m_s, snap.wind_north_m_s
        legs = [
            leg_time_s(c, start.east_m, start.north_m, task.east_m, task.north_m, v, we, wn)
            for v in (c.cruise_airspeed_m_s, c.max_airspeed_m_s)
        ]
        delay = (legs[0] - legs[1]) * self.routing_config.time_margin
        rule = not math.isfinite(delay) or slack - delay < self.fast_slack_s
        return rule if self.speed == "slack" else (rule and learned)


SPEED_RULES = ("learned", "slack", "both")


def _logsumexp(x: np.ndarray) -> float:
    top = float(np.max(x))
    return top + float(np.log(np.sum(np.exp(x - top))))


def expert_label(inst: RoutingInstance, k: int, action: MacroAction | None) -> tuple[int, int] | None:
    """The candidate index of a teacher's action for start `k` (the last index: "no task")
    and whether it flies fast (1) or not (0); None for an action outside the candidates."""
    nt = len(inst.tasks)
    if isinstance(action, Serve):
        node = inst._task_node.get(action.task_id)
        if node is None:
            return None
        return node - inst.task_nodes.start, int(action.speed is SpeedLevel.FAST)
    if action is None or isinstance(action, Charge | Hold):
        return nt, 0
    return None


OPTIONS = ("checkpoint", "stop_margin", "speed")


def make_policy(options: Mapping[str, str]) -> DistilledPolicy:
    """`distilled[:checkpoint=DIR,stop_margin=X]`: the shipped checkpoint by default, and the
    stop margin its manifest gives (tuned on the validation seeds) unless one is given."""
    check_known(options, OPTIONS, "distilled")
    path = Path(options.get("checkpoint", str(DEFAULT_CHECKPOINT)))
    if path.name == "manifest.json":
        path = path.parent
    net, manifest = load(path)
    margin = get_float(options, "stop_margin", float(manifest.get("stop_margin", 0.0)))
    speed = get_choice(options, "speed", str(manifest.get("speed", "learned")), SPEED_RULES)
    return DistilledPolicy(net, stop_margin=margin, speed=speed)
