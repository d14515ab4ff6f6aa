"""The daemon's config: YAML plus UAVSCHED_ environment overrides, errors that name file and field."""

from __future__ import annotations

import copy
import hashlib
import math
from pathlib import Path
from typing import Any

import pytest
import yaml
from pydantic import SecretStr

from mock_vehicle.geo import GeoOrigin
from mock_vehicle.scenarios.model import Station, VehicleSpec
from policies.registry import DEFAULT_POLICY
from scheduler.config import (
    ConfigError,
    DaemonConfig,
    MqttConfig,
    StationEntry,
    VehicleEntry,
    load_config,
    load_policy,
)

ORIGIN = {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0}
HEX_KEY = "00112233445566778899aabbccddeeff" * 2
SECRET = "s3cret-do-not-show"

BASE: dict[str, Any] = {
    "fleet_id": "alpha",
    "origin": ORIGIN,
    "area": {"width_m": 2000.0, "height_m": 1500.0},
    "vehicles": [
        {"id": "v1", "url": "udpin://127.0.0.1:14601", "system_id": 1},
        {"id": "v2", "url": "udpin://127.0.0.1:14601", "system_id": 2, "state_of_health": 0.9},
        {"id": "v3", "url": "tcp://10.0.0.7:5760"},
    ],
    "stations": [
        {"id": "s1", "lat_deg": 47.40, "lon_deg": 8.55, "pads": 2},
        {"id": "s2", "lat_deg": 47.398, "lon_deg": 8.546, "swap_time_s": 60.0},
    ],
    "mqtt": {"url": "mqtt://broker.local:1884", "username": "uav"},
    "time_scale": 2.0,
}


def _point(east_m: float, north_m: float) -> tuple[float, float]:
    lat, lon, _ = GeoOrigin(ORIGIN["lat_deg"], ORIGIN["lon_deg"], ORIGIN["alt_m"]).to_geodetic(
        east_m, north_m
    )
    return lat, lon


def _write(tmp_path: Path, data: Any, name: str = "fleet.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


def _load(tmp_path: Path, data: Any, env: dict[str, str] | None = None) -> DaemonConfig:
    return load_config(_write(tmp_path, data), env=env or {})


def _error(tmp_path: Path, data: Any, env: dict[str, str] | None = None) -> str:
    with pytest.raises(ConfigError) as info:
        _load(tmp_path, data, env)
    return str(info.value)


# ---- a valid file ----


def test_valid_yaml_loads_with_defaults(tmp_path: Path) -> None:
    config = _load(tmp_path, BASE)
    assert config.fleet_id == "alpha"
    assert [v.id for v in config.vehicles] == ["v1", "v2", "v3"]
    assert config.vehicles[0].system_id == 1
    assert config.vehicles[1].state_of_health == 0.9
    assert config.vehicles[2].system_id == 1  # default
    assert config.vehicles[0].signing_key_bytes() is None
    assert config.stations[0].pads == 2
    assert config.stations[1].charge_power_w == 400.0
    assert config.time_scale == 2.0
    assert config.policy == DEFAULT_POLICY  # the shipped policy, not a copy of its name
    assert config.watchdog_s == 5.0
    assert config.log_level == "INFO"
    assert config.vehicle_spec == VehicleSpec()
    th = config.thresholds
    assert (th.battery_critical_pct, th.battery_reserve_pct) == (15.0, 8.0)
    assert (th.command_failures_out_of_service, th.heartbeat_timeout_s) == (3, 3.0)
    # Relative paths start at the config file's directory.
    assert config.store_path == tmp_path / "uavsched.db"
    mq = config.mqtt
    assert (mq.host, mq.port, mq.tls, mq.keepalive_s) == ("broker.local", 1884, False, 10)
    assert mq.client_id == "uavsched-alpha"
    assert mq.password_value() is None


def test_mqtt_defaults_and_tls_from_scheme(tmp_path: Path) -> None:
    data = {k: v for k, v in BASE.items() if k != "mqtt"}
    mq = _load(tmp_path, data).mqtt
    assert (mq.url, mq.host, mq.port, mq.tls) == ("mqtt://127.0.0.1:1883", "127.0.0.1", 1883, False)
    assert mq.client_id == "uavsched-alpha"
    tls = MqttConfig(url="mqtts://broker.example.com")
    assert (tls.host, tls.port, tls.tls) == ("broker.example.com", 8883, True)
    assert MqttConfig(url="mqtt://h:8883", tls=True).tls
    assert _load(tmp_path, {**BASE, "mqtt": {"client_id": "mine"}}).mqtt.client_id == "mine"


def test_geography_helpers(tmp_path: Path) -> None:
    config = _load(tmp_path, BASE)
    assert config.geo() == GeoOrigin(ORIGIN["lat_deg"], ORIGIN["lon_deg"], ORIGIN["alt_m"])
    east, north = config.to_local(*_point(300.0, 700.0))
    assert math.isclose(east, 300.0, abs_tol=1e-6)
    assert math.isclose(north, 700.0, abs_tol=1e-6)
    assert config.contains(*_point(1.0, 1.0))
    assert config.contains(*_point(1999.0, 1499.0))
    assert not config.contains(*_point(-5.0, 10.0))  # west of the origin
    assert not config.contains(*_point(100.0, 1501.0))  # north of the area
    positions = config.station_positions()
    assert list(positions) == ["s1", "s2"]
    assert positions["s1"] == config.to_local(47.40, 8.55)
    stations = config.local_stations()
    assert all(isinstance(s, Station) for s in stations)
    assert (stations[0].id, stations[0].pads, stations[0].east_m) == ("s1", 2, positions["s1"][0])
    assert stations[1].swap_time_s == 60.0


# ---- environment overrides ----


def test_env_overrides_win_nested_and_top_level(tmp_path: Path) -> None:
    env = {
        "UAVSCHED_TIME_SCALE": "20",
        "UAVSCHED_MQTT__PASSWORD": SECRET,
        "UAVSCHED_THRESHOLDS__BATTERY_CRITICAL_PCT": "25",
        "UAVSCHED_VEHICLE_SPEC__BATTERY_CAPACITY_WH": "120",
        "UAVSCHED_LOG_LEVEL": "debug",
        "UAVSCHED_FLEET_ID": "bravo",
        "PATH": "/usr/bin",  # not ours: ignored
    }
    config = _load(tmp_path, BASE, env)
    assert config.time_scale == 20.0  # the file says 2
    assert config.fleet_id == "bravo"
    # With a password, the default client id is derived from it (docs/operations.md).
    assert config.mqtt.client_id == config.mqtt.default_client_id("bravo")
    assert config.mqtt.client_id.startswith("uavsched-bravo-")
    assert config.log_level == "DEBUG"
    # Nested overrides merge into the file's section: the rest of it stays.
    assert config.mqtt.url == "mqtt://broker.local:1884"
    assert config.mqtt.username == "uav"
    assert config.mqtt.password_value() == SECRET
    assert config.thresholds.battery_critical_pct == 25.0
    assert config.thresholds.battery_reserve_pct == 8.0
    assert config.vehicle_spec.battery_capacity_wh == 120.0
    assert config.vehicle_spec.cruise_airspeed_m_s == VehicleSpec().cruise_airspeed_m_s


def test_env_from_os_environ(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("UAVSCHED_TIME_SCALE", "7.5")
    monkeypatch.setenv("UAVSCHED_MQTT__KEEPALIVE_S", "30")
    config = load_config(_write(tmp_path, BASE))
    assert (config.time_scale, config.mqtt.keepalive_s) == (7.5, 30)
    # A given mapping replaces os.environ entirely.
    assert load_config(_write(tmp_path, BASE), env={}).time_scale == 2.0


def test_env_replaces_a_list_as_json(tmp_path: Path) -> None:
    env = {"UAVSCHED_VEHICLES": '[{"id": "solo", "url": "udpout://127.0.0.1:14550", "system_id": 9}]'}
    config = _load(tmp_path, BASE, env)
    assert [(v.id, v.system_id) for v in config.vehicles] == [("solo", 9)]


def test_env_only_without_a_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    env = {
        "UAVSCHED_FLEET_ID": "envonly",
        "UAVSCHED_ORIGIN": '{"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488}',
        "UAVSCHED_AREA__WIDTH_M": "500",
        "UAVSCHED_AREA__HEIGHT_M": "500",
        "UAVSCHED_VEHICLES": '[{"id": "v1", "url": "udpin://0.0.0.0:14601"}]',
        "UAVSCHED_STATIONS": '[{"id": "s1", "lat_deg": 47.398, "lon_deg": 8.546}]',
        "UAVSCHED_STORE_PATH": "tasks.db",
    }
    config = load_config(None, env=env)
    assert (config.fleet_id, config.area.width_m) == ("envonly", 500.0)
    assert config.store_path == Path("tasks.db")


def test_env_errors_name_the_variable(tmp_path: Path) -> None:
    message = _error(tmp_path, BASE, {"UAVSCHED_TIME_SCALE": "-1"})
    assert message.startswith(f"{tmp_path / 'fleet.yaml'}: time_scale: ")
    assert "greater than 0" in message
    assert "UAVSCHED_TIME_SCALE" in message
    assert "UAVSCHED_TIMESCALE: no such setting" in _error(tmp_path, BASE, {"UAVSCHED_TIMESCALE": "3"})
    message = _error(tmp_path, BASE, {"UAVSCHED_MQTT__PASWORD": "x"})
    assert "mqtt.pasword: Extra inputs are not permitted" in message
    assert "UAVSCHED_MQTT__PASWORD" in message
    assert "UAVSCHED_VEHICLES is not valid JSON" in _error(tmp_path, BASE, {"UAVSCHED_VEHICLES": "v1,v2"})


# ---- bad fields, each named ----


def _with(path: str, value: Any) -> dict[str, Any]:
    """BASE with the value at a dotted path (list indices as numbers) replaced."""
    data = copy.deepcopy(BASE)
    *parents, last = path.split(".")
    node: Any = data
    for part in parents:
        node = node[int(part)] if isinstance(node, list) else node[part]
    if isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value
    return data


_OUTSIDE = {"id": "far", "lat_deg": _point(2500.0, 100.0)[0], "lon_deg": _point(2500.0, 100.0)[1]}

BAD_CASES: list[tuple[str, dict[str, Any], str]] = [
    (
        "system_id_300",
        _with("vehicles.0.system_id", 300),
        "vehicles.0.system_id: Input should be less than or equal to 254",
    ),
    ("system_id_0", _with("vehicles.1.system_id", 0), "vehicles.1.system_id: Input should be greater than"),
    (
        "duplicate_vehicle_id",
        _with("vehicles.2.id", "v1"),
        "vehicles: Value error, duplicate vehicle id 'v1' (vehicles.0 and vehicles.2)",
    ),
    (
        "duplicate_url_and_system_id",
        _with("vehicles.1.system_id", 1),
        "vehicles: Value error, vehicles.0 and vehicles.1 are both system 1 on udpin://127.0.0.1:14601",
    ),
    ("bad_vehicle_id", _with("vehicles.0.id", "v 1"), "vehicles.0.id: String should match pattern"),
    (
        "bad_mavlink_url",
        _with("vehicles.0.url", "http://x:1"),
        "vehicles.0.url: Value error, unsupported scheme",
    ),
    ("mavlink_url_without_port", _with("vehicles.0.url", "udpin://127.0.0.1"), "vehicles.0.url: Value error"),
    (
        "station_outside_area",
        _with("stations.1", _OUTSIDE),
        "stations: Value error, station 'far' (stations.1)",
    ),
    (
        "duplicate_station_id",
        _with("stations.1.id", "s1"),
        "stations: Value error, duplicate station id 's1'",
    ),
    ("no_stations", _with("stations", []), "stations: List should have at least 1 item"),
    ("no_vehicles", _with("vehicles", []), "vehicles: List should have at least 1 item"),
    ("unknown_top_key", {**BASE, "fleet_name": "x"}, "fleet_name: Extra inputs are not permitted"),
    (
        "unknown_nested_key",
        _with("vehicles.0.colour", "red"),
        "vehicles.0.colour: Extra inputs are not permitted",
    ),
    (
        "bad_mqtt_url",
        _with("mqtt.url", "http://broker:1883"),
        "mqtt.url: Value error, unsupported scheme 'http'",
    ),
    ("mqtt_url_bad_port", _with("mqtt.url", "mqtt://broker:99999"), "mqtt.url: Value error, bad port"),
    (
        "mqtt_url_with_credentials",
        _with("mqtt.url", "mqtt://u:pw@broker"),
        "mqtt.url: Value error, put credentials",
    ),
    (
        "mqtts_without_tls",
        _with("mqtt", {"url": "mqtts://broker", "tls": False}),
        "mqtt: Value error, mqtts:// means TLS",
    ),
    (
        "both_signing_keys",
        _with(
            "vehicles.2",
            {
                "id": "v3",
                "url": "tcp://10.0.0.7:5760",
                "signing_key": HEX_KEY,
                "signing_key_file": "fleet.yaml",
            },
        ),
        "vehicles.2: Value error, give signing_key or signing_key_file, not both",
    ),
    (
        "signing_key_not_hex",
        _with("vehicles.2.signing_key", "xyz"),
        "vehicles.2.signing_key: Value error, signing",
    ),
    (
        "missing_key_file",
        _with("vehicles.2.signing_key_file", "nope.key"),
        "vehicles.2.signing_key_file: Value error",
    ),
    ("time_scale_zero", {**BASE, "time_scale": 0}, "time_scale: Input should be greater than 0"),
    ("bad_log_level", {**BASE, "log_level": "loud"}, "log_level: Input should be 'DEBUG'"),
    ("area_negative", _with("area.width_m", -1), "area.width_m: Input should be greater than 0"),
    ("origin_lat", _with("origin.lat_deg", 91), "origin.lat_deg: Input should be less than or equal to 90"),
    ("missing_fleet_id", {k: v for k, v in BASE.items() if k != "fleet_id"}, "fleet_id: Field required"),
    (
        "reserve_above_critical",
        {**BASE, "thresholds": {"battery_critical_pct": 5.0}},
        "thresholds: Value error, battery_reserve_pct (8.0) must not exceed battery_critical_pct (5.0)",
    ),
]


@pytest.mark.parametrize(("data", "expected"), [c[1:] for c in BAD_CASES], ids=[c[0] for c in BAD_CASES])
def test_bad_field_is_named(tmp_path: Path, data: dict[str, Any], expected: str) -> None:
    message = _error(tmp_path, data)
    assert message.startswith(f"{tmp_path / 'fleet.yaml'}: ")
    assert expected in message


def test_every_failing_field_is_named(tmp_path: Path) -> None:
    data = _with("vehicles.0.system_id", 300)
    data["time_scale"] = -2
    data["mqtt"] = {"url": "ftp://x"}
    message = _error(tmp_path, data)
    for field in ("vehicles.0.system_id", "time_scale", "mqtt.url"):
        assert f"{field}: " in message


def test_example_message_format(tmp_path: Path) -> None:
    path = _write(tmp_path, _with("vehicles.0.system_id", 300))
    with pytest.raises(ConfigError) as info:
        load_config(path, env={})
    assert str(info.value) == f"{path}: vehicles.0.system_id: Input should be less than or equal to 254"
    assert isinstance(info.value, ValueError)


# ---- unreadable files ----


def test_missing_file_names_it(tmp_path: Path) -> None:
    path = tmp_path / "absent.yaml"
    with pytest.raises(ConfigError, match=r"absent\.yaml: cannot read config file"):
        load_config(path, env={})


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("fleet_id: [unclosed\n", "not valid YAML"),
        ("- just\n- a list\n", "expected a mapping at the top level, got list"),
        ("fleet_id: a\n_env_prefix: X_\n", "_env_prefix: Extra inputs are not permitted"),
    ],
    ids=["bad_yaml", "not_a_mapping", "settings_option_key"],
)
def test_bad_yaml_names_the_file(tmp_path: Path, text: str, expected: str) -> None:
    path = tmp_path / "broken.yaml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_config(path, env={})
    message = str(info.value)
    assert message.startswith(f"{path}: ")
    assert expected in message
    assert "\n" not in message


def test_empty_file_reports_the_required_fields(tmp_path: Path) -> None:
    path = tmp_path / "empty.yaml"
    path.write_text("", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"empty\.yaml: fleet_id: Field required"):
        load_config(path, env={})


# ---- secrets ----


def test_secrets_not_in_str_or_repr(tmp_path: Path) -> None:
    data = _with("vehicles.2.signing_key", HEX_KEY)
    data["mqtt"] = {"url": "mqtt://broker:1883", "username": "uav", "password": SECRET}
    config = _load(tmp_path, data)
    for text in (
        str(config),
        repr(config),
        repr(config.mqtt),
        repr(config.vehicles[2]),
        config.model_dump_json(),
    ):
        assert SECRET not in text
        assert HEX_KEY not in text
    assert isinstance(config.mqtt.password, SecretStr)
    assert config.mqtt.password_value() == SECRET
    assert config.vehicles[2].signing_key_bytes() == bytes.fromhex(HEX_KEY)


def test_secrets_not_in_error_messages(tmp_path: Path) -> None:
    bad_key = "zz" + SECRET  # not hex: rejected, and must not be echoed
    data = _with("vehicles.2.signing_key", bad_key)
    data["mqtt"] = {"url": "mqtt://broker:1883", "password": SECRET}  # no username: rejected
    with pytest.raises(ConfigError) as info:
        load_config(_write(tmp_path, data), env={"UAVSCHED_TIME_SCALE": "-1"})
    err = info.value
    assert "vehicles.2.signing_key" in str(err)
    assert "mqtt: Value error, a password needs a username" in str(err)
    # Neither the message nor the chained pydantic error carries input values.
    for text in (str(err), repr(err), str(err.__cause__), repr(err.__cause__)):
        assert SECRET not in text


def test_password_file_is_read_and_stripped(tmp_path: Path) -> None:
    (tmp_path / "secrets").mkdir()
    (tmp_path / "secrets" / "mqtt.pw").write_text(f"  {SECRET}\n", encoding="utf-8")
    data = _with("mqtt", {"url": "mqtts://broker", "username": "uav", "password_file": "secrets/mqtt.pw"})
    config = _load(tmp_path, data)
    assert config.mqtt.password_file == tmp_path / "secrets" / "mqtt.pw"
    assert config.mqtt.password_value() == SECRET
    assert SECRET not in repr(config)


def test_password_and_password_file_exclusive(tmp_path: Path) -> None:
    (tmp_path / "pw").write_text(SECRET, encoding="utf-8")
    data = _with("mqtt", {"username": "u", "password": "x", "password_file": "pw"})
    assert "mqtt: Value error, give password or password_file, not both" in _error(tmp_path, data)


def test_empty_password_file_fails_at_load(tmp_path: Path) -> None:
    (tmp_path / "pw").write_text("\n", encoding="utf-8")
    message = _error(tmp_path, _with("mqtt", {"username": "u", "password_file": "pw"}))
    assert "mqtt.password_file: " in message
    assert "empty password file" in message


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        (HEX_KEY.encode() + b"\n", bytes.fromhex(HEX_KEY)),
        (b"correct horse battery staple\n", hashlib.sha256(b"correct horse battery staple").digest()),
        (bytes(range(32)), bytes(range(32))),
    ],
    ids=["hex", "passphrase", "raw"],
)
def test_signing_key_file(tmp_path: Path, content: bytes, expected: bytes) -> None:
    (tmp_path / "fleet.key").write_bytes(content)
    (tmp_path / "fleet.key").chmod(0o600)
    config = _load(tmp_path, _with("vehicles.2.signing_key_file", "fleet.key"))
    assert config.vehicles[2].signing_key_file == tmp_path / "fleet.key"
    assert config.vehicles[2].signing_key_bytes() == expected


def test_empty_signing_key_file_fails_at_load(tmp_path: Path) -> None:
    (tmp_path / "fleet.key").write_bytes(b"   \n")
    (tmp_path / "fleet.key").chmod(0o600)
    message = _error(tmp_path, _with("vehicles.2.signing_key_file", "fleet.key"))
    assert "vehicles.2.signing_key_file: " in message
    assert "empty signing key file" in message


def test_vehicles_on_one_link_share_its_signing_key(tmp_path: Path) -> None:
    (tmp_path / "fleet.key").write_text(HEX_KEY, encoding="utf-8")
    (tmp_path / "fleet.key").chmod(0o600)
    data = _with("vehicles.0.signing_key_file", "fleet.key")
    assert "vehicles.1: vehicles on udpin://127.0.0.1:14601 must share one signing key" in _error(
        tmp_path, data
    )
    # The same key, once from a file and once inline, is fine.
    data["vehicles"][1]["signing_key"] = HEX_KEY
    config = _load(tmp_path, data)
    assert config.vehicles[0].signing_key_bytes() == config.vehicles[1].signing_key_bytes()


def test_models_are_frozen(tmp_path: Path) -> None:
    config = _load(tmp_path, BASE)
    with pytest.raises(ValueError, match="frozen"):
        config.time_scale = 3.0  # type: ignore[misc]
    entry = VehicleEntry(id="x", url="serial:///dev/ttyUSB0?baud=57600")
    assert entry.system_id == 1
    assert StationEntry(id="s", lat_deg=0.0, lon_deg=0.0).pads == 1


def test_the_shipped_example_config_loads() -> None:
    from pathlib import Path as _Path

    cfg = load_config(_Path(__file__).resolve().parents[1] / "examples" / "fleet.yaml", env={})
    assert cfg.fleet_id == "demo"
    assert [v.id for v in cfg.vehicles] == ["uav1", "uav2"]
    assert all(cfg.contains(s.lat_deg, s.lon_deg) for s in cfg.stations)
    assert cfg.policy == DEFAULT_POLICY  # the example flies what ships


# ---- the policy: its name checked at load, a load failure in the same form ----


def test_an_unknown_policy_names_the_file_and_the_field(tmp_path: Path) -> None:
    message = _error(tmp_path, {**BASE, "policy": "greedyy"})
    assert message.startswith(f"{tmp_path / 'fleet.yaml'}: policy: unknown policy 'greedyy': ")
    assert "greedy" in message.split(": ", 3)[3]  # the registered names, to pick from
    assert "\n" not in message
    message = _error(tmp_path, {**BASE, "policy": "greedy"}, {"UAVSCHED_POLICY": "nope"})
    assert message.startswith(f"{tmp_path / 'fleet.yaml'}: policy: unknown policy 'nope'")
    assert message.endswith("(set in the environment: UAVSCHED_POLICY)")


def test_policy_options_that_do_not_parse_are_refused_at_load(tmp_path: Path) -> None:
    message = _error(tmp_path, {**BASE, "policy": "greedy:fast"})
    expected = "policy: policy 'greedy:fast': option 'fast' is not key=value"
    assert message == f"{tmp_path / 'fleet.yaml'}: {expected}"


def test_a_registered_policy_whose_checkpoint_is_missing_is_refused_at_load(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from dataclasses import replace

    from policies import registry

    gone = tmp_path / "no-checkpoint"
    monkeypatch.setitem(registry.REGISTRY, "mappo", replace(registry.REGISTRY["mappo"], checkpoint=gone))
    message = _error(tmp_path, {**BASE, "policy": "mappo"})
    assert message.startswith(f"{tmp_path / 'fleet.yaml'}: policy: policy 'mappo' is not available: ")
    assert f"no checkpoint at {gone}" in message


@pytest.mark.parametrize(
    ("spec", "reason"),
    [
        ("greedy:bogus=1", "policy 'greedy:bogus=1': greedy: unknown option(s) bogus"),
        ("{ckpt}", "{ckpt}/manifest.json: not a uavsched-policy manifest"),
    ],
    ids=["option the policy refuses", "checkpoint that does not load"],
)
def test_a_policy_that_parses_but_does_not_load_names_the_file_and_the_field(
    tmp_path: Path, spec: str, reason: str
) -> None:
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "manifest.json").write_text("{}", encoding="utf-8")  # a checkpoint by its look only
    path = _write(tmp_path, {**BASE, "policy": spec.format(ckpt=ckpt)})
    config = load_config(path, env={})  # the name is fine: nothing is loaded to check it
    with pytest.raises(ConfigError) as info:
        load_policy(config, path, env={})
    assert str(info.value).startswith(f"{path}: policy: {reason.format(ckpt=ckpt)}")
    assert "\n" not in str(info.value)
