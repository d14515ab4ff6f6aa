"""The testing kit (uavsched_testing) as its users meet it: user-style test files run by pytester
in isolation, the docs' example run from a directory outside the repo, and the helpers."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

# Imported here once: pytester's in-process runs drop the modules they import, and would pay
# for amqtt, the daemon and the mock again in every run.
import scheduler.embedded_broker  # noqa: F401
import uavsched_testing.daemon
import uavsched_testing.statuses  # noqa: F401
from uavsched_testing import StatusLog, WaitTimeout, check_sequence, mosquitto_available, wait_until
from uavsched_testing import brokers as brokers_module
from uavsched_testing.brokers import accepts_connections

pytest_plugins = ["pytester"]

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "test_fleet_example.py"
DOCS = ROOT / "docs" / "testing.md"
needs_mosquitto = pytest.mark.skipif(not mosquitto_available(), reason="mosquitto is not installed")

# A user's test file: it records what its fixtures opened (ports, processes) so that the outer
# test can check all of it is gone; its autouse fixture, set up first and torn down last, checks
# that no task of the test is left on the loop once every kit fixture is torn down.
USER_TESTS = """
import asyncio
import json
from pathlib import Path

import aiomqtt
import pytest
import pytest_asyncio
from mock_vehicle.px4.faults import FaultConfig
from uavsched_testing import submit

pytestmark = pytest.mark.asyncio
RECORD = Path(__file__).with_name("opened.jsonl")


def record(**opened):
    with RECORD.open("a", encoding="utf-8") as f:
        f.write(json.dumps(opened) + "\\n")


@pytest_asyncio.fixture(autouse=True)
async def nothing_left_on_the_loop():
    yield
    others = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
    assert others == [], others


@pytest.mark.mock_fleet(n=2, speedup=50.0)
async def test_a_task_is_completed(mqtt_broker, mock_fleet, uavsched_daemon, status_log):
    record(tcp=[mqtt_broker.port], udp=[mock_fleet.gcs_port], pid=getattr(mqtt_broker, "pid", None))
    depot = mock_fleet.depot
    task = mock_fleet.task("t1", depot.east_m + 200.0, depot.north_m, deadline_in_s=1200.0)
    assert (await submit(uavsched_daemon, task)).state == "accepted"
    assert await status_log.wait_terminal(["t1"], timeout_s=30.0) == {"t1": "completed"}
    assert status_log.states("t1") == ["accepted", "assigned", "in_progress", "completed"]
    assert set(status_log.vehicles) == {"uav0", "uav1"}


@pytest.mark.mock_fleet(n=1, speedup=50.0)
async def test_a_wrong_expectation_fails(mock_fleet, uavsched_daemon):
    depot = mock_fleet.depot
    task = mock_fleet.task("t2", depot.east_m + 100.0, depot.north_m, deadline_in_s=900.0)
    answer = await submit(uavsched_daemon, task)
    assert answer.state == "rejected"  # wrong: the daemon accepts it


@pytest.mark.mock_fleet(n=2, seed=3, faults={2: FaultConfig(deny_next_commands=2, packet_loss=0.1)})
async def test_markers_reach_the_vehicles(mock_fleet):
    record(udp=[mock_fleet.gcs_port])
    assert mock_fleet.vehicle_ids == ["uav0", "uav1"]
    assert mock_fleet.by_sysid(1).faults.deny_next_commands == 0
    assert mock_fleet.by_sysid(2).faults.deny_next_commands == 2
    assert mock_fleet.by_sysid(2).faults.packet_loss == 0.1
    assert mock_fleet.speedup == 20.0


@pytest.mark.parametrize("mock_fleet", [1, {"n": 4, "scenario": "temporal", "speedup": 5.0}], indirect=True)
async def test_indirect_parameters(mock_fleet):
    assert len(mock_fleet.vehicles) in (1, 4)
    assert mock_fleet.speedup == (20.0 if len(mock_fleet.vehicles) == 1 else 5.0)


async def test_two_fleets_two_daemons_one_broker(mock_fleet_factory, uavsched_daemon_factory, status_log):
    a = await mock_fleet_factory(1, speedup=50.0)
    b = await mock_fleet_factory(1, speedup=50.0)
    record(udp=[a.gcs_port, b.gcs_port])
    da = await uavsched_daemon_factory(a, fleet_id="alpha")
    db = await uavsched_daemon_factory(
        b, fleet_id="bravo", policy="greedy", thresholds={"battery_critical_pct": 20}
    )
    assert db.config.thresholds.battery_critical_pct == 20
    assert db.config.thresholds.heartbeat_timeout_s == 3.0  # merged into the section, not replacing it
    for daemon, fleet, task_id in ((da, a, "ta"), (db, b, "tb")):
        task = fleet.task(task_id, fleet.depot.east_m, fleet.depot.north_m + 150.0, deadline_in_s=900.0)
        assert (await submit(daemon, task)).state == "accepted"
    assert await status_log.wait_terminal(["ta", "tb"], 30.0) == {"ta": "completed", "tb": "completed"}


async def test_both_kinds_of_broker_on_demand(mqtt_broker_factory):
    embedded = await mqtt_broker_factory("embedded", users={"u": "pw"})
    opened = [embedded]
    if MOSQUITTO:
        opened.append(await mqtt_broker_factory("mosquitto", persistence=False))
    assert [b.kind for b in opened] == ["embedded", "mosquitto"][: len(opened)]
    for broker in opened:
        user = dict(username="u", password="pw") if broker.users else {}
        async with aiomqtt.Client(broker.host, broker.port, **user) as client:
            await client.publish("kit/ping", b"1", qos=1)
        await broker.stop()
        assert not broker.running
        await broker.start()
        async with aiomqtt.Client(broker.host, broker.port, **user) as client:
            await client.publish("kit/ping", b"2", qos=1)
    record(tcp=[b.port for b in opened], pid=getattr(opened[-1], "pid", None))
"""


def run(pytester: pytest.Pytester, *args: str) -> pytest.RunResult:
    """An in-process run of the files in `pytester.path`, as a user would start it.

    Without the hypothesis plugin: its first import in each in-process run (pytester drops
    the modules a run imports) costs more than the tests here. The loop scope is set so that
    pytest-asyncio's warning about it being unset does not reach this run's summary.
    """
    return pytester.runpytest(
        "-p", "no:cacheprovider", "-p", "no:hypothesispytest",
        "-o", "asyncio_default_fixture_loop_scope=function", *args,
    )  # fmt: skip


def _thread_names() -> set[str]:
    return {t.name for t in threading.enumerate()}


def _udp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def _process_gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_user_tests_pass_and_fail_as_written_and_leave_nothing_behind(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_user=USER_TESTS.replace("MOSQUITTO", repr(mosquitto_available())))
    threads_before = _thread_names()
    # Strict asyncio mode and no project config, as in a user's repository; unclosed sockets
    # and exceptions nobody retrieved fail the run.
    result = run(
        pytester, "-W", "error::pytest.PytestUnraisableExceptionWarning", "-W", "error::ResourceWarning"
    )
    result.assert_outcomes(passed=6, failed=1)
    result.stdout.fnmatch_lines(["*test_a_wrong_expectation_fails*", "*assert 'accepted' == 'rejected'*"])
    opened = [json.loads(line) for line in (pytester.path / "opened.jsonl").read_text().splitlines()]
    tcp = [p for o in opened for p in o.get("tcp", [])]
    udp = [p for o in opened for p in o.get("udp", [])]
    pids = [o["pid"] for o in opened if o.get("pid")]
    assert len(tcp) >= 2
    assert len(udp) == 4
    # Every broker gone with its test: nothing listens on its port, its process has exited.
    assert not any(accepts_connections(p) for p in tcp), tcp
    assert all(_udp_free(p) for p in udp), udp
    assert all(_process_gone(pid) for pid in pids), pids
    assert _thread_names() <= threads_before


def test_the_broker_choice_comes_from_the_option_the_environment_or_the_ini(
    pytester: pytest.Pytester, monkeypatch: pytest.MonkeyPatch
) -> None:
    pytester.makepyfile(
        test_kind="""
        import os
        import pytest

        @pytest.mark.asyncio
        async def test_kind(mqtt_broker):
            assert mqtt_broker.kind == os.environ["EXPECTED_KIND"]
        """
    )
    monkeypatch.setenv("EXPECTED_KIND", "embedded")
    run(pytester, "--uavsched-broker=embedded").assert_outcomes(passed=1)
    monkeypatch.setenv("PYTEST_UAVSCHED_BROKER", "embedded")
    result = run(pytester)
    result.assert_outcomes(passed=1)
    result.stdout.fnmatch_lines(["uavsched: MQTT broker embedded → embedded"])
    monkeypatch.delenv("PYTEST_UAVSCHED_BROKER")
    pytester.makeini("[pytest]\nuavsched_broker = embedded\n")
    run(pytester).assert_outcomes(passed=1)
    result = run(pytester, "--uavsched-broker=nonsense")
    assert result.ret == pytest.ExitCode.USAGE_ERROR


def test_without_mosquitto_auto_is_embedded_and_a_test_that_needs_mosquitto_is_skipped(
    pytester: pytest.Pytester, monkeypatch: pytest.MonkeyPatch
) -> None:
    # pytester runs in this process: hiding the program here hides it from the inner run.
    real = brokers_module.find_program
    monkeypatch.setattr(brokers_module, "find_program", lambda p: None if "mosquitto" in p else real(p))
    pytester.makepyfile(
        test_kind="""
        import pytest
        pytestmark = pytest.mark.asyncio

        async def test_auto(mqtt_broker):
            assert mqtt_broker.kind == "embedded"

        @pytest.mark.mqtt_broker(persistence=False)
        async def test_needs_mosquitto(mqtt_broker):
            raise AssertionError("not reached: skipped")
        """
    )
    result = run(pytester, "-rs")
    result.assert_outcomes(passed=1, skipped=1)
    result.stdout.fnmatch_lines(["*persistence=False needs mosquitto*"])
    # Asked for on the command line, a missing mosquitto is an error, not a skip.
    result = run(pytester, "--uavsched-broker=mosquitto")
    result.assert_outcomes(passed=0, errors=2)
    result.stdout.fnmatch_lines(["*--uavsched-broker=mosquitto: mosquitto is not installed*"])


def test_the_example_passes_outside_the_repo_with_only_the_installed_package(tmp_path: Path) -> None:
    here = tmp_path / "user-project"
    here.mkdir()
    (here / EXAMPLE.name).write_text(EXAMPLE.read_text(encoding="utf-8"), encoding="utf-8")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTEST_ADDOPTS", "PYTEST_PLUGINS")}
    start = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", EXAMPLE.name],
        cwd=here,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    assert "1 passed" in out, out
    assert f"rootdir: {here}" in out, out
    assert "configfile" not in out, out  # nothing of the repo's configuration
    assert "uavsched-" in next(line for line in out.splitlines() if line.startswith("plugins:"))
    assert time.monotonic() - start < 60.0


def test_the_docs_include_the_example_verbatim() -> None:
    example = EXAMPLE.read_text(encoding="utf-8")
    docs = DOCS.read_text(encoding="utf-8")
    assert f"```python\n{example}```" in docs


def test_the_plugin_imports_nothing_heavy_at_pytest_start() -> None:
    # Every pytest run of an environment with uavsched installed imports the plugin.
    code = (
        "import sys, uavsched_testing.plugin; "
        "heavy = [m for m in ('scheduler.daemon', 'mock_vehicle.px4.fleet', 'numpy') if m in sys.modules]; "
        "print(heavy)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == "[]"


# ---- the helpers ------------------------------------------------------------------------------------


def test_check_sequence() -> None:
    check_sequence(["accepted", "assigned", "in_progress", "completed"])
    check_sequence(["accepted", "accepted", "assigned", "accepted", "assigned", "in_progress", "failed"])
    with pytest.raises(AssertionError, match="after the terminal"):
        check_sequence(["accepted", "expired", "assigned"])
    with pytest.raises(AssertionError, match="after the terminal"):
        check_sequence(["accepted", "assigned", "in_progress", "completed", "completed"])
    with pytest.raises(AssertionError, match="None -> assigned"):
        check_sequence(["assigned"])
    with pytest.raises(AssertionError, match="accepted -> in_progress"):
        check_sequence(["accepted", "in_progress"])


async def test_wait_until_names_what_it_waited_for() -> None:
    await wait_until(lambda: True, 0.1)
    start = time.monotonic()
    with pytest.raises(WaitTimeout, match=r"the moon: not true within 0.2 s; it was 3"):
        await wait_until(lambda: False, 0.2, what="the moon", detail=lambda: "it was 3")
    # It waited the whole timeout, and gave up at its end rather than long after (the bound is
    # generous: the machine may be loaded).
    assert 0.2 <= time.monotonic() - start < 0.2 + 5.0
    with pytest.raises(ValueError, match="must be > 0"):
        await wait_until(lambda: True, 0)


async def test_status_log_waits_on_messages() -> None:
    import asyncio

    log = StatusLog()

    async def feed() -> None:
        for state in ("accepted", "assigned", "in_progress", "completed"):
            await asyncio.sleep(0.01)
            log.record("uavsched/f/tasks/a/status", {"id": "a", "state": state})
        log.record("uavsched/f/tasks/b/status", {"id": "b", "state": "rejected", "reason": "late"})
        log.record("uavsched/f/tasks/rejected", {"reason": "not JSON"})
        log.record("uavsched/f/vehicles/uav0/state", {"id": "uav0", "armed": False})

    feeder = asyncio.create_task(feed())
    assert await log.wait_state("a", "in_progress", 2.0) == "in_progress"
    assert await log.wait_terminal(["a", "b"], 2.0) == {"a": "completed", "b": "rejected"}
    await feeder
    assert log.rejected == [{"reason": "not JSON"}]
    assert log.vehicles["uav0"]["armed"] is False
    with pytest.raises(WaitTimeout, match=r"all of \['a', 'c'\] terminal.*a: accepted→assigned"):
        await log.wait_terminal(["a", "c"], 0.1)


@needs_mosquitto
def test_mosquitto_broker_on_its_own_stops_and_cleans_up() -> None:
    from uavsched_testing import MosquittoBroker

    with MosquittoBroker() as broker:
        pid = broker.pid
        directory = broker.log_path.parent
        assert pid is not None
        assert accepts_connections(broker.port)
        broker.stop()
        assert broker.pid is None
        assert not accepts_connections(broker.port)
        broker.start()
        again = broker.pid
        assert again is not None
        assert accepts_connections(broker.port)
    assert not accepts_connections(broker.port)
    assert _process_gone(pid)
    assert _process_gone(again)
    assert not directory.exists()
