"""The `uavsched` command line.

Errors in what the user typed or pointed at (an unknown scenario, a fleet size
out of range, an unreadable or invalid file) exit with status 2 and one line
on stderr naming the problem; nothing else calls `sys.exit`.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from importlib.metadata import entry_points
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from mock_vehicle.px4.faults import FaultConfig
from mock_vehicle.scenarios import (
    MAX_FLEET_SIZE,
    MIN_FLEET_SIZE,
    Scenario,
    ScenarioError,
    UnknownScenarioError,
    builtin_scenario_names,
    generate,
    import_evrptw,
    load_scenario,
    save_scenario,
    scenario_to_text,
)
from policies.errors import PolicyLoadError
from policies.registry import DEFAULT_POLICY, POLICY_HELP, UnknownPolicyError, load
from policies.sim import EpisodeMetrics, EventSimulator, TickSimulator
from scheduler import demo as uavsched_demo

if TYPE_CHECKING:
    from mock_vehicle.px4.fleet import MockFleet
    from mock_vehicle.px4.streams import StreamMode
    from scheduler.config import MqttConfig

app = typer.Typer(
    name="uavsched",
    help="Fleet scheduler for PX4 drones: scenarios, simulation, training and evaluation, mock "
    "vehicles, an MQTT broker for trying it, and the daemon.",
    no_args_is_help=True,
    add_completion=False,
)
# The commands that keep the BLAS libraries' default threads (training's large batches);
# every other command decides with small matrices, on one thread (policies/threads.py).
TRAINING_COMMANDS = frozenset({"train"})


@app.callback()
def _limit_threads(ctx: typer.Context) -> None:
    if ctx.invoked_subcommand not in TRAINING_COMMANDS:
        from policies.threads import limit_blas_threads

        limit_blas_threads()


scenario_app = typer.Typer(help="Built-in scenarios and scenario files.", no_args_is_help=True)
app.add_typer(scenario_app, name="scenario")

out = Console(soft_wrap=True)
err = Console(stderr=True, soft_wrap=True)


class OutputFormat(StrEnum):
    yaml = "yaml"
    json = "json"


class Engine(StrEnum):
    event = "event"
    tick = "tick"


def _fail(message: str) -> typer.Exit:
    err.print(f"[bold red]error:[/] {escape(message)}", highlight=False)
    return typer.Exit(code=2)


def _resolve_scenario(name: str | None, n: int | None, seed: int, scenario_file: Path | None) -> Scenario:
    """A built-in scenario by name and size, or a file (.yaml/.yml/.json, or .txt for E-VRPTW)."""
    if (name is None) == (scenario_file is None):
        raise _fail("give either --scenario NAME --n N or --scenario-file PATH")
    try:
        if scenario_file is not None:
            if scenario_file.suffix.lower() == ".txt":
                if not scenario_file.is_file():
                    raise ScenarioError(f"{scenario_file}: no such file")
                return import_evrptw(scenario_file, n_vehicles=n)
            return load_scenario(scenario_file)
        if name is None or n is None:
            raise _fail("--n is required with --scenario")
        return generate(name, n, seed)
    except (UnknownScenarioError, ScenarioError, ValueError) as e:
        raise _fail(str(e)) from e


NOption = Annotated[
    int | None,
    typer.Option("--n", help=f"Fleet size ({MIN_FLEET_SIZE}–{MAX_FLEET_SIZE}; the paper runs 10–50)."),
]
SeedOption = Annotated[int, typer.Option("--seed", help="Seed of the scenario generator and of the episode.")]


@scenario_app.command("list")
def scenario_list() -> None:
    """List the built-in scenarios."""
    from mock_vehicle.scenarios import FAMILIES, PROFILES

    for name in builtin_scenario_names():
        out.print(f"{name}: {PROFILES[name].description}", highlight=False)
    for name, description in FAMILIES.items():
        out.print(f"{name}: {description}", highlight=False)


@scenario_app.command("show")
def scenario_show(
    name: Annotated[str, typer.Argument(help="Built-in scenario: baseline, temporal, multi_constraint.")],
    n: NOption = 10,
    seed: SeedOption = 0,
    fmt: Annotated[OutputFormat, typer.Option("--format", help="Output format.")] = OutputFormat.yaml,
) -> None:
    """Print a built-in scenario as YAML or JSON (save it, edit it, run it with --scenario-file)."""
    scenario = _resolve_scenario(name, n, seed, None)
    typer.echo(scenario_to_text(scenario, fmt.value), nl=False)


class EvrptwService(StrEnum):
    landed = "landed"
    hover = "hover"


class EvrptwRelease(StrEnum):
    ready = "ready"
    zero = "zero"


class EvrptwFleet(StrEnum):
    best_known = "best-known"
    demand = "demand"


@scenario_app.command("import-evrptw")
def scenario_import(
    path: Annotated[Path, typer.Argument(help="E-VRPTW instance (Schneider et al. 2014 format).")],
    output: Annotated[Path, typer.Option("--out", help="Where to write the scenario (.yaml or .json).")],
    n: NOption = None,
    service: Annotated[
        EvrptwService,
        typer.Option(
            "--service",
            help="landed: land for the service, motors idle (the instance's routes stay feasible); "
            "hover: hover through it.",
        ),
    ] = EvrptwService.landed,
    release: Annotated[
        EvrptwRelease,
        typer.Option(
            "--release",
            help="zero: every customer known at t = 0, the static instance as published; "
            "ready: each appears at its ReadyTime (the dynamic variant).",
        ),
    ] = EvrptwRelease.zero,
    fleet: Annotated[
        EvrptwFleet,
        typer.Option(
            "--fleet",
            help="Without --n: best-known: the best-known solution's vehicles (bks.csv beside the "
            "instance; else as demand); demand: ceil(total demand / C).",
        ),
    ] = EvrptwFleet.best_known,
) -> None:
    """Convert an E-VRPTW text instance into a scenario file (scaling in docs/scenarios.md). The
    defaults are the benchmark as published: every customer known at the start, flown by the
    best-known solution's fleet."""
    from mock_vehicle.scenarios.evrptw import fleet_size, read_evrptw

    if not path.is_file():
        raise _fail(f"{path}: no such file")
    try:
        scenario = import_evrptw(
            path, n_vehicles=n, service=service.value, release=release.value, fleet=fleet.value
        )
        origin = "--n" if n is not None else fleet_size(read_evrptw(path), fleet.value)[1]
    except (ScenarioError, ValueError) as e:
        raise _fail(str(e)) from e
    try:
        save_scenario(scenario, output)
    except OSError as e:
        raise _fail(f"{output}: cannot write scenario file: {e.strerror or e}") from e
    out.print(
        f"wrote {escape(str(output))}: {len(scenario.tasks)} tasks, {len(scenario.stations)} stations, "
        f"{scenario.n_vehicles} vehicles ({escape(origin)}), release {release.value}",
        highlight=False,
    )


def _summary_table(scenario: Scenario, policy: str, metrics: EpisodeMetrics) -> Table:
    table = Table(
        title=f"{escape(scenario.name)} · N={scenario.n_vehicles} · {escape(policy)}", show_header=False
    )
    table.add_column("metric")
    table.add_column("value", justify="right")
    rows = [
        ("makespan", f"{metrics.makespan_s / 60.0:.1f} min"),
        ("completion rate", f"{metrics.completion_rate:.1%}"),
        ("failure rate", f"{metrics.failure_rate:.1%}"),
        ("energy", f"{metrics.energy_wh:.0f} Wh"),
        ("tasks completed / total", f"{metrics.tasks_completed} / {metrics.tasks_total}"),
        ("tasks expired / failed", f"{metrics.tasks_expired} / {metrics.tasks_failed}"),
        ("vehicles lost", str(metrics.vehicles_lost)),
        ("charges", str(metrics.charges)),
        ("decisions (epochs)", f"{metrics.decisions} ({metrics.decision_epochs})"),
        ("simulated time", f"{metrics.end_time_s / 60.0:.1f} min"),
        ("wall time", f"{metrics.wall_s * 1000.0:.0f} ms"),
    ]
    for k, v in rows:
        table.add_row(k, v)
    return table


@app.command()
def simulate(
    scenario_name: Annotated[str | None, typer.Option("--scenario", help="Built-in scenario name.")] = None,
    n: NOption = None,
    scenario_file: Annotated[
        Path | None,
        typer.Option("--scenario-file", help="Scenario file (.yaml/.json) or E-VRPTW instance (.txt)."),
    ] = None,
    policy: Annotated[str, typer.Option("--policy", help=POLICY_HELP)] = "greedy",
    seed: SeedOption = 0,
    engine: Annotated[
        Engine, typer.Option("--engine", help="event (fast) or tick (1 s reference).")
    ] = Engine.event,
    as_json: Annotated[bool, typer.Option("--json", help="End with one JSON object of the metrics.")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log every decision and failure.")] = False,
) -> None:
    """Run one episode in the fast fleet simulator and print its metrics."""
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.WARNING, format="%(levelname)s %(message)s"
    )
    scenario = _resolve_scenario(scenario_name, n, seed, scenario_file)
    try:
        pol = load(policy)
    except (UnknownPolicyError, PolicyLoadError) as e:
        raise _fail(str(e)) from e
    sim_cls = EventSimulator if engine is Engine.event else TickSimulator
    started = time.perf_counter()
    metrics = sim_cls(scenario, pol, seed).run()
    wall = time.perf_counter() - started
    if as_json:
        payload = {
            "scenario": scenario.name,
            "n": scenario.n_vehicles,
            "seed": seed,
            "policy": pol.name,
            "engine": engine.value,
            **metrics.as_dict(),
            "wall_s": wall,
        }
        typer.echo(json.dumps(payload))
    else:
        out.print(_summary_table(scenario, pol.name, metrics))


@app.command()
def mock(
    config_path: Annotated[
        Path | None,
        typer.Option(
            "--config",
            help="A daemon's fleet file: start exactly its vehicles (ids, system ids, the ports they "
            "send to, signing keys, stations) at its time_scale (env UAVSCHED_… overrides, as for "
            "`run`). Not with --count/--gcs/--scenario/--port-per-vehicle/--base-sysid/--speedup.",
        ),
    ] = None,
    count: Annotated[
        int | None, typer.Option("--count", help="Vehicles to start (default: the scenario's fleet).")
    ] = None,
    gcs: Annotated[
        str | None,
        typer.Option("--gcs", help="Where the vehicles send first: udp://HOST:PORT (udp://127.0.0.1:14550)."),
    ] = None,
    scenario_name: Annotated[str | None, typer.Option("--scenario", help="Built-in scenario name.")] = None,
    n: NOption = None,
    scenario_file: Annotated[Path | None, typer.Option("--scenario-file", help="Scenario file.")] = None,
    seed: SeedOption = 0,
    speedup: Annotated[
        float | None, typer.Option("--speedup", help="Simulated seconds per wall second (1).")
    ] = None,
    base_sysid: Annotated[
        int | None, typer.Option("--base-sysid", help="System id of the first vehicle (1).")
    ] = None,
    signing_key_file: Annotated[
        Path | None,
        typer.Option("--signing-key-file", help="MAVLink 2 signing key (32 bytes, 64 hex, or a passphrase)."),
    ] = None,
    faults_file: Annotated[
        Path | None,
        typer.Option("--faults-file", help="YAML: fault settings for all vehicles, or per system id."),
    ] = None,
    port_per_vehicle: Annotated[
        bool,
        typer.Option(
            "--port-per-vehicle",
            help="Vehicle i sends to the --gcs port + i (as SITL instance i to 14540 + i).",
        ),
    ] = False,
    mavlink_mode: Annotated[
        str, typer.Option("--mavlink-mode", help="PX4 link mode, its streams and rates: normal or onboard.")
    ] = "normal",
) -> None:
    """Run PX4-like mock vehicles on MAVLink until Ctrl-C: a fleet file's (--config) or a scenario's.

    With --config they are exactly the vehicles `uavsched run --config` with the same file expects
    (SITL without SITL)."""
    from mavlink_bridge.transport import TransportError
    from mock_vehicle.px4.streams import StreamMode

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    modes = [m.value for m in StreamMode]
    if mavlink_mode not in modes:
        raise _fail(f"--mavlink-mode must be one of {', '.join(modes)}, not {mavlink_mode!r}")
    common = _MockCommon(seed, StreamMode(mavlink_mode), faults_file)
    try:
        if config_path is not None:
            given = {
                "--count": count, "--gcs": gcs, "--scenario": scenario_name, "--n": n,
                "--scenario-file": scenario_file, "--speedup": speedup, "--base-sysid": base_sysid,
                "--signing-key-file": signing_key_file, "--port-per-vehicle": port_per_vehicle or None,
            }  # fmt: skip
            clash = [name for name, value in given.items() if value is not None]
            if clash:
                raise _fail(
                    f"--config names the vehicles, their ports and the time scale; drop {', '.join(clash)}"
                )
            fleet = _mock_from_fleet_file(config_path, common)
        else:
            if scenario_name is None and scenario_file is None:
                scenario_name, n = "baseline", n or (count or 1)
            scenario = _resolve_scenario(scenario_name, n, seed, scenario_file)
            fleet = _mock_from_scenario(
                scenario, common, count=count, gcs=gcs or "udp://127.0.0.1:14550", speedup=speedup or 1.0,
                base_sysid=base_sysid or 1, signing_key_file=signing_key_file,
                port_per_vehicle=port_per_vehicle,
            )  # fmt: skip
    except (TransportError, ValueError, OSError) as e:
        raise _fail(str(e)) from e
    _run_mock_fleet(fleet)


@dataclass(frozen=True)
class _MockCommon:
    """The options of `mock` that apply however the vehicles are chosen."""

    seed: int
    stream_mode: StreamMode
    faults_file: Path | None

    def faults(self) -> FaultConfig | dict[int, FaultConfig] | None:
        return _load_faults(self.faults_file) if self.faults_file is not None else None

    def on_event(self, name: str, text: str) -> None:
        out.print(f"{name}: {escape(text)}", highlight=False)


def _mock_from_fleet_file(config_path: Path, common: _MockCommon) -> MockFleet:
    from mock_vehicle.px4.fleet import MockFleet
    from scheduler.config import ConfigError, load_config
    from scheduler.mock_fleet_file import fleet_from_config

    try:
        planned = fleet_from_config(load_config(config_path))
    except ConfigError as e:
        raise _fail(str(e)) from e
    return MockFleet(
        planned.scenario,
        planned.links[0].gcs,
        speedup=planned.speedup,
        seed=common.seed,
        faults=common.faults(),
        on_event=common.on_event,
        stream_mode=common.stream_mode,
        links=planned.links,
    )


def _mock_from_scenario(
    scenario: Scenario,
    common: _MockCommon,
    *,
    count: int | None,
    gcs: str,
    speedup: float,
    base_sysid: int,
    signing_key_file: Path | None,
    port_per_vehicle: bool,
) -> MockFleet:
    from mavlink_bridge.transport import UdpAddress
    from mock_vehicle.px4.fleet import MockFleet, load_signing_key

    return MockFleet(
        scenario,
        UdpAddress.parse(gcs).pair,
        count=count,
        speedup=speedup,
        base_sysid=base_sysid,
        seed=common.seed,
        signing_key=load_signing_key(signing_key_file) if signing_key_file is not None else None,
        faults=common.faults(),
        on_event=common.on_event,
        port_per_vehicle=port_per_vehicle,
        stream_mode=common.stream_mode,
    )


def _run_mock_fleet(fleet: MockFleet) -> None:
    """Fly `fleet` until SIGINT/SIGTERM, one line per vehicle once it is up."""
    import asyncio
    import signal

    async def run() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        async with fleet:
            for v in fleet.vehicles:
                host, port = v.local_address
                to_host, to_port = v.setup.gcs
                out.print(
                    f"{v.setup.name}: system id {v.sysid} on udp://{host}:{port} -> udp://{to_host}:{to_port}",
                    highlight=False,
                )
            await stop.wait()
        out.print("stopped", highlight=False)

    asyncio.run(run())


@app.command(
    help="Run the daemon beside a fleet: MQTT intake, durable store, dispatch over MAVLink.\n\n"
    f"It flies the config's `policy`: by default {DEFAULT_POLICY}, the distilled allocator (who serves "
    "which task, when to charge) with the shipped AH-SMDP checkpoint's micro level flying each leg; "
    'the policy it loaded is logged at start (docs/daemon.md, "The policy"). It needs an MQTT broker '
    "(`uavsched broker` for trying it) and vehicles (`uavsched mock --config` the same file)."
)
def run(
    config_path: Annotated[
        Path,
        typer.Option(
            "--config",
            help=f"The daemon's YAML config (env UAVSCHED_… overrides); its `policy` is {DEFAULT_POLICY} "
            "unless it names another (docs/daemon.md).",
        ),
    ],
) -> None:
    import asyncio
    import signal

    from scheduler.config import ConfigError, load_config, load_policy
    from scheduler.daemon import Daemon

    try:
        config = load_config(config_path)  # the policy's name is checked here (nothing loaded)
        policy = load_policy(config, config_path)  # and loaded now, before anything connects
    except ConfigError as e:
        raise _fail(str(e)) from e
    from scheduler.logs import setup_logging

    setup_logging(config.log_level, config.log_format)
    import faulthandler

    # `kill -USR1 <pid>`: every thread's stack to stderr, for a daemon that seems stuck.
    faulthandler.register(signal.SIGUSR1, all_threads=True)

    async def main() -> None:
        async with Daemon(config, policy) as daemon:  # loaded once, above
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, daemon.stop)
            await daemon.wait_stopped()

    from scheduler.bus import BusAuthError
    from scheduler.store import StoreError

    try:
        asyncio.run(main())
    except (UnknownPolicyError, BusAuthError, StoreError) as e:
        raise _fail(str(e)) from e


def _submit_broker(
    config_path: Path | None,
    fleet_id: str | None,
    mqtt_url: str,
    login: dict[str, object],
    tls_files: dict[str, object],
) -> tuple[str, MqttConfig]:
    """The fleet and the broker settings of `submit`: --config's `mqtt` (or --mqtt), with the
    options given on top. A submitter logs in as itself, not as the daemon: a --username or
    --password-file replaces both of the config's credentials."""
    from pydantic import ValidationError

    from mock_vehicle.scenarios.io import format_validation_error
    from scheduler.config import ConfigError, MqttConfig, load_config

    settings: dict[str, object] = {"url": mqtt_url}
    if config_path is not None:
        try:
            cfg = load_config(config_path)
        except ConfigError as e:
            raise _fail(str(e)) from e
        fleet = cfg.fleet_id
        settings = cfg.mqtt.model_dump(exclude={"client_id"}, exclude_none=True)
        if any(v is not None for v in login.values()):
            settings = {
                k: v for k, v in settings.items() if k not in ("username", "password", "password_file")
            }
    elif fleet_id is not None:
        fleet = fleet_id
    else:
        raise _fail("give --config or --fleet")
    settings.update({k: v for k, v in {**login, **tls_files}.items() if v is not None})
    try:
        mq = MqttConfig.model_validate(settings)
        mq.password_value()
    except ValidationError as e:
        raise _fail(f"broker settings: {format_validation_error(e)}") from e
    except ConfigError as e:
        raise _fail(str(e)) from e
    problems = mq.check_tls_files()
    if problems:
        raise _fail("; ".join(problems))
    return fleet, mq


@app.command()
def submit(
    task_id: Annotated[str, typer.Option("--id", help="Task id (letters, digits, _ . -).")],
    lat: Annotated[float, typer.Option("--lat", help="Latitude (deg).")],
    lon: Annotated[float, typer.Option("--lon", help="Longitude (deg).")],
    deadline_in_s: Annotated[
        float, typer.Option("--deadline-in", help="Deadline, mission seconds from now.")
    ],
    service_s: Annotated[float, typer.Option("--service", help="Hover time on site (s).")] = 0.0,
    alt: Annotated[float, typer.Option("--alt", help="Altitude above home (m).")] = 30.0,
    priority: Annotated[int, typer.Option("--priority", help="1 (low) to 5.")] = 1,
    config_path: Annotated[
        Path | None, typer.Option("--config", help="Read fleet id and broker from it.")
    ] = None,
    fleet_id: Annotated[str | None, typer.Option("--fleet", help="Fleet id (without --config).")] = None,
    mqtt_url: Annotated[
        str, typer.Option("--mqtt", help="Broker (without --config): mqtt://HOST[:PORT] or mqtts://…")
    ] = "mqtt://127.0.0.1:1883",
    username: Annotated[
        str | None, typer.Option("--username", help="MQTT user (a submitter's; overrides --config's).")
    ] = None,
    password_file: Annotated[
        Path | None, typer.Option("--password-file", help="File holding that user's password.")
    ] = None,
    ca_file: Annotated[
        Path | None, typer.Option("--ca-file", help="CA to verify an mqtts:// broker.")
    ] = None,
    cert_file: Annotated[Path | None, typer.Option("--cert-file", help="TLS client certificate.")] = None,
    key_file: Annotated[Path | None, typer.Option("--key-file", help="Its private key.")] = None,
    timeout_s: Annotated[float, typer.Option("--timeout", help="How long to wait for an answer (s).")] = 10.0,
) -> None:
    """Submit one task over MQTT and print the daemon's answer (accepted, or rejected with the reason)."""
    import asyncio

    from pydantic import ValidationError

    from scheduler.bus import BusError
    from scheduler.mqtt_api import TaskSubmit
    from scheduler.submit import submit_with

    fleet, mq = _submit_broker(
        config_path,
        fleet_id,
        mqtt_url,
        {"username": username, "password_file": password_file},
        {"ca_file": ca_file, "cert_file": cert_file, "key_file": key_file},
    )
    try:
        task = TaskSubmit(
            id=task_id,
            lat=lat,
            lon=lon,
            alt=alt,
            deadline_in_s=deadline_in_s,
            service_s=service_s,
            priority=priority,
        )
    except ValidationError as e:
        from mock_vehicle.scenarios.io import format_validation_error

        raise _fail(format_validation_error(e)) from e
    # The bus logs each failed connection attempt; the one error line below says it all.
    logging.getLogger("scheduler.bus").setLevel(logging.ERROR)
    try:
        status = asyncio.run(submit_with(mq, fleet, task, timeout_s=timeout_s))
    except BusError as e:
        raise _fail(str(e)) from e
    typer.echo(status.model_dump_json())
    if status.state == "rejected":
        raise typer.Exit(code=1)


@app.command()
def status(
    config_path: Annotated[Path, typer.Option("--config", help="The daemon's config (for the store path).")],
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object instead of tables.")] = False,
) -> None:
    """The task table from the daemon's store (safe while the daemon runs)."""
    from scheduler.config import ConfigError, load_config
    from scheduler.store import StoreError, TaskStore

    try:
        cfg = load_config(config_path)
    except ConfigError as e:
        raise _fail(str(e)) from e
    if not Path(cfg.store_path).exists():
        raise _fail(f"{cfg.store_path}: no store yet (has the daemon run?)")
    try:
        # Read-only: no writer's lock, so it works beside the running daemon (WAL readers never block).
        with TaskStore.open(cfg.store_path, read_only=True, fleet_id=cfg.fleet_id) as store:
            tasks = store.tasks()
            counts = store.counts()
    except StoreError as e:
        raise _fail(str(e)) from e
    if as_json:
        rows = [
            {"id": t.id, "state": str(t.state), "vehicle": t.vehicle_id, "reason": t.reason} for t in tasks
        ]
        typer.echo(json.dumps({"counts": {str(k): v for k, v in counts.items()}, "tasks": rows}))
        return
    table = Table(title=f"fleet {escape(cfg.fleet_id)}: {len(tasks)} tasks")
    for col in ("task", "state", "vehicle", "reason"):
        table.add_column(col)
    for t in tasks:
        table.add_row(escape(t.id), str(t.state), escape(t.vehicle_id or ""), escape(t.reason or ""))
    out.print(table)
    out.print(", ".join(f"{k}: {v}" for k, v in counts.items() if v), highlight=False)


@app.command("demo")
def demo(
    scenario_name: Annotated[
        str, typer.Option("--scenario", help="Built-in scenario name.")
    ] = uavsched_demo.DEFAULT_SCENARIO,
    n: Annotated[
        int,
        typer.Option(
            "--n", help=f"Fleet size ({uavsched_demo.MIN_DEMO_FLEET}–{uavsched_demo.MAX_DEMO_FLEET})."
        ),
    ] = uavsched_demo.DEFAULT_N,
    seed: SeedOption = uavsched_demo.DEFAULT_SEED,
    speedup: Annotated[
        float, typer.Option("--speedup", help="Mission seconds per wall second.")
    ] = uavsched_demo.DEFAULT_SPEEDUP,
    policy: Annotated[
        str | None,
        typer.Option("--policy", help="Policy name or checkpoint path (default: distilled:micro=pretrained)"),
    ] = None,
    mqtt_url: Annotated[
        str | None, typer.Option("--mqtt", help="Use this broker (mqtt://HOST:PORT), not an embedded one.")
    ] = None,
    out_dir: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="Where metrics.json, events.jsonl, map.png, timeline.png go "
            f"(default: a new folder {uavsched_demo.DEFAULT_OUT}/run-YYYYMMDD-HHMMSS).",
        ),
    ] = None,
) -> None:
    """The whole chain on this machine: an MQTT broker, N mock vehicles on MAVLink, the daemon and
    tasks over MQTT, shown live; then the metrics against the fast simulator, and the pictures."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    options = uavsched_demo.DemoOptions(
        scenario=scenario_name, n=n, seed=seed, speedup=speedup, policy=policy, mqtt_url=mqtt_url,
        out_dir=out_dir if out_dir is not None else uavsched_demo.new_out_dir(),
    )  # fmt: skip
    try:
        result = uavsched_demo.run_demo_blocking(options, out)
    except uavsched_demo.DemoInputError as e:
        raise _fail(str(e)) from e
    except uavsched_demo.DemoError as e:
        err.print(f"[bold red]error:[/] {escape(str(e))}", highlight=False)
        raise typer.Exit(code=1) from e
    except KeyboardInterrupt:
        raise typer.Exit(code=130) from None
    if result.interrupted:
        raise typer.Exit(code=130)


def _load_faults(path: Path) -> FaultConfig | dict[int, FaultConfig]:
    import yaml
    from pydantic import ValidationError

    from mock_vehicle.scenarios.io import format_validation_error

    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except (OSError, yaml.YAMLError) as e:
        raise ValueError(f"{path}: cannot read faults: {' '.join(str(e).split())}") from e
    try:
        if isinstance(data, dict) and data and all(isinstance(k, int) for k in data):
            return {int(k): FaultConfig.model_validate(v) for k, v in data.items()}
        return FaultConfig.model_validate(data)
    except ValidationError as e:
        raise ValueError(f"{path}: invalid faults: {format_validation_error(e)}") from e


# train / evaluate live in their own module (torch is imported only when run).
from scheduler.cli_broker import register as _register_broker  # noqa: E402
from scheduler.cli_learn import register as _register_learning  # noqa: E402

_register_learning(app, _fail)
_register_broker(app, _fail)

# Commands of packages above this one (`experiments`, which flies the daemon in its sweeps) are
# plugged in through the `uavsched.commands` entry points (pyproject.toml), so the import graph
# keeps pointing one way: scheduler never imports experiments.
COMMAND_PLUGINS = "uavsched.commands"


def _register_plugins() -> None:
    for entry in sorted(entry_points(group=COMMAND_PLUGINS), key=lambda e: e.name):
        register: Callable[[typer.Typer, Callable[[str], typer.Exit]], None] = entry.load()
        register(app, _fail)


_register_plugins()


def main() -> None:
    """The `uavsched` command: the app, with a missing extra (`pip install 'uavsched[demo]'`)
    told in one line instead of a traceback."""
    from policies.extras import as_missing_extra

    try:
        app()
    except ModuleNotFoundError as e:
        missing = as_missing_extra(e)
        if missing is None:
            raise
        err.print(f"[bold red]error:[/] {escape(str(missing))}", highlight=False)
        raise SystemExit(1) from e


if __name__ == "__main__":
    main()
