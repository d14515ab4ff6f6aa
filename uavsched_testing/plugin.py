"""uavsched's pytest plugin (pytest11 entry point `uavsched`): a broker, mock fleets, the daemon as fixtures.

Fixtures (all function-scoped, all cleaned up after the test; see docs/testing.md):

- `mqtt_broker` → `MqttBroker`; `mqtt_broker_factory` → `BrokerFactory`
- `mock_fleet` → `FleetHandle`; `mock_fleet_factory` → `FleetFactory`
- `uavsched_daemon` → `Daemon` on `mock_fleet` and `mqtt_broker`; `uavsched_daemon_factory` → `DaemonFactory`
- `status_log` → `StatusLog` of everything the daemons publish on `mqtt_broker`

Markers `mqtt_broker(...)`, `mock_fleet(...)`, `uavsched_daemon(...)` (or indirect parametrisation of
the fixture of the same name) pass their arguments to the factory behind that fixture.

This module is imported by every pytest run in an environment where uavsched is installed, so it
imports nothing heavy at load time: the fleet and daemon modules come in when a fixture needs them.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
from collections.abc import AsyncIterator, Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, TypeVar, cast

import pytest

from uavsched_testing.brokers import (
    BROKER_CHOICES,
    BrokerChoice,
    BrokerUnavailable,
    MqttBroker,
    find_program,
    resolve_kind,
    start_broker,
)
from uavsched_testing.defaults import (
    ATTACH_TIMEOUT_S,
    DEFAULT_FLEET_ID,
    DEFAULT_SCENARIO,
    DEFAULT_SPEEDUP,
)

if TYPE_CHECKING:
    from mock_vehicle.scenarios import Scenario
    from policies.interface import Policy
    from scheduler.config import DaemonConfig
    from scheduler.daemon import Daemon
    from uavsched_testing.fleet import Faults, FleetHandle
    from uavsched_testing.statuses import StatusLog

OPTION: Final = "--uavsched-broker"
INI: Final = "uavsched_broker"
# Not UAVSCHED_…: the daemon's config refuses unknown UAVSCHED_ variables, and tests start daemons.
ENV: Final = "PYTEST_UAVSCHED_BROKER"

MARKERS: Final = {
    "mqtt_broker": "mqtt_broker(kind=None, *, users=None, persistence=True): the broker of the "
    "mqtt_broker fixture (kind: auto, mosquitto or embedded; users: name → password)",
    "mock_fleet": "mock_fleet(n=None, scenario='baseline', *, seed=0, speedup=20.0, faults=None, "
    "signing_key=None, base_sysid=1, gcs_port=None): the vehicles of the mock_fleet fixture",
    "uavsched_daemon": "uavsched_daemon(*, policy=None, fleet_id='test', wait_for_vehicles_s=15.0, "
    "**config_overrides): the uavsched_daemon fixture's daemon",
}

_F = TypeVar("_F", bound=Callable[..., Any])


# ---- hooks ----------------------------------------------------------------------------------------


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("uavsched", "uavsched test fixtures")
    group.addoption(
        OPTION,
        choices=BROKER_CHOICES,
        default=None,
        help=f"MQTT broker of the mqtt_broker fixtures: auto (mosquitto when installed, else the "
        f"embedded amqtt broker), mosquitto or embedded; also ${ENV} or the '{INI}' ini option",
    )
    parser.addini(INI, f"default of {OPTION} (auto, mosquitto or embedded)", default="auto")


def pytest_configure(config: pytest.Config) -> None:
    for text in MARKERS.values():
        config.addinivalue_line("markers", text)
    broker_choice(config)  # a bad value fails at start, not in the first test that needs a broker


def pytest_report_header(config: pytest.Config) -> str:
    choice = broker_choice(config)
    try:
        kind = resolve_kind(choice)
    except BrokerUnavailable as exc:
        return f"uavsched: MQTT broker {choice}: unavailable ({exc.reason})"
    where = f" ({find_program('mosquitto')})" if kind == "mosquitto" else ""
    return f"uavsched: MQTT broker {choice} → {kind}{where}"


def broker_choice(config: pytest.Config) -> BrokerChoice:
    """The broker kind asked for: the command line, else the environment, else the ini file."""
    value = config.getoption(OPTION) or os.environ.get(ENV) or config.getini(INI) or "auto"
    if value not in BROKER_CHOICES:
        raise pytest.UsageError(f"uavsched broker must be one of {', '.join(BROKER_CHOICES)}, got {value!r}")
    return cast(BrokerChoice, value)


# ---- how fixtures are configured --------------------------------------------------------------------


def _marker_args(request: pytest.FixtureRequest, name: str) -> tuple[tuple[Any, ...], dict[str, Any]]:
    """The arguments of every `name` marker on the test (module, class, function): keywords merge
    with the closest winning, positional arguments come from the closest marker that has some."""
    args: tuple[Any, ...] = ()
    kwargs: dict[str, Any] = {}
    for marker in reversed(list(request.node.iter_markers(name))):
        if marker.args:
            args = marker.args
        kwargs.update(marker.kwargs)
    return args, kwargs


Positional = type | tuple[type, ...]


def _param_args(request: pytest.FixtureRequest, positional: Positional) -> dict[str, Any] | tuple[Any]:
    """An indirect parameter of the fixture: a mapping of keywords, or one positional value."""
    param = getattr(request, "param", None)
    if param is None:
        return {}
    if isinstance(param, Mapping):
        return dict(param)
    if isinstance(param, positional):
        return (param,)
    raise pytest.UsageError(
        f"{request.fixturename}: an indirect parameter must be a dict of keywords or a "
        f"{getattr(positional, '__name__', positional)}, got {param!r}"
    )


def _configured(
    request: pytest.FixtureRequest, positional: Positional
) -> tuple[tuple[Any, ...], dict[str, Any]]:
    """The fixture's arguments: its marker's, then an indirect parameter's on top."""
    args, kwargs = _marker_args(request, str(request.fixturename))
    param = _param_args(request, positional)
    if isinstance(param, tuple):
        return param, kwargs
    return args, {**kwargs, **param}


# pytest-asyncio runs the async fixtures; without it, the fixtures say so instead of the plugin
# breaking every pytest run of the environment at import.
if importlib.util.find_spec("pytest_asyncio") is not None:
    import pytest_asyncio

    def _async_fixture(fn: _F) -> _F:
        return cast(_F, pytest_asyncio.fixture(fn))

else:  # pragma: no cover - pytest-asyncio is a dev dependency

    def _async_fixture(fn: _F) -> _F:
        def unavailable() -> None:
            pytest.fail(f"the {fn.__name__} fixture needs pytest-asyncio: pip install pytest-asyncio")

        return cast(_F, pytest.fixture(name=fn.__name__)(unavailable))


# ---- factories --------------------------------------------------------------------------------------


class BrokerFactory:
    """`await mqtt_broker_factory(kind=None, *, users=None, persistence=True)`: one more broker,
    stopped after the test. `kind` None is the run's choice (`--uavsched-broker`)."""

    def __init__(self, config: pytest.Config, stack: contextlib.AsyncExitStack) -> None:
        self._config = config
        self._stack = stack

    async def __call__(
        self,
        kind: BrokerChoice | None = None,
        *,
        users: Mapping[str, str] | None = None,
        persistence: bool = True,
    ) -> MqttBroker:
        choice = broker_choice(self._config)
        try:
            return await self._stack.enter_async_context(
                start_broker(kind or choice, users=users, persistence=persistence)
            )
        except BrokerUnavailable as exc:
            # Asked for on the command line (or in the environment, or the ini) and missing: an
            # error. Missing only because this test wants that kind: the test cannot run here.
            if exc.kind == choice:
                pytest.fail(f"{OPTION}={choice}: {exc.reason}", pytrace=False)
            pytest.skip(exc.reason)


class FleetFactory:
    """`await mock_fleet_factory(n=None, scenario="baseline", *, seed=0, speedup=20.0, faults=None,
    signing_key=None, base_sysid=1, gcs_port=None)`: a started mock fleet, stopped after the test
    (see `uavsched_testing.fleet.start_fleet`)."""

    def __init__(self, stack: contextlib.AsyncExitStack) -> None:
        self._stack = stack

    async def __call__(
        self,
        n: int | None = None,
        scenario: str | Scenario = DEFAULT_SCENARIO,
        *,
        seed: int = 0,
        speedup: float = DEFAULT_SPEEDUP,
        faults: Faults | None = None,
        signing_key: bytes | None = None,
        base_sysid: int = 1,
        gcs_port: int | None = None,
    ) -> FleetHandle:
        from uavsched_testing.fleet import start_fleet

        return await self._stack.enter_async_context(
            start_fleet(
                n,
                scenario,
                seed=seed,
                speedup=speedup,
                faults=faults,
                signing_key=signing_key,
                base_sysid=base_sysid,
                gcs_port=gcs_port,
            )
        )


class DaemonFactory:
    """`await uavsched_daemon_factory(fleet, *, broker=None, policy=None, store_path=None,
    fleet_id="test", wait_for_vehicles_s=15.0, **config_overrides)`: a running daemon for `fleet`
    on `broker` (default: the `mqtt_broker` fixture), stopped after the test.

    `policy` is a config value (`"greedy"`, a checkpoint path) or a `Policy` object;
    `store_path` None is a fresh file in a temporary directory; `config_overrides` go on top of
    `daemon_config` (a mapping merges into its section). `.config(...)` with the same
    arguments gives the `DaemonConfig` without starting anything.
    """

    def __init__(
        self, broker: MqttBroker, tmp_path_factory: pytest.TempPathFactory, stack: contextlib.AsyncExitStack
    ) -> None:
        self._broker = broker
        self._tmp = tmp_path_factory
        self._stack = stack

    def config(
        self,
        fleet: FleetHandle,
        *,
        broker: MqttBroker | None = None,
        policy: str | None = None,
        store_path: Path | str | None = None,
        fleet_id: str = DEFAULT_FLEET_ID,
        **overrides: Any,
    ) -> DaemonConfig:
        from uavsched_testing.daemon import daemon_config

        if policy is not None:
            overrides["policy"] = policy
        store = Path(store_path) if store_path is not None else self._tmp.mktemp("uavsched") / "store.db"
        return daemon_config(fleet, broker or self._broker, store, fleet_id=fleet_id, **overrides)

    async def __call__(
        self,
        fleet: FleetHandle,
        *,
        broker: MqttBroker | None = None,
        policy: str | Policy | None = None,
        store_path: Path | str | None = None,
        fleet_id: str = DEFAULT_FLEET_ID,
        wait_for_vehicles_s: float | None = ATTACH_TIMEOUT_S,
        **overrides: Any,
    ) -> Daemon:
        from uavsched_testing.daemon import run_daemon

        by_name = policy if isinstance(policy, str) else None
        cfg = self.config(
            fleet, broker=broker, policy=by_name, store_path=store_path, fleet_id=fleet_id, **overrides
        )
        obj = None if isinstance(policy, str) else policy
        return await self._stack.enter_async_context(
            run_daemon(cfg, policy=obj, wait_for_vehicles_s=wait_for_vehicles_s)
        )


# ---- fixtures -----------------------------------------------------------------------------------------


@_async_fixture
async def mqtt_broker_factory(request: pytest.FixtureRequest) -> AsyncIterator[BrokerFactory]:
    """Start brokers on demand: `await mqtt_broker_factory("mosquitto", users={"u": "pw"})`."""
    async with contextlib.AsyncExitStack() as stack:
        yield BrokerFactory(request.config, stack)


@_async_fixture
async def mqtt_broker(request: pytest.FixtureRequest, mqtt_broker_factory: BrokerFactory) -> MqttBroker:
    """An MQTT broker on a free port of 127.0.0.1, gone after the test. Configured by
    `@pytest.mark.mqtt_broker(kind, users=..., persistence=...)` or an indirect parameter."""
    args, kwargs = _configured(request, str)
    return await mqtt_broker_factory(*args, **kwargs)


@_async_fixture
async def mock_fleet_factory() -> AsyncIterator[FleetFactory]:
    """Start mock fleets on demand: `await mock_fleet_factory(2, "temporal", speedup=50.0)`."""
    async with contextlib.AsyncExitStack() as stack:
        yield FleetFactory(stack)


@_async_fixture
async def mock_fleet(request: pytest.FixtureRequest, mock_fleet_factory: FleetFactory) -> FleetHandle:
    """Mock PX4 vehicles (3 of `baseline` at 20× by default), stopped after the test. Configured
    by `@pytest.mark.mock_fleet(n, scenario, seed=..., speedup=..., faults=...)` or an indirect
    parameter (a dict of keywords, or the number of vehicles)."""
    args, kwargs = _configured(request, int)
    return await mock_fleet_factory(*args, **kwargs)


@_async_fixture
async def uavsched_daemon_factory(
    mqtt_broker: MqttBroker,
    mock_fleet_factory: FleetFactory,  # set up before (so torn down after) the daemons that use its fleets
    tmp_path_factory: pytest.TempPathFactory,
) -> AsyncIterator[DaemonFactory]:
    """Start daemons on demand: `await uavsched_daemon_factory(fleet, policy=MyPolicy())`."""
    del mock_fleet_factory
    async with contextlib.AsyncExitStack() as stack:
        yield DaemonFactory(mqtt_broker, tmp_path_factory, stack)


@_async_fixture
async def uavsched_daemon(
    request: pytest.FixtureRequest, uavsched_daemon_factory: DaemonFactory, mock_fleet: FleetHandle
) -> Daemon:
    """The daemon flying `mock_fleet` through `mqtt_broker`, every vehicle attached, stopped after
    the test. Configured by `@pytest.mark.uavsched_daemon(policy=..., **config_overrides)` or an
    indirect parameter (a dict)."""
    args, kwargs = _configured(request, ())
    if args:
        raise pytest.UsageError("uavsched_daemon takes keyword arguments only")
    return await uavsched_daemon_factory(mock_fleet, **kwargs)


@_async_fixture
async def status_log(mqtt_broker: MqttBroker) -> AsyncIterator[StatusLog]:
    """Task statuses, rejections and vehicle states of every fleet on `mqtt_broker`, recorded
    from the start of the test (`status_log.client` publishes on the same connection)."""
    from uavsched_testing.statuses import watch_statuses

    async with watch_statuses(mqtt_broker) as log:
        yield log
