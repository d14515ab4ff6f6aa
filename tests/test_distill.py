"""The distilled allocator: candidate features, the pick rule, DAgger's labels and fit, the
checkpoint format."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mock_vehicle.scenarios.model import VehicleSpec
from policies.distill.candidates import (
    CONTEXT_FEATURES,
    N_FEATURES,
    TASK_FEATURES,
    TIME_SCALE_S,
    FlatCandidates,
    candidates,
    flatten,
)
from policies.distill.dagger import DaggerConfig, Sample, fit, teacher_sample
from policies.distill.epoch import epoch_of
from policies.distill.model import AllocatorNet, Mlp, load, save
from policies.distill.policy import DistilledPolicy
from policies.errors import PolicyLoadError
from policies.interface import (
    FleetArrays,
    FleetSnapshot,
    Hold,
    Serve,
    SpeedLevel,
    StationView,
    TaskView,
    VehicleStatus,
    VehicleView,
)
from policies.planning.margins import RoutingConfig
from policies.planning.routing import build_instance

SPEC = VehicleSpec(battery_capacity_wh=60.0)
FAST = RoutingConfig(speed=SpeedLevel.FAST)


def col(name: str) -> int:
    names = ["no_task", *TASK_FEATURES, *CONTEXT_FEATURES]
    return names.index(name)


def vehicle(vid: str, east: float, **kw: object) -> VehicleView:
    fields: dict[str, object] = {
        "alt_m": 0.0,
        "soc": 0.9,
        "state_of_health": 1.0,
        "usable_capacity_wh": 60.0,
        "status": VehicleStatus.LANDED,
        "free": True,
        "station_id": "depot" if east == 0.0 else None,
    }
    fields.update(kw)
    return VehicleView(vid, east, 0.0, **fields)  # type: ignore[arg-type]


def snapshot(vehicles: list[VehicleView], tasks: list[TaskView]) -> FleetSnapshot:
    depot = StationView("depot", 0.0, 0.0, 2, 0, 0, 400.0, None, 0.8)
    return FleetSnapshot(100.0, FleetArrays.from_views(vehicles), tuple(tasks), (depot,), SPEC)


def three_vehicles() -> list[VehicleView]:
    """a at the depot and b 2 km east, free (b airborne); c busy serving at 4 km east."""
    return [
        vehicle("a", 0.0),
        vehicle("b", 2000.0, alt_m=30.0, status=VehicleStatus.HOLDING),
        vehicle("c", 4000.0, alt_m=30.0, status=VehicleStatus.SERVING, free=False, task_id="busy"),
    ]


def two_tasks() -> FleetSnapshot:
    """a and b free, a at the depot, b 2 km east; c busy serving at 4 km east; tasks near
    a (east 500 m) and beyond b (east 2.5 km), and one 30 km out that nobody can reach."""
    tasks = [
        TaskView("near_a", 500.0, 0.0, 0.0, 3000.0, 60.0, 1),
        TaskView("near_b", 2500.0, 0.0, 0.0, 3000.0, 60.0, 2),
        TaskView("far", 30000.0, 0.0, 0.0, 3000.0, 60.0, 1),
        TaskView("busy", 4000.0, 0.0, 0.0, 3000.0, 60.0, 1, assigned_to="c"),
    ]
    return snapshot(three_vehicles(), tasks)


def test_features_read_the_solvers_instance() -> None:
    inst = build_instance(two_tasks(), FAST)
    cands = candidates(epoch_of(inst))
    assert cands.starts == (0, 1)  # the free vehicles, in fleet order
    assert [t.id for t in inst.tasks] == ["near_a", "near_b", "far"]  # the busy one is taken
    assert cands.features.shape == (2, 4, N_FEATURES)
    # Offered: what a vehicle reaches in time and within its charge; "no task" always.
    assert cands.mask.tolist() == [[True, True, False, True], [True, True, False, True]]
    a, b = cands.features
    nv = inst.n_vehicles
    leg_a = inst.travel_s[0, nv]
    slack_a = inst.window_close_s[nv] - max(inst.starts[0].time_s + leg_a, inst.window_open_s[nv])
    assert a[0, col("slack")] == pytest.approx(slack_a / TIME_SCALE_S if slack_a < 4 * TIME_SCALE_S else 4.0)
    assert a[0, col("travel")] == pytest.approx(leg_a / TIME_SCALE_S)
    # a is nearer near_a than b: its lead is positive there and negative at near_b.
    assert a[0, col("lead_over_others")] > 0 > a[1, col("lead_over_others")]
    assert b[1, col("shorter_than_free")] > 0
    assert a[0, col("priority")] == pytest.approx(1 / 3)
    assert a[1, col("priority")] == pytest.approx(2 / 3)
    assert a[3, col("no_task")] == 1.0
    assert a[0, col("no_task")] == 0.0
    assert a[0, col("on_ground")] == 1.0
    assert b[0, col("on_ground")] == 0.0
    assert a[0, col("feasible_tasks")] == pytest.approx(0.2)  # two of them, over 10


def test_flatten_keeps_each_vehicles_soonest_offered_tasks_then_one_no_task_each() -> None:
    cands = candidates(epoch_of(build_instance(two_tasks(), FAST)))
    flat = flatten(cands, per_vehicle=1)
    assert list(zip(flat.rows.tolist(), flat.cols.tolist(), strict=True)) == [
        (0, 0),
        (1, 1),
        (0, -1),
        (1, -1),
    ]
    assert np.array_equal(flat.features[0], cands.features[0, 0])
    assert np.array_equal(flat.features[2], cands.features[0, 3])


def linear_net(weights: dict[str, float], fast_bias: float = 1.0) -> AllocatorNet:
    w = np.zeros((N_FEATURES, 1))
    for name, value in weights.items():
        w[col(name), 0] = value
    return AllocatorNet(
        score=Mlp((w,), (np.zeros(1),)),
        fast=Mlp((np.zeros((N_FEATURES, 1)),), (np.array([fast_bias]),)),
        mean=np.zeros(N_FEATURES),
        std=np.ones(N_FEATURES),
    )


def test_the_pick_rule_serves_the_best_pairs_once_and_stops_at_no_task() -> None:
    snap = two_tasks()
    # Score: a short leg is good; "no task" scores −1 (below any offered task here).
    policy = DistilledPolicy(linear_net({"travel": -1.0, "no_task": -1.0}))
    actions = policy.decide(snap)
    assert actions == {"a": Serve("near_a", SpeedLevel.FAST), "b": Serve("near_b", SpeedLevel.FAST)}
    assert policy.commitments["a"].free_at_s > snap.time_s  # its record for the busy estimate
    # "No task" on top: nobody is sent anywhere, and the idle rule (greedy's) applies.
    idle = DistilledPolicy(linear_net({"no_task": 5.0}, fast_bias=-1.0)).decide(snap)
    assert set(idle) == {"a", "b"}
    assert all(not isinstance(x, Serve) for x in idle.values())
    assert isinstance(idle["a"], Hold)


def test_one_task_goes_to_one_vehicle_even_when_both_want_it() -> None:
    snap = two_tasks()
    policy = DistilledPolicy(linear_net({"priority": 10.0, "no_task": 0.5}))
    actions = policy.decide(snap)
    served = [x.task_id for x in actions.values() if isinstance(x, Serve)]
    assert sorted(served) == ["near_a", "near_b"]  # near_b (priority 2) first, then near_a


def test_teacher_sample_steps_target_the_remaining_picks_then_stop() -> None:
    inst = build_instance(two_tasks(), FAST)
    cands = candidates(epoch_of(inst))
    taught = {"a": Serve("near_a", SpeedLevel.CRUISE), "b": Serve("near_b", SpeedLevel.FAST)}
    sample = teacher_sample(inst, cands, taught, per_vehicle=8)
    assert sample is not None
    assert sample.fast == (0, 1)
    steps = sample.steps()
    assert len(steps) == 3
    (alive0, target0), (alive1, target1), (alive2, target2) = steps
    entries = list(zip(sample.rows.tolist(), sample.cols.tolist(), strict=True))
    assert alive0.all()
    assert {entries[i] for i in np.flatnonzero(target0)} == {(0, 0), (1, 1)}
    # After a's pick: a and near_a are gone; b's pick is the target.
    assert {entries[i] for i in np.flatnonzero(alive1)} == {(1, 1), (1, -1)}
    assert {entries[i] for i in np.flatnonzero(target1)} == {(1, 1)}
    assert not alive2.any()
    assert not target2.any()
    # A pick outside the entries (an unreachable task) drops the epoch.
    assert teacher_sample(inst, cands, {"a": Serve("far")}, per_vehicle=8) is None


def test_interchangeable_vehicles_share_the_credit_for_a_pick() -> None:
    fleet = [vehicle("a", 0.0), vehicle("b", 0.0)]  # side by side at the depot
    snap = snapshot(fleet, [TaskView("t", 800.0, 0.0, 0.0, 3000.0, 60.0, 1)])
    inst = build_instance(snap, FAST)
    sample = teacher_sample(inst, candidates(epoch_of(inst)), {"a": Serve("t"), "b": Hold()}, per_vehicle=8)
    assert sample is not None
    _, target = sample.steps()[0]
    entries = list(zip(sample.rows.tolist(), sample.cols.tolist(), strict=True))
    assert {entries[i] for i in np.flatnonzero(target)} == {(0, 0), (1, 0)}


def synthetic_samples(count: int, seed: int) -> list[Sample]:
    """Epochs where the teacher sends one vehicle to the task with the most slack (col 1 of
    the features) and stops: a rule a fit must recover."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        n_tasks = int(rng.integers(2, 6))
        feats = rng.normal(size=(n_tasks + 1, N_FEATURES)).astype(np.float32)
        feats[:, 0] = 0.0
        feats[-1, 0] = 1.0
        best = int(np.argmax(feats[:n_tasks, 1]))
        rows = np.zeros(n_tasks + 1, dtype=np.int16)
        cols = np.array([*range(n_tasks), -1], dtype=np.int16)
        equiv = np.full(n_tasks + 1, -1, dtype=np.int16)
        equiv[best] = 0
        out.append(Sample(feats, rows, cols, (best,), (int(feats[best, 2] > 0),), equiv))
    return out


def test_fit_recovers_the_teachers_rule_on_held_out_epochs() -> None:
    config = DaggerConfig(fit_epochs=30, hidden=32, batch=64)
    net, loss = fit(synthetic_samples(600, 1), config, seed=0)
    assert np.isfinite(loss)
    policy = DistilledPolicy(net)
    held_out = synthetic_samples(200, 2)
    agree = 0
    for s in held_out:
        picks = policy.choose(
            FlatCandidates(s.features.astype(np.float64), s.rows.astype(np.int64), s.cols.astype(np.int64))
        )
        agree += [(r, c) for r, c, _ in picks] == [(0, int(s.cols[s.picks[0]]))]
    assert agree / len(held_out) > 0.85


def test_a_masked_feature_is_not_read_in_training_or_at_inference() -> None:
    # The synthetic teacher picks by slack: with slack masked the fit cannot recover the
    # rule, and the net's outputs no longer depend on that column at all.
    config = DaggerConfig(fit_epochs=30, hidden=32, batch=64, masked_features=("slack",))
    net, _ = fit(synthetic_samples(600, 1), config, seed=0)
    x = np.random.default_rng(3).normal(size=(50, N_FEATURES))
    moved = x.copy()
    moved[:, col("slack")] += 10.0
    assert np.allclose(net.score(moved), net.score(x))
    assert np.allclose(net.fast(moved), net.fast(x))
    unmoved_other = x.copy()
    unmoved_other[:, col("travel")] += 10.0
    assert not np.allclose(net.score(unmoved_other), net.score(x))  # other inputs still count
    policy = DistilledPolicy(net)
    held_out = synthetic_samples(200, 2)
    agree = sum(
        [
            (r, c)
            for r, c, _ in policy.choose(
                FlatCandidates(
                    s.features.astype(np.float64), s.rows.astype(np.int64), s.cols.astype(np.int64)
                )
            )
        ]
        == [(0, int(s.cols[s.picks[0]]))]
        for s in held_out
    )
    assert agree / len(held_out) < 0.6
    with pytest.raises(ValueError, match="unknown feature"):
        DaggerConfig(masked_features=("no_such_feature",))


def test_checkpoint_round_trip_and_clear_errors(tmp_path: Path) -> None:
    net = linear_net({"travel": -1.0})
    save(net, tmp_path / "ck", {"config": {"seed": 3}})
    loaded, manifest = load(tmp_path / "ck")
    assert manifest["config"] == {"seed": 3}
    x = np.random.default_rng(0).normal(size=(5, N_FEATURES))
    assert np.allclose(loaded.score(x), net.score(x))
    assert np.allclose(loaded.fast(x), net.fast(x))
    with pytest.raises(PolicyLoadError, match="not a distilled-allocator checkpoint"):
        load(tmp_path / "missing")
    manifest_path = tmp_path / "ck" / "manifest.json"
    bad = json.loads(manifest_path.read_text())
    bad["features"] = bad["features"][:-1]
    manifest_path.write_text(json.dumps(bad))
    with pytest.raises(PolicyLoadError, match="retrain"):
        load(tmp_path / "ck")


def test_seeds_of_training_episodes_never_meet_validation_or_test_seeds() -> None:
    from policies.distill.dagger import episode_seed

    config = DaggerConfig(seed=2)
    seeds = {
        episode_seed(config, i, e)
        for i in range(config.iterations)
        for e in range(config.episodes_per_iteration)
    }
    assert not seeds & set(config.val_seeds)
    assert not seeds & set(range(2000, 2030))
    assert not seeds & {episode_seed(DaggerConfig(seed=3), i, e) for i in range(5) for e in range(40)}
    with pytest.raises(ValueError, match="1000 episodes"):
        episode_seed(config, 0, 1000)


def test_a_negative_stop_margin_serves_where_the_stop_mass_was_ahead() -> None:
    snap = two_tasks()
    net = linear_net({"no_task": 1.0})  # every pair scores 0, every "no task" entry 1
    assert all(not isinstance(x, Serve) for x in DistilledPolicy(net).decide(snap).values())
    eager = DistilledPolicy(net, stop_margin=-2.0).decide(snap)
    assert sorted(x.task_id for x in eager.values() if isinstance(x, Serve)) == ["near_a", "near_b"]


def busy_neighbour() -> FleetSnapshot:
    """a at the depot and b 2 km east, free; c busy serving 4 km east; one task 300 m past
    c (c reaches it over a much shorter leg once done) and one just past b."""
    tasks = [
        TaskView("near_c", 4300.0, 0.0, 0.0, 3000.0, 60.0, 1),
        TaskView("near_b", 2500.0, 0.0, 0.0, 3000.0, 60.0, 1),
        TaskView("busy", 4000.0, 0.0, 0.0, 3000.0, 60.0, 1, assigned_to="c"),
    ]
    return snapshot(three_vehicles(), tasks)


def test_defer_leaves_a_task_to_the_busy_vehicle_that_reaches_it_sooner_in_time() -> None:
    served_by = {}
    for defer_s in (None, 60.0, 2950.0):
        # Serve whatever is offered: "no task" scores far below any pair.
        policy = DistilledPolicy(linear_net({"travel": -1.0, "no_task": -50.0}), defer_s=defer_s)
        actions = policy.decide(busy_neighbour())
        served_by[defer_s] = {a.task_id: v for v, a in actions.items() if isinstance(a, Serve)}
    assert set(served_by[None]) == {"near_c", "near_b"}  # without defer both are flown now
    assert served_by[60.0] == {"near_b": "b"}  # near_c is left to c
    # c would arrive after close − 2950 s: no deferral, a free vehicle takes it now.
    assert set(served_by[2950.0]) == {"near_c", "near_b"}


def test_defer_task_leaves_one_tight_task_per_vehicle_on_a_task() -> None:
    """Two tasks just past c, closing too soon for `defer` (600 s) but not for `defer_task`:
    c, serving, keeps one of them, and a free vehicle takes the other now."""
    tasks = [
        TaskView("past_c", 4300.0, 0.0, 0.0, 400.0, 60.0, 1),
        TaskView("beyond_c", 4400.0, 0.0, 0.0, 400.0, 60.0, 1),
        TaskView("busy", 4000.0, 0.0, 0.0, 3000.0, 60.0, 1, assigned_to="c"),
    ]
    snap = snapshot(three_vehicles(), tasks)
    served = {}
    for defer_task_s in (None, 60.0):
        net = linear_net({"travel": -1.0, "no_task": -50.0})  # serve whatever is offered
        policy = DistilledPolicy(net, defer_s=600.0, defer_task_s=defer_task_s)
        served[defer_task_s] = sorted(a.task_id for a in policy.decide(snap).values() if isinstance(a, Serve))
    assert served[None] == ["beyond_c", "past_c"]  # 600 s: nothing is left to c
    assert served[60.0] == ["beyond_c"]  # c keeps the nearer one, and only one


def lone_task(slack_for_a_s: float, east_m: float = 1000.0) -> FleetSnapshot:
    """three_vehicles() and one open task `east_m` east whose window leaves a, the idle free
    vehicle that arrives there first, `slack_for_a_s` s to spare."""

    def snap(deadline_s: float) -> FleetSnapshot:
        task = TaskView("t", east_m, 0.0, 0.0, deadline_s, 60.0, 1)
        busy = TaskView("busy", 4000.0, 0.0, 0.0, 3000.0, 60.0, 1, assigned_to="c")
        return snapshot(three_vehicles(), [task, busy])

    probe = snap(3000.0)
    epoch = DistilledPolicy(linear_net({})).epoch(probe)
    slack_s = epoch.window_close_s[0] - (epoch.start_time_s[:2] + epoch.leg_s[:2, 0])
    return snap(3000.0 - float(slack_s.max()) + slack_for_a_s)


def test_last_call_sends_an_idle_vehicle_before_a_task_nobody_took_is_out_of_reach() -> None:
    """The network says "no task" throughout; `last_call=30` sends the idle vehicle that
    arrives first once less than 30 s would be left, and until then holds the idle ones
    until that moment, so that the epoch comes."""
    never = linear_net({"no_task": 50.0})  # "no task" far above any pair
    tight, loose = lone_task(20.0), lone_task(200.0)
    assert not any(isinstance(a, Serve) for a in DistilledPolicy(never).decide(tight).values())
    sent = DistilledPolicy(never, last_call_s=30.0).decide(tight)
    served = {v: a.task_id for v, a in sent.items() if isinstance(a, Serve)}
    epoch = DistilledPolicy(never).epoch(tight)
    first = "ab"[int(np.argmin(epoch.start_time_s[:2] + epoch.leg_s[:2, 0]))]
    assert served == {first: "t"}
    waiting = DistilledPolicy(never, last_call_s=30.0).decide(loose)
    assert not any(isinstance(a, Serve) for a in waiting.values())
    hold = waiting["a"]  # a, landed, holds (b, airborne, makes for the station by greedy's rule)
    assert isinstance(hold, Hold)
    assert hold.until_s is not None
    assert hold.until_s == pytest.approx(loose.time_s + 200.0 - 30.0)
    wake_s = [hold.until_s]
    # The epoch that wake-up brings finds the call due, even a rounding error early (a hold
    # until that same moment again would bring no new epoch).
    later = replace(loose, time_s=float(wake_s[0]) - 1e-6)
    at_wake = DistilledPolicy(never, last_call_s=30.0).decide(later)
    assert {v: a.task_id for v, a in at_wake.items() if isinstance(a, Serve)} == {first: "t"}


def test_last_call_leaves_a_task_to_a_busy_vehicle_that_makes_it_in_time() -> None:
    """A task just past c, the busy vehicle: c reaches it with time to spare once done, so
    the last call leaves it to c; past c's reach, an idle vehicle is sent."""
    never = linear_net({"no_task": 50.0})
    near_c = lone_task(20.0, east_m=4300.0)
    epoch = DistilledPolicy(never).epoch(near_c)
    c_slack_s = float(epoch.window_close_s[0] - (epoch.start_time_s[2] + epoch.leg_s[2, 0]))
    assert c_slack_s > 30.0  # the premise: c makes it with more than 30 s to spare
    kept = DistilledPolicy(never, last_call_s=30.0).decide(near_c)
    assert not any(isinstance(a, Serve) for a in kept.values())
    beyond = DistilledPolicy(never, last_call_s=c_slack_s + 1.0).decide(near_c)
    assert [a.task_id for a in beyond.values() if isinstance(a, Serve)] == ["t"]


def test_defer_comes_from_the_checkpoint_unless_given(tmp_path: Path) -> None:
    import shutil

    from policies.distill.policy import DEFAULT_CHECKPOINT, make_policy
    from policies.registry import load as load_policy

    # The shipped checkpoint defers 600 s, 30 s for a vehicle on a task, with a last call 30 s
    # before a task is out of reach, tuned on the validation seeds
    # (experiments/results/validation/defer.md, last-call.md; docs/distilled.md).
    shipped = load_policy("distilled")
    assert isinstance(shipped, DistilledPolicy)
    assert (shipped.defer_s, shipped.defer_task_s, shipped.last_call_s) == (600.0, 30.0, 30.0)
    ck = tmp_path / "ck"
    shutil.copytree(DEFAULT_CHECKPOINT, ck)
    manifest = json.loads((ck / "manifest.json").read_text())
    del manifest["defer_s"], manifest["defer_task_s"], manifest["last_call_s"]
    (ck / "manifest.json").write_text(json.dumps(manifest))
    assert make_policy({"checkpoint": str(ck)}).defer_s is None  # none in the manifest: off
    (ck / "manifest.json").write_text(json.dumps({**manifest, "defer_s": 300.0, "defer_task_s": 45.0}))
    from_manifest = make_policy({"checkpoint": str(ck)})
    assert (from_manifest.defer_s, from_manifest.defer_task_s) == (300.0, 45.0)
    off = make_policy({"defer": "off"})
    assert (off.defer_s, off.defer_task_s) == (None, None)  # off switches both off
    given = make_policy({"defer": "90", "defer_task": "30"})
    assert (given.defer_s, given.defer_task_s) == (90.0, 30.0)
    assert make_policy({"checkpoint": str(ck)}).last_call_s is None  # none in the manifest: off
    (ck / "manifest.json").write_text(json.dumps({**manifest, "last_call_s": 25.0}))
    assert make_policy({"checkpoint": str(ck)}).last_call_s == 25.0
    assert make_policy({"checkpoint": str(ck), "last_call": "off"}).last_call_s is None
    assert make_policy({"last_call": "15"}).last_call_s == 15.0
    # Each rule the shipped manifest switches on can be switched off alone.
    alone = make_policy({"defer_task": "off"})
    assert (alone.defer_s, alone.defer_task_s, alone.last_call_s) == (600.0, None, 30.0)
    assert make_policy({"defer": "off", "defer_task": "off"}).defer_task_s is None
    with pytest.raises(ValueError, match="last_call"):
        load_policy("distilled:last_call=-5")
    with pytest.raises(ValueError, match="defer"):
        load_policy("distilled:defer=-1")
    with pytest.raises(ValueError, match="needs defer on"):
        load_policy("distilled:defer=off,defer_task=60")
