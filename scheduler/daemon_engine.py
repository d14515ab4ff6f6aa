"""The daemon-in-the-loop engine: one episode flown by the product, measured as the simulator's.

    metrics = run_daemon_episode(generate("temporal", 5, 1000), "greedy", 1000, speedup=100)

Where `policies.sim.EventSimulator` plays an episode in closed form, this one runs the whole
chain `uavsched demo` runs (`scheduler.demo.runner.run_episode`): an embedded MQTT broker on
a free port, the daemon configured as an operator would, the scenario's mock PX4 vehicles on
real MAVLink UDP in a thread, a feeder that submits each task over MQTT at its release time,
and a recorder of what the daemon published. It returns the same `EpisodeMetrics`, so the
paired machinery (`policies.sim.paired.PairedComparison`), the sweeps and the reports take
either engine's episodes. Mission time runs at `speedup` × wall time; an episode takes its
mission duration over the speedup in wall seconds (about 20 s at 100× for N = 5).

The fields, against the event engine's (docs/experiments.md, "Daemon in the loop"):

- `completion_rate`, `failure_rate`, `tasks_*`, `makespan_s`, `end_time_s`: from the task
  statuses the daemon published, in episode seconds since the first task could be sent. At
  the end the simulator's closing rule is applied to what is still open: a task held by a
  vehicle (assigned, in progress) counts as failed, one nobody holds (accepted, submitted,
  not released) as expired. Rejected and cancelled tasks (the daemon refused them; none in a
  healthy run) count in `tasks_total` only.
- `energy_wh`: drawn from the mock vehicles' batteries (their ground truth, losses included).
- `distance_m`: the horizontal track through the positions the daemon received (about every 2
  mission seconds at 100×), so corners are cut between two reports: a slight underestimate.
- `vehicles_lost`, `vehicles_stranded`: from the vehicles' flight records, as the demo counts
  them (docs/demo.md): lost = crashed or stranded, as the simulator counts its own.
- `decisions`: serve and charge decisions the daemon published, its safety supervisor's
  charges included (the simulator has no supervisor).
- `decision_epochs`, `decide_cpu_s`, `invalid_actions`: counted around the policy's
  `decide()` (its CPU time on the daemon's thread; an action for a free vehicle that serves
  a task the snapshot does not offer it, or charges at an unknown station, is invalid).
- `charges`: charges begun on a pad, as the vehicles reported them.
- `wall_s`: wall seconds of the episode (from the first task on; setting up is not in it).

The policy is loaded fresh and `reset(seed)` as the simulator does; the vehicles' gusts take
the same seed. Two runs of one seed still differ: the daemon's decisions follow wall-clock
timing (docs/experiments.md says how much, and why no virtual clock yet).

`play_jobs` runs episodes of either engine in a process pool (each job its own broker,
fleet and daemon; see `scheduler.demo.runner._open_daemon` for the ports) or on Ray.
"""

from __future__ import annotations

import asyncio
import dataclasses
import itertools
import logging
import math
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing import get_context
from typing import Any, Final, Literal

from mock_vehicle.scenarios import Scenario, generate
from policies import registry
from policies.interface import Charge, ClairvoyantPolicy, FleetSnapshot, MacroAction, Policy, Serve
from policies.sim.metrics import EpisodeMetrics
from policies.sim.paired import PairedComparison
from policies.sim.paired import play as play_event
from scheduler.demo.options import DEFAULT_SPEEDUP, MAX_SPEEDUP, MIN_SPEEDUP
from scheduler.demo.recorder import Recorder, TrackPoint

log = logging.getLogger(__name__)

Engine = Literal["event", "daemon"]
ENGINES: Final[tuple[Engine, ...]] = ("event", "daemon")
HELD_STATES: Final = frozenset({"assigned", "in_progress"})
NOT_COUNTED_STATES: Final = frozenset({"rejected", "cancelled"})


class DaemonEngineError(RuntimeError):
    """The episode could not be flown through the daemon (a policy it cannot run, a chain that
    failed on the way)."""


# ---- the policy, metered --------------------------------------------------------------------------


class DecideMeter:
    """Counts the daemon's calls of `policy.decide` (decision epochs), their CPU time on the
    calling thread, and the invalid actions they returned. Installed on the policy object
    itself (its `decide` attribute), so the daemon and its micro level see the same object."""

    def __init__(self, policy: Policy) -> None:
        self.epochs = 0
        self.cpu_s = 0.0
        self.invalid = 0
        inner = policy.decide

        def decide(snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
            started = time.thread_time()
            try:
                actions = inner(snapshot)
            finally:
                self.cpu_s += time.thread_time() - started
                self.epochs += 1
            self.invalid += invalid_actions(snapshot, actions)
            return actions

        # An instance attribute shadows the method: the policy object stays what it is (its
        # class, its micro level) for the daemon's isinstance and getattr checks.
        setattr(policy, "decide", decide)  # noqa: B010 (mypy forbids assigning to a method)


def invalid_actions(snapshot: FleetSnapshot, actions: Mapping[str, MacroAction]) -> int:
    """Actions for free vehicles that the simulator would refuse: serving a task that is not
    open, held by another vehicle, or already given to another vehicle in the same answer;
    charging at an unknown station or to a target outside (0, 1]."""
    free = {v.id for v in snapshot.free_vehicles}
    stations = {s.id for s in snapshot.stations}
    taken: set[str] = set()
    bad = 0
    for vehicle_id, action in actions.items():
        if vehicle_id not in free:
            continue  # the simulator, like the daemon, only reads the free vehicles' actions
        if isinstance(action, Serve):
            task = snapshot.find_task(action.task_id)
            held = task is not None and task.assigned_to not in (None, vehicle_id)
            if task is None or held or action.task_id in taken:
                bad += 1
            taken.add(action.task_id)
        elif isinstance(action, Charge) and (
            action.station_id not in stations or not 0.0 < action.target_soc <= 1.0
        ):
            bad += 1
    return bad


# ---- one episode ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DaemonEpisode:
    """One daemon-in-the-loop episode: its `EpisodeMetrics` and what only this engine has."""

    metrics: EpisodeMetrics
    tasks_rejected: int
    tasks_cancelled: int
    tasks_open: int
    """Not terminal when the episode ended (counted as failed or expired in `metrics`)."""
    finished_by: str
    speedup: float
    loop_lag_s: dict[str, float]

    def extras(self) -> dict[str, Any]:
        """Everything but the metrics, as plain JSON values."""
        out = dataclasses.asdict(self)
        del out["metrics"]
        return out


def check_speedup(speedup: float) -> None:
    """`ValueError` unless `speedup` is one the demo's chain runs at."""
    if not (math.isfinite(speedup) and MIN_SPEEDUP <= speedup <= MAX_SPEEDUP):
        raise ValueError(f"--speedup must be in [{MIN_SPEEDUP:g}, {MAX_SPEEDUP:g}], got {speedup:g}")


async def daemon_episode(
    scenario: Scenario,
    policy_name: str,
    seed: int,
    *,
    speedup: float = DEFAULT_SPEEDUP,
    mqtt_url: str | None = None,
) -> DaemonEpisode:
    """Fly one episode of `scenario` with the policy `policy_name` (a registry spec) through the
    daemon; `mqtt_url` None starts an embedded broker on a free port."""
    from scheduler.demo.options import DemoError
    from scheduler.demo.runner import EpisodeSpec, run_episode

    check_speedup(speedup)
    policy = registry.load(policy_name)
    if isinstance(policy, ClairvoyantPolicy):
        raise DaemonEngineError(
            f"{policy_name!r} plans the whole episode in advance; the daemon only learns of a task "
            "when it is submitted"
        )
    policy.reset(seed)  # as the simulator does before its first decision
    meter = DecideMeter(policy)
    try:
        run = await run_episode(EpisodeSpec(scenario, policy_name, policy, seed, speedup, mqtt_url))
    except DemoError as err:
        raise DaemonEngineError(str(err)) from err
    if run.metrics is None:
        raise DaemonEngineError("the episode was stopped before it began")
    demo = run.metrics
    counts = closing_counts(run.recorder)
    fields: dict[str, Any] = {
        "makespan_s": demo.makespan_s,
        "completion_rate": demo.completion_rate,
        "energy_wh": demo.energy_wh,
        "failure_rate": counts["failed"] / demo.tasks_total if demo.tasks_total else 0.0,
        "vehicles_lost": demo.vehicles_lost,
        "tasks_total": demo.tasks_total,
        "tasks_completed": demo.tasks_completed,
        "tasks_failed": counts["failed"],
        "tasks_expired": counts["expired"],
        "decisions": demo.decisions,
        "decision_epochs": meter.epochs,
        "invalid_actions": meter.invalid,
        "charges": demo.charges,
        "end_time_s": demo.end_time_s,
        "wall_s": demo.wall_s,
        "decide_cpu_s": meter.cpu_s,
        "distance_m": sum(track_length_m(v.track) for v in run.recorder.vehicles.values()),
        "vehicles_stranded": demo.vehicles_stranded,
    }
    return DaemonEpisode(
        EpisodeMetrics(**fields),
        tasks_rejected=demo.tasks_rejected,
        tasks_cancelled=demo.tasks_cancelled,
        tasks_open=demo.tasks_open,
        finished_by=run.finished_by,
        speedup=speedup,
        loop_lag_s=run.loop_lag_s,
    )


def closing_counts(recorder: Recorder) -> dict[str, int]:
    """Failed and expired tasks with the simulator's closing rule applied to the open ones."""
    failed = expired = 0
    for record in recorder.tasks.values():
        if record.state == "failed" or record.state in HELD_STATES:
            failed += 1
        elif record.state == "expired" or not (record.terminal or record.state in NOT_COUNTED_STATES):
            expired += 1
    return {"failed": failed, "expired": expired}


def track_length_m(track: Sequence[TrackPoint]) -> float:
    """Horizontal length of a polyline of track points (metres)."""
    return sum(math.hypot(b.east_m - a.east_m, b.north_m - a.north_m) for a, b in itertools.pairwise(track))


def run_daemon_episode(
    scenario: Scenario, policy_name: str, seed: int, *, speedup: float = DEFAULT_SPEEDUP
) -> EpisodeMetrics:
    """`daemon_episode` on a fresh event loop; its metrics."""
    return asyncio.run(daemon_episode(scenario, policy_name, seed, speedup=speedup)).metrics


def play_daemon(
    spec: str, scenario: str, n: int, seed: int, speedup: float = DEFAULT_SPEEDUP
) -> EpisodeMetrics:
    """As `policies.sim.paired.play`, through the daemon: the scenario and the vehicles share `seed`."""
    return run_daemon_episode(generate(scenario, n, seed), spec, seed, speedup=speedup)


# ---- many episodes, either engine -------------------------------------------------------------------


@dataclass(frozen=True)
class EngineJob:
    """One episode: `policy` on (`scenario`, `n`, `seed`) by `engine` (`speedup`: daemon only)."""

    engine: Engine
    policy: str
    scenario: str
    n: int
    seed: int
    speedup: float = DEFAULT_SPEEDUP


def play_job(job: EngineJob) -> EpisodeMetrics:
    if job.engine == "event":
        return play_event(job.policy, job.scenario, job.n, job.seed)
    return play_daemon(job.policy, job.scenario, job.n, job.seed, job.speedup)


def play_jobs(
    jobs: Sequence[EngineJob],
    workers: int | None = None,
    ray_address: str | None = None,
    on_done: Callable[[int, EpisodeMetrics], None] | None = None,
) -> list[EpisodeMetrics]:
    """The episodes, in order: serially, in `workers` spawned processes when > 1, or as Ray
    tasks with `ray_address` ("local" starts a local instance with `workers` CPUs). Each
    daemon episode brings its own broker, fleet and daemon on ports of its own.
    `on_done(index, metrics)` is called as each one finishes."""
    results: dict[int, EpisodeMetrics] = {}

    def done(i: int, metrics: EpisodeMetrics) -> None:
        results[i] = metrics
        if on_done is not None:
            on_done(i, metrics)

    if ray_address is not None:
        with _ray(ray_address, workers or 1) as ray:
            remote = ray.remote(play_job)
            pending = {remote.remote(job): i for i, job in enumerate(jobs)}
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    done(pending.pop(ref), ray.get(ref))
    elif workers is None or workers <= 1 or len(jobs) <= 1:
        for i, job in enumerate(jobs):
            done(i, play_job(job))
    else:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
            futures = {pool.submit(play_job, job): i for i, job in enumerate(jobs)}
            for future in as_completed(futures):
                done(futures[future], future.result())
    return [results[i] for i in range(len(jobs))]


@contextmanager
def _ray(address: str, workers: int) -> Iterator[Any]:
    try:
        import ray  # type: ignore[import-not-found, unused-ignore]
    except ImportError as err:
        raise RuntimeError("--ray-address needs Ray: pip install 'uavsched[ray]'") from err
    started_here = not ray.is_initialized()
    if started_here:
        if address == "local":
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    try:
        yield ray
    finally:
        if started_here:
            ray.shutdown()


def evaluate_engine(
    engine: Engine,
    spec: str,
    scenario: str,
    n: int,
    seeds: Sequence[int],
    *,
    speedup: float = DEFAULT_SPEEDUP,
    workers: int | None = None,
    ray_address: str | None = None,
) -> list[EpisodeMetrics]:
    """`spec` on every seed by `engine`, in seed order."""
    jobs = [EngineJob(engine, spec, scenario, n, s, speedup) for s in seeds]
    return play_jobs(jobs, workers, ray_address)


def compare_engine(
    engine: Engine,
    policy_a: str,
    policy_b: str,
    scenario: str,
    n: int,
    seeds: Sequence[int],
    *,
    speedup: float = DEFAULT_SPEEDUP,
    workers: int | None = None,
    ray_address: str | None = None,
) -> PairedComparison:
    """Both policies on every seed by the same `engine` (one pool for all the episodes), paired."""
    jobs = [EngineJob(engine, spec, scenario, n, s, speedup) for spec in (policy_a, policy_b) for s in seeds]
    runs = play_jobs(jobs, workers, ray_address)
    k = len(seeds)
    return PairedComparison(policy_a, policy_b, scenario, n, tuple(seeds), tuple(runs[:k]), tuple(runs[k:]))
