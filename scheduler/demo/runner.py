"""`uavsched demo`: the whole chain on one machine, started and stopped in one process.

    result = asyncio.run(run_demo(DemoOptions(n=3, speedup=200, out_dir=tmp)))
    result = run_demo_blocking(DemoOptions())      # what the CLI calls: Ctrl-C/SIGTERM handled

In order: an MQTT broker (embedded, on a free loopback port, unless `--mqtt` names one); the
recorder's MQTT subscriptions; the scenario's mock vehicles on real MAVLink UDP (in a thread,
see `scheduler.demo.fleet`); the daemon, configured as an operator would configure it (a
YAML file through `load_config`, the environment ignored); then, once every vehicle is heard,
the feeder publishes the tasks at their release times. It ends when every task is terminal,
when the scenario's horizon passes, or on Ctrl-C / SIGTERM; everything is stopped in reverse
order (no thread, socket or task left), then `metrics.json`, `events.jsonl`, `map.png` and
`timeline.png` are written and the summary printed.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import math
import secrets
import signal
import socket
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Final, Protocol

import aiomqtt
import yaml
from rich.console import Console
from rich.live import Live

import mavlink_bridge as mb
from mavlink_bridge.state import VehicleState
from mavlink_bridge.transport import Address
from mock_vehicle.geo import GeoOrigin
from mock_vehicle.px4.flight_record import FlightRecord
from mock_vehicle.scenarios import Scenario, generate
from policies import registry
from policies.interface import Policy
from policies.sim import EpisodeMetrics
from scheduler.bus import BusError, MqttBus
from scheduler.config import ConfigError, DaemonConfig, load_config
from scheduler.daemon import Daemon
from scheduler.demo.clock import EpisodeClock, LoopLag
from scheduler.demo.feeder import TaskFeeder
from scheduler.demo.fleet import FleetThread, ReportSink
from scheduler.demo.live_view import DemoInfo, LiveView, PlainLog
from scheduler.demo.options import DemoError, DemoInputError, DemoOptions, mqtt_host_port
from scheduler.demo.plots import PlotTitle, draw_map, draw_timeline
from scheduler.demo.recorder import DemoEvent, EventListener, Recorder
from scheduler.demo.results import (
    DemoMetrics,
    SimRun,
    demo_metrics,
    fast_simulator,
    metrics_document,
    summary_table,
    write_metrics,
)
from scheduler.embedded_broker import EmbeddedBroker, EmbeddedBrokerError
from scheduler.micro_exec import MicroStats
from scheduler.mqtt_api import Topics

log = logging.getLogger(__name__)

SAMPLE_EVERY_S: Final = 0.1  # wall: enough for the view and the map (position comes faster)
REFRESH_EVERY_S: Final = 0.25  # wall: the live view
PROBE_TIMEOUT_S: Final = 3.0
LATE_WARNING_MISSION_S: Final = 20.0  # loop lateness (p99, in mission seconds) worth a note
WATCHDOG_S: Final = 0.5  # wall: the daemon's default 5 s would be 500 mission seconds at 100×
PORT_ATTEMPTS: Final = 5  # free UDP ports tried for the daemon's link (see _open_daemon)

MAP_PNG: Final = "map.png"
TIMELINE_PNG: Final = "timeline.png"
METRICS_JSON: Final = "metrics.json"
EVENTS_JSONL: Final = "events.jsonl"


@dataclass(frozen=True)
class DemoResult:
    info: DemoInfo
    metrics: DemoMetrics | None
    """None when the demo was stopped before the episode began."""
    fast_sim: EpisodeMetrics | None
    files: dict[str, Path] = field(default_factory=dict)
    interrupted: bool = False
    finished_by: str = ""
    """One of: all tasks terminal, horizon, interrupted."""
    flight_records: dict[str, FlightRecord] = field(default_factory=dict)
    """What each vehicle actually flew, by name (the mock's ground truth)."""


# ---- entry points -------------------------------------------------------------------------------


def run_demo_blocking(options: DemoOptions, console: Console | None = None) -> DemoResult:
    """Run the demo on a fresh event loop. The first SIGINT/SIGTERM ends the episode early (the
    outputs are still written); a second one cancels the clean-up's waits."""

    async def main() -> DemoResult:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        me = asyncio.current_task()
        signals = 0

        def on_signal() -> None:
            nonlocal signals
            signals += 1
            if signals == 1:
                stop.set()
            elif me is not None:
                me.cancel()

        installed = []
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):  # not the main thread
                loop.add_signal_handler(sig, on_signal)
                installed.append(sig)
        try:
            return await run_demo(options, console=console, stop=stop)
        finally:
            for sig in installed:
                loop.remove_signal_handler(sig)

    return asyncio.run(main())


async def run_demo(
    options: DemoOptions, *, console: Console | None = None, stop: asyncio.Event | None = None
) -> DemoResult:
    """Run the demo; `stop` set ends it early. `DemoInputError` for bad input, `DemoError` when
    something failed on the way."""
    scenario, policy_name, policy = _resolve(options)
    out_dir = _prepare_out_dir(options.out_dir)
    console = console if console is not None else Console()
    live = options.live if options.live is not None else console.is_terminal
    spec = EpisodeSpec(
        scenario, policy_name, policy, options.seed, options.speedup, options.mqtt_url,
        options.attach_timeout_s,
    )  # fmt: skip
    run = await run_episode(
        spec,
        stop=stop,
        listeners=() if live else (PlainLog(console),),
        show=(lambda view: _live_display(view, console)) if live else None,
    )
    info, metrics, finished_by = run.info, run.metrics, run.finished_by
    if metrics is None:
        return DemoResult(info, None, None, interrupted=True, finished_by="interrupted")
    sim_run = fast_simulator(scenario, policy_name, options.seed)
    sim = sim_run.metrics
    files = _write_outputs(
        out_dir, run.recorder, info, metrics, sim_run, run.end_t, finished_by, run.loop_lag_s
    )
    console.print(summary_table(info, metrics, sim, sim_run.micro_decisions))
    late_mission_s = run.loop_lag_p99_s * options.speedup
    if late_mission_s > LATE_WARNING_MISSION_S:
        console.print(
            f"note: the event loop ran up to {run.loop_lag_p99_s:.2f} s late (p99), {late_mission_s:.0f} "
            f"mission seconds at {options.speedup:g}×: this machine is busy, so the demo's figures "
            "drift from the simulator's; a lower --speedup helps",
            highlight=False,
        )
    console.print(
        f"finished by: {finished_by}; wrote {', '.join(str(p) for p in files.values())}", highlight=False
    )
    return DemoResult(
        info, metrics, sim, files, finished_by == "interrupted", finished_by, run.flight_records
    )


# ---- one episode through the whole chain ------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeSpec:
    """What one episode flies: the scenario, the policy (its spec and the loaded object the
    daemon gets), the seed of the vehicles' gusts, the speedup, and the broker (None: an
    embedded one on a free port)."""

    scenario: Scenario
    policy_name: str
    policy: Policy
    seed: int
    speedup: float
    mqtt_url: str | None = None
    attach_timeout_s: float = 20.0


@dataclass(frozen=True)
class EpisodeRun:
    """What one episode saw (`run_episode`). `metrics` is None when it was stopped before the
    episode began (while the vehicles were attaching)."""

    info: DemoInfo
    recorder: Recorder
    metrics: DemoMetrics | None
    end_t: float
    """Episode (mission) seconds at the end."""
    finished_by: str
    """One of: all tasks terminal, horizon, interrupted."""
    loop_lag_s: dict[str, float]
    """How late the event loop woke: p50, p99, max (wall seconds)."""
    loop_lag_p99_s: float
    flight_records: dict[str, FlightRecord] = field(default_factory=dict)
    """What each vehicle actually flew, by name (`FleetThread.records`)."""


Show = Callable[[LiveView], contextlib.AbstractContextManager[Live]]
"""Opens the live view around the episode (the demo on a terminal); None shows nothing."""


class EpisodeFleet(Protocol):
    """The mock vehicles as an episode uses them (`FleetThread`'s surface)."""

    async def start(self) -> None: ...

    async def stop(self) -> None: ...

    def energy_wh(self) -> float: ...

    def crashed(self) -> list[str]: ...

    def stranded(self) -> list[str]: ...

    def records(self) -> dict[str, FlightRecord]: ...


FleetFactory = Callable[[Scenario, Address, float, int, ReportSink], EpisodeFleet]
"""`factory(scenario, gcs address, speedup, seed, report sink)`: the episode's vehicles."""


def _fleet_thread(
    scenario: Scenario, gcs: Address, speedup: float, seed: int, on_report: ReportSink
) -> EpisodeFleet:
    return FleetThread(scenario, gcs, speedup=speedup, seed=seed, on_report=on_report)


async def run_episode(
    spec: EpisodeSpec,
    *,
    stop: asyncio.Event | None = None,
    listeners: Iterable[EventListener] = (),
    show: Show | None = None,
    fleet_factory: FleetFactory = _fleet_thread,
) -> EpisodeRun:
    """One episode through the broker, the daemon, the mock fleet and the feeder, started and
    stopped in order; no files, no console. `stop` set ends it early; `listeners` get every
    event as it is recorded. `fleet_factory` makes the vehicles (default: in a thread of their
    own, `scheduler.demo.fleet`). `DemoError` when something failed on the way."""
    scenario = spec.scenario
    stop = stop if stop is not None else asyncio.Event()
    fleet_id = f"demo-{secrets.token_hex(4)}"  # its own topics, also on a shared broker
    topics = Topics(fleet_id)
    clock = EpisodeClock()
    recorder = Recorder(scenario, topics, clock, listeners=listeners)
    info = DemoInfo(
        scenario.name, scenario.n_vehicles, spec.seed, spec.policy_name, spec.speedup,
        spec.mqtt_url or "embedded", scenario.horizon_s,
    )  # fmt: skip
    recorder.emit(DemoEvent(0.0, "demo_started", details=_start_details(info, len(scenario.tasks))))

    try:
        async with contextlib.AsyncExitStack() as stack:
            host, port, info = await _enter_broker(stack, spec, info)
            workdir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="uavsched-demo-")))
            feed_bus = await _enter_clients(stack, recorder, host, port, fleet_id)

            def config_for(udp_port: int) -> DaemonConfig:
                return _daemon_config(
                    scenario, fleet_id, udp_port, host, port, spec.policy_name, spec.speedup, workdir
                )

            daemon, fleet = await _enter_daemon_and_fleet(stack, spec, config_for, fleet_factory, recorder)
            await _wait_attached(daemon, recorder, spec.attach_timeout_s, stop)
            if stop.is_set():
                return EpisodeRun(info, recorder, None, 0.0, "interrupted", {}, 0.0)
            feeder = TaskFeeder(feed_bus, topics, scenario, clock, spec.speedup, recorder.on_submitted)
            flown = await _fly(_Flight(scenario, daemon, fleet, recorder, clock, feeder), info, stop, show)
            # Leaving the stack stops, in reverse: the daemon, the vehicles, the MQTT clients, the
            # daemon's temporary store, the broker.

    except (BusError, mb.BridgeError, OSError) as err:
        # The broker went away, a socket could not be opened…: a failed run, not bad input.
        raise DemoError(f"the demo failed: {err}") from err

    metrics = demo_metrics(
        recorder,
        energy_wh=flown.energy_wh,
        vehicles_crashed=flown.vehicles_crashed,
        vehicles_stranded=flown.vehicles_stranded,
        end_time_s=flown.end_t,
        wall_s=flown.wall_s,
        micro=flown.micro,
    )
    lag_s, lag_p99_s = flown.lag.summary(), flown.lag.quantile(0.99)
    return EpisodeRun(
        info, recorder, metrics, flown.end_t, flown.finished_by, lag_s, lag_p99_s, fleet.records()
    )


# ---- the episode's parts, in the order run_episode enters them ---------------------------------------


async def _enter_broker(
    stack: contextlib.AsyncExitStack, spec: EpisodeSpec, info: DemoInfo
) -> tuple[str, int, DemoInfo]:
    """The broker's host and port: an embedded one entered on `stack` (and `info` saying so), or
    the one `spec.mqtt_url` names, probed first."""
    if spec.mqtt_url is not None:
        host, port = mqtt_host_port(spec.mqtt_url)
        await _probe_broker(spec.mqtt_url, host, port)
        return host, port, info
    try:
        broker = await stack.enter_async_context(EmbeddedBroker())
    except EmbeddedBrokerError as err:
        raise DemoError(str(err)) from err
    # Loopback only, made for this run: the daemon's warning about a broker without
    # credentials (right beside a fleet) says nothing here.
    stack.enter_context(_quiet_about_credentials())
    return broker.host, broker.port, replace(info, broker=f"embedded {broker.url}")


async def _enter_clients(
    stack: contextlib.AsyncExitStack, recorder: Recorder, host: str, port: int, fleet_id: str
) -> MqttBus:
    """The recorder's MQTT client, connected and subscribed, then the feeder's (returned)."""
    watch_bus = _client_bus(host, port, f"uavsched-{fleet_id}-watch")
    recorder.subscribe(watch_bus)
    await stack.enter_async_context(watch_bus)
    await watch_bus.wait_connected(timeout_s=10.0)  # subscribed before the daemon says anything
    return await stack.enter_async_context(_client_bus(host, port, f"uavsched-{fleet_id}-feeder"))


async def _enter_daemon_and_fleet(
    stack: contextlib.AsyncExitStack,
    spec: EpisodeSpec,
    config_for: Callable[[int], DaemonConfig],
    fleet_factory: FleetFactory,
    recorder: Recorder,
) -> tuple[Daemon, EpisodeFleet]:
    """The daemon, then the vehicles sending to it; on `stack`, the daemon stops first."""
    # The daemon holds its MAVLink port before any vehicle sends to it (see _open_daemon).
    daemon, udp_port = await _open_daemon(config_for, spec.policy)
    try:
        gcs = ("127.0.0.1", udp_port)
        fleet = fleet_factory(spec.scenario, gcs, spec.speedup, spec.seed, recorder.on_report)
        stack.push_async_callback(fleet.stop)
        await fleet.start()
    except BaseException:
        await daemon.__aexit__(None, None, None)
        raise
    stack.push_async_exit(daemon)  # stopped before the vehicles: they fly on meanwhile
    return daemon, fleet


@dataclass(frozen=True)
class _Flight:
    """What flies the episode once every vehicle is attached."""

    scenario: Scenario
    daemon: Daemon
    fleet: EpisodeFleet
    recorder: Recorder
    clock: EpisodeClock
    feeder: TaskFeeder


@dataclass(frozen=True)
class _Flown:
    """How the episode ended, read before anything is stopped."""

    finished_by: str
    end_t: float
    """Episode (mission) seconds at the end."""
    wall_s: float
    energy_wh: float
    vehicles_crashed: int
    vehicles_stranded: int
    micro: MicroStats | None
    lag: LoopLag


async def _fly(flight: _Flight, info: DemoInfo, stop: asyncio.Event, show: Show | None) -> _Flown:
    """The episode from time zero: the feeder submits, `_watch` samples until it ends; then the
    world's ground truth at the end, before the vehicles fly on through the shutdown."""
    daemon, recorder, clock = flight.daemon, flight.recorder, flight.clock
    clock.start(daemon.mission_now)
    wall_start = time.monotonic()
    # Time zero of the episode: what the vehicles reported before it (while the daemon
    # attached them) is logged at 0.
    recorder.emit(DemoEvent(0.0, "episode_started", details={"broker": info.broker}))
    feeder_task = asyncio.create_task(flight.feeder.run(), name="demo-feeder")
    lag = LoopLag()
    lag_task = asyncio.create_task(lag.run(), name="demo-loop-lag")
    view = LiveView(recorder, info, flight.fleet.energy_wh, wall_start)
    try:
        finished_by = await _watch(daemon, recorder, clock, flight.scenario, feeder_task, stop, view, show)
    finally:
        feeder_task.cancel()
        lag_task.cancel()
        await asyncio.gather(feeder_task, lag_task, return_exceptions=True)
    end_t = clock.now()
    wall_s = time.monotonic() - wall_start
    energy_wh, crashed, stranded = flight.fleet.energy_wh(), flight.fleet.crashed(), flight.fleet.stranded()
    micro = daemon.micro_exec.stats.snapshot() if daemon.micro_exec is not None else None
    recorder.sample(_states(daemon))
    recorder.finish(end_t, finished_by)
    return _Flown(finished_by, end_t, wall_s, energy_wh, len(crashed), len(stranded), micro, lag)


# ---- setting up -----------------------------------------------------------------------------------


def _resolve(options: DemoOptions) -> tuple[Scenario, str, Policy]:
    options.check()
    try:
        scenario = generate(options.scenario, options.n, options.seed)
    except (KeyError, ValueError) as err:
        raise DemoInputError(str(err)) from err
    # Read at call time: the default becomes the trained checkpoint once there is one.
    policy_name = options.policy if options.policy is not None else registry.DEFAULT_POLICY
    try:
        policy = registry.load(policy_name)
    except (LookupError, OSError, ValueError) as err:
        raise DemoInputError(str(err)) from err
    return scenario, policy_name, policy


def _prepare_out_dir(out_dir: Path) -> Path:
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise DemoInputError(f"--out {out_dir}: cannot create the directory: {err.strerror or err}") from err
    return out_dir


async def _probe_broker(url: str, host: str, port: int) -> None:
    """`DemoInputError` unless an MQTT broker accepts an anonymous connection at host:port."""
    try:
        async with aiomqtt.Client(
            host, port, identifier=f"uavsched-demo-probe-{secrets.token_hex(4)}", timeout=PROBE_TIMEOUT_S
        ):
            pass
    except aiomqtt.MqttError as err:
        raise DemoInputError(f"--mqtt {url}: cannot connect to an MQTT broker there: {err}") from err
    except OSError as err:
        raise DemoInputError(f"--mqtt {url}: cannot connect: {err.strerror or err}") from err


def _client_bus(host: str, port: int, client_id: str) -> MqttBus:
    # Short-lived clients of the demo: no persistent session left behind on the broker.
    return MqttBus(
        host, port, client_id=client_id, persistent_session=False, reconnect_min_s=0.2, reconnect_max_s=2.0
    )


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


async def _open_daemon(config_for: Callable[[int], DaemonConfig], policy: Policy) -> tuple[Daemon, int]:
    """The daemon, entered, listening on a free UDP port of loopback; and that port.

    The port is picked free, closed, then bound again by the daemon's link: another process
    (a parallel episode's vehicles, anything on the machine) can take it in between. Nothing
    sends to it before the daemon holds it (the vehicles start after), and the link's socket
    does not share ports (no SO_REUSEADDR/SO_REUSEPORT), so a port taken meanwhile fails the
    bind loudly (EADDRINUSE) and another one is tried; once bound, it is this episode's alone."""
    for _ in range(PORT_ATTEMPTS - 1):
        udp_port = _free_udp_port()
        daemon = Daemon(config_for(udp_port), policy=policy)
        try:
            await daemon.__aenter__()
        except mb.BridgeError as err:
            await daemon.__aexit__(None, None, None)  # its bus and store, opened before the link
            if not _address_in_use(err):
                raise
            log.info("UDP port %d was taken before the daemon bound it; trying another", udp_port)
            continue
        return daemon, udp_port
    udp_port = _free_udp_port()
    daemon = Daemon(config_for(udp_port), policy=policy)
    try:
        await daemon.__aenter__()
    except BaseException:
        await daemon.__aexit__(None, None, None)
        raise
    return daemon, udp_port


def _address_in_use(err: BaseException) -> bool:
    cause = err.__cause__
    return isinstance(cause, OSError) and cause.errno == errno.EADDRINUSE


def _daemon_config(
    scenario: Scenario,
    fleet_id: str,
    udp_port: int,
    mqtt_host: str,
    mqtt_port: int,
    policy: str,
    speedup: float,
    workdir: Path,
) -> DaemonConfig:
    """The daemon's config for this run, written and loaded as an operator's would be.

    The environment is ignored (`env={}`): a `UAVSCHED_TIME_SCALE` left in the shell must not
    desynchronise the daemon's clock from the vehicles'."""
    geo = GeoOrigin(scenario.origin.lat_deg, scenario.origin.lon_deg, scenario.origin.alt_m)
    stations = []
    for st in scenario.stations:
        lat, lon, _ = geo.to_geodetic(st.east_m, st.north_m)
        entry: dict[str, Any] = {"id": st.id, "lat_deg": lat, "lon_deg": lon, "pads": st.pads}
        entry["charge_power_w"] = st.charge_power_w
        entry["cv_knee_soc"] = st.cv_knee_soc
        if st.swap_time_s is not None:
            entry["swap_time_s"] = st.swap_time_s
        stations.append(entry)
    data: dict[str, Any] = {
        "fleet_id": fleet_id,
        "origin": scenario.origin.model_dump(),
        "area": scenario.area.model_dump(),
        "vehicles": [
            {
                "id": v.id,
                "url": f"udpin://127.0.0.1:{udp_port}",  # one link for the whole fleet
                "system_id": i + 1,  # MockFleet numbers its vehicles from 1 in scenario order
                "state_of_health": v.state_of_health,
            }
            for i, v in enumerate(scenario.fleet.vehicles)
        ],
        "stations": stations,
        "mqtt": {"url": f"mqtt://{mqtt_host}:{mqtt_port}"},
        "policy": policy,
        "store_path": "store.db",
        "time_scale": speedup,
        "vehicle_spec": scenario.fleet.spec.model_dump(),
        "watchdog_s": WATCHDOG_S,
        "log_level": "WARNING",
    }
    path = workdir / "fleet.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    try:
        return load_config(path, env={})
    except ConfigError as err:  # a bug of ours, not the user's input
        raise DemoError(f"the demo built an invalid daemon config: {err}") from err


def _start_details(info: DemoInfo, n_tasks: int) -> dict[str, Any]:
    return {
        "scenario": info.scenario,
        "n": info.n,
        "seed": info.seed,
        "policy": info.policy,
        "speedup": info.speedup,
        "broker": info.broker,
        "tasks": n_tasks,
        "horizon_s": info.horizon_s,
    }


def _states(daemon: Daemon) -> dict[str, VehicleState | None]:
    return {tv.id: tv.state for tv in daemon.vehicles.values()}


async def _wait_attached(daemon: Daemon, recorder: Recorder, timeout_s: float, stop: asyncio.Event) -> None:
    """Until the daemon has every vehicle's telemetry (position and battery) and is done
    recovering; `DemoError` naming the missing ones after `timeout_s`."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not stop.is_set():
        recorder.sample(_states(daemon))
        missing = [
            tv.id
            for tv in daemon.vehicles.values()
            if tv.vehicle is None or tv.recovering or not _has_fix(tv.state)
        ]
        if not missing:
            return
        if loop.time() > deadline:
            raise DemoError(
                f"{len(missing)} of {len(daemon.vehicles)} vehicles not ready on MAVLink within "
                f"{timeout_s:g} s: {', '.join(missing)}"
            )
        await asyncio.sleep(0.05)


def _has_fix(state: VehicleState | None) -> bool:
    return state is not None and not math.isnan(state.lat_deg) and not math.isnan(state.battery_remaining_pct)


# ---- running ----------------------------------------------------------------------------------------


async def _watch(
    daemon: Daemon,
    recorder: Recorder,
    clock: EpisodeClock,
    scenario: Scenario,
    feeder: asyncio.Task[None],
    stop: asyncio.Event,
    view: LiveView,
    show: Show | None,
) -> str:
    """Sample and show until every task is terminal, the horizon passes, or `stop`; say which."""
    with contextlib.ExitStack() as stack:
        display = stack.enter_context(show(view)) if show is not None else None
        last_refresh = 0.0
        while True:
            recorder.sample(_states(daemon))
            recorder.refresh_phases()
            if feeder.done() and not feeder.cancelled() and feeder.exception() is not None:
                raise DemoError(f"the task feeder failed: {feeder.exception()}")
            if recorder.all_terminal():
                finished_by = "all tasks terminal"
            elif clock.now() > scenario.horizon_s:
                finished_by = "horizon"
            elif stop.is_set():
                finished_by = "interrupted"
            else:
                finished_by = ""
            now = time.monotonic()
            if display is not None and (finished_by or now - last_refresh >= REFRESH_EVERY_S):
                display.refresh()
                last_refresh = now
            if finished_by:
                return finished_by
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), SAMPLE_EVERY_S)


@contextlib.contextmanager
def _live_display(view: LiveView, console: Console) -> Iterator[Live]:
    """The demo's live view on a terminal, with log lines printed above it."""
    live = Live(view, console=console, auto_refresh=False, redirect_stdout=True, redirect_stderr=True)
    with live, _logging_into_live():
        yield live


class _NoCredentialsWarning(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "without credentials" not in str(record.msg)


@contextlib.contextmanager
def _quiet_about_credentials() -> Iterator[None]:
    bus_log, quiet = logging.getLogger("scheduler.bus"), _NoCredentialsWarning()
    bus_log.addFilter(quiet)
    try:
        yield
    finally:
        bus_log.removeFilter(quiet)


@contextlib.contextmanager
def _logging_into_live() -> Iterator[None]:
    """Point the root logger's console handlers at the stdout/stderr proxies rich's `Live` has
    put in `sys.stdout` / `sys.stderr`, while the live view runs: a warning then prints above
    the view instead of through it."""
    swapped: list[tuple[logging.StreamHandler[Any], Any]] = []
    for handler in logging.getLogger().handlers:
        if not isinstance(handler, logging.StreamHandler):
            continue
        if handler.stream in (sys.__stderr__, getattr(sys.stderr, "rich_proxied_file", None)):
            swapped.append((handler, handler.setStream(sys.stderr)))
        elif handler.stream in (sys.__stdout__, getattr(sys.stdout, "rich_proxied_file", None)):
            swapped.append((handler, handler.setStream(sys.stdout)))
    try:
        yield
    finally:
        for handler, old in swapped:
            handler.setStream(old)


# ---- outputs ------------------------------------------------------------------------------------------


def _write_outputs(
    out_dir: Path,
    recorder: Recorder,
    info: DemoInfo,
    metrics: DemoMetrics,
    sim_run: SimRun,
    end_t: float,
    finished_by: str,
    loop_lag: dict[str, float],
) -> dict[str, Path]:
    files = {name: out_dir / name for name in (METRICS_JSON, EVENTS_JSONL, MAP_PNG, TIMELINE_PNG)}
    interrupted = finished_by == "interrupted"
    sim = sim_run.metrics
    try:
        document = metrics_document(
            info, metrics, sim, interrupted=interrupted, finished_by=finished_by, loop_lag_s=loop_lag,
            sim_micro_decisions=sim_run.micro_decisions,
        )  # fmt: skip
        write_metrics(files[METRICS_JSON], document)
        recorder.write_events(files[EVENTS_JSONL])
        title = PlotTitle(
            info.scenario,
            info.n,
            info.seed,
            info.policy_label,
            metrics.completion_rate,
            metrics.tasks_completed,
            metrics.tasks_total,
            float(sim.completion_rate),
        )
        draw_map(recorder, title, files[MAP_PNG])
        draw_timeline(recorder, title, end_t, files[TIMELINE_PNG])
    except OSError as err:
        raise DemoError(f"cannot write the outputs into {out_dir}: {err.strerror or err}") from err
    return files
