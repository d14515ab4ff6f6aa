"""`uavsched mock --config FLEET.yaml`: exactly the fleet file's vehicles — system ids, names, the
ports they send to (shared or one each), signing keys, homes at the stations, its time scale."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from mavlink_bridge.codec import MavlinkCodec
from mock_vehicle.px4.fleet import MockFleet
from scheduler.config import ConfigError, load_config
from scheduler.mock_fleet_file import fleet_from_config

KEY_HEX = "ab" * 32


def fleet_yaml(tmp_path: Path, vehicles: str, *, time_scale: float = 1.0) -> Path:
    path = tmp_path / "fleet.yaml"
    path.write_text(
        textwrap.dedent(
            """\
            fleet_id: t
            origin: {lat_deg: 47.379752869, lon_deg: 8.519109348, alt_m: 488.0}
            area: {width_m: 4000.0, height_m: 4000.0}
            stations:
              - {id: depot, lat_deg: 47.397742, lon_deg: 8.545594, pads: 2}
              - {id: north, lat_deg: 47.40500, lon_deg: 8.530000, pads: 1, cv_knee_soc: 1.0}
            store_path: t.db
            """
        )
        + f"time_scale: {time_scale}\nvehicles:\n"
        + textwrap.indent(textwrap.dedent(vehicles), "  "),
        encoding="utf-8",
    )
    return path


def test_the_plan_is_the_files_vehicles_links_homes_and_time_scale(tmp_path: Path) -> None:
    path = fleet_yaml(
        tmp_path,
        f"""\
        - {{id: alpha, url: "udpin://127.0.0.1:14540", system_id: 7, state_of_health: 0.9}}
        - {{id: bravo, url: "udpin://127.0.0.1:14541", system_id: 3, signing_key: "{KEY_HEX}"}}
        - {{id: charlie, url: "udp://127.0.0.1:14541", system_id: 9, signing_key: "{KEY_HEX}"}}
        """,
        time_scale=12.5,
    )
    config = load_config(path, env={})
    plan = fleet_from_config(config)
    assert [(link.system_id, link.gcs) for link in plan.links] == [
        (7, ("127.0.0.1", 14540)),
        (3, ("127.0.0.1", 14541)),
        (9, ("127.0.0.1", 14541)),
    ]
    assert [link.signing_key for link in plan.links] == [None, bytes.fromhex(KEY_HEX), bytes.fromhex(KEY_HEX)]
    assert plan.speedup == 12.5
    vehicles = plan.scenario.fleet.vehicles
    assert [v.id for v in vehicles] == ["alpha", "bravo", "charlie"]
    assert vehicles[0].state_of_health == 0.9
    # Homes: vehicle i at station i mod the stations, in the file's order.
    stations = config.station_positions()
    homes = [(v.east_m, v.north_m) for v in vehicles]
    assert homes == [stations["depot"], stations["north"], stations["depot"]]
    assert [s.pads for s in plan.scenario.stations] == [2, 1]
    assert plan.scenario.stations[1].cv_knee_soc == pytest.approx(1.0)  # "no taper", just below 1
    assert (plan.scenario.origin.lat_deg, plan.scenario.area.width_m) == (47.379752869, 4000.0)

    fleet = MockFleet(plan.scenario, plan.links[0].gcs, speedup=plan.speedup, links=plan.links)
    assert [(v.sysid, v.setup.name, v.setup.gcs) for v in fleet.vehicles] == [
        (7, "alpha", ("127.0.0.1", 14540)),
        (3, "bravo", ("127.0.0.1", 14541)),
        (9, "charlie", ("127.0.0.1", 14541)),
    ]
    assert [v.setup.speedup for v in fleet.vehicles] == [12.5] * 3
    assert fleet.vehicles[0].setup.signing is None
    signing = fleet.vehicles[1].setup.signing
    assert signing is not None
    assert signing.secret_key == bytes.fromhex(KEY_HEX)


def test_the_time_scale_comes_with_the_environments_override_as_for_run(tmp_path: Path) -> None:
    path = fleet_yaml(tmp_path, '- {id: uav1, url: "udpin://127.0.0.1:14540", system_id: 1}\n')
    assert fleet_from_config(load_config(path, env={})).speedup == 1.0
    assert fleet_from_config(load_config(path, env={"UAVSCHED_TIME_SCALE": "10"})).speedup == 10.0


def test_a_link_the_mock_cannot_reach_is_refused_naming_the_vehicle(tmp_path: Path) -> None:
    path = fleet_yaml(
        tmp_path,
        """\
        - {id: alpha, url: "udpin://127.0.0.1:14540", system_id: 1}
        - {id: bravo, url: "tcp://127.0.0.1:5760", system_id: 2}
        """,
    )
    with pytest.raises(ConfigError, match=r"vehicles\.1 \(bravo\): url 'tcp://127\.0\.0\.1:5760'"):
        fleet_from_config(load_config(path, env={}))


def heard(sock: socket.socket, expected: set[int], seconds: float) -> set[int]:
    """The PX4 system ids heard on `sock`, until all of `expected` were or `seconds` passed."""
    codec = MavlinkCodec(255, 190)
    seen: set[int] = set()
    deadline = time.monotonic() + seconds
    sock.settimeout(0.2)
    while time.monotonic() < deadline and not expected <= seen:
        try:
            data = sock.recv(4096)
        except TimeoutError:
            continue
        for msg in codec.decode(data):
            if msg.get_type() == "HEARTBEAT" and msg.autopilot == 12:
                seen.add(msg.get_srcSystem())
    return seen


def test_mock_config_sends_each_vehicle_where_the_file_says(tmp_path: Path) -> None:
    with (
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as shared,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as own,
    ):
        shared.bind(("127.0.0.1", 0))
        own.bind(("127.0.0.1", 0))
        shared_port, own_port = shared.getsockname()[1], own.getsockname()[1]
        path = fleet_yaml(
            tmp_path,
            f"""\
            - {{id: uav1, url: "udpin://127.0.0.1:{shared_port}", system_id: 1}}
            - {{id: uav2, url: "udpin://127.0.0.1:{shared_port}", system_id: 2}}
            - {{id: uav3, url: "udpin://127.0.0.1:{own_port}", system_id: 5}}
            """,
        )
        proc = subprocess.Popen(
            [sys.executable, "-m", "scheduler.cli", "mock", "--config", str(path)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={"UAVSCHED_TIME_SCALE": "4", "PATH": "/usr/bin:/bin"},
        )
        try:
            on_shared = heard(shared, {1, 2}, 30.0)
            on_own = heard(own, {5}, 30.0)
        finally:
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=15)
    assert on_shared == {1, 2}
    assert on_own == {5}
    assert proc.returncode == 0, err
    # Named as the daemon names them (the file's ids), not the scenario's uav0, uav1, ...
    assert "uav1: system id 1 on udp://127.0.0.1:" in out
    assert f"-> udp://127.0.0.1:{shared_port}" in out
    assert "uav3: system id 5 on udp://127.0.0.1:" in out
    assert f"-> udp://127.0.0.1:{own_port}" in out


@pytest.mark.parametrize("extra", [["--count", "3"], ["--speedup", "10"], ["--gcs", "udp://127.0.0.1:14550"]])
def test_mock_config_refuses_options_the_file_decides(tmp_path: Path, extra: list[str]) -> None:
    path = fleet_yaml(tmp_path, '- {id: uav1, url: "udpin://127.0.0.1:14540", system_id: 1}\n')
    proc = subprocess.run(
        [sys.executable, "-m", "scheduler.cli", "mock", "--config", str(path), *extra],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert f"--config names the vehicles, their ports and the time scale; drop {extra[0]}" in proc.stderr
