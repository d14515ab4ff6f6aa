"""The daemon's MQTT security settings: client certificates, client ids, errors that name the field."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest
import yaml

from scheduler.bus import MqttBus
from scheduler.config import ConfigError, DaemonConfig, load_config
from uavsched_testing.certs import Pki, make_pki

BASE: dict[str, Any] = {
    "fleet_id": "demo",
    "origin": {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0},
    "area": {"width_m": 2000.0, "height_m": 1500.0},
    "vehicles": [{"id": "v1", "url": "udpin://127.0.0.1:14601"}],
    "stations": [{"id": "s1", "lat_deg": 47.40, "lon_deg": 8.55}],
}


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    return make_pki(tmp_path_factory.mktemp("pki"), clients=("uavsched-demo", "other"))


def load(tmp_path: Path, mqtt: dict[str, Any], fleet_id: str = "demo") -> DaemonConfig:
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump({**BASE, "fleet_id": fleet_id, "mqtt": mqtt}), encoding="utf-8")
    return load_config(path, env={})


def error(tmp_path: Path, mqtt: dict[str, Any]) -> str:
    with pytest.raises(ConfigError) as info:
        load(tmp_path, mqtt)
    return str(info.value)


def tls_mqtt(pki: Pki, name: str = "uavsched-demo", **extra: Any) -> dict[str, Any]:
    cert = pki.clients[name]
    return {
        "url": "mqtts://broker.example:8884",
        "ca_file": str(pki.ca_file),
        "cert_file": str(cert.cert_file),
        "key_file": str(cert.key_file),
        **extra,
    }


def test_a_client_certificate_loads(tmp_path: Path, pki: Pki) -> None:
    mq = load(tmp_path, tls_mqtt(pki)).mqtt
    assert (mq.tls, mq.port) == (True, 8884)
    assert mq.cert_file == pki.clients["uavsched-demo"].cert_file
    assert mq.check_tls_files() == []


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        ({"key_file": None}, "mqtt: Value error, a client certificate needs both cert_file and key_file"),
        ({"cert_file": None}, "a client certificate needs both cert_file and key_file"),
        (
            {"url": "mqtt://broker.example:1883", "ca_file": None},
            "cert_file and key_file are given but TLS is off",
        ),
        ({"cert_file": "missing.crt"}, "mqtt.cert_file: Value error, no such file"),
    ],
)
def test_client_certificate_settings_are_checked(
    tmp_path: Path, pki: Pki, change: dict[str, Any], expected: str
) -> None:
    mqtt = {k: v for k, v in {**tls_mqtt(pki), **change}.items() if v is not None}
    assert expected in error(tmp_path, mqtt)


def test_tls_files_are_loaded_at_start_with_the_field_named(tmp_path: Path, pki: Pki) -> None:
    not_pem = tmp_path / "not-a-cert.pem"
    not_pem.write_text("hello\n", encoding="utf-8")
    assert "mqtt.ca_file: " in error(tmp_path, tls_mqtt(pki, ca_file=str(not_pem)))
    # Another client's key: not the certificate's.
    wrong_key = str(pki.clients["other"].key_file)
    assert "mqtt.cert_file/key_file: " in error(tmp_path, tls_mqtt(pki, key_file=wrong_key))


def test_a_key_file_every_user_can_read_is_refused(tmp_path: Path, pki: Pki) -> None:
    key = tmp_path / "open.key"
    key.write_bytes(pki.clients["uavsched-demo"].key_file.read_bytes())
    os.chmod(key, 0o644)
    message = error(tmp_path, tls_mqtt(pki, key_file=str(key)))
    assert "mqtt.key_file: " in message
    assert "readable by every user (mode 0644); chmod 600 it" in message
    os.chmod(key, 0o600)
    assert load(tmp_path, tls_mqtt(pki, key_file=str(key))).mqtt.key_file == key


@pytest.mark.parametrize("bad", ["uavsched/demo", "uavsched-#", "a+b", "with space", "x" * 129, ""])
def test_a_client_id_that_could_not_stand_in_a_topic_is_refused(tmp_path: Path, bad: str) -> None:
    message = error(tmp_path, {"client_id": bad})
    assert "mqtt.client_id: " in message
    assert "A-Z a-z 0-9 _ . -" in message


def test_a_configured_client_id_is_kept(tmp_path: Path) -> None:
    assert (
        load(tmp_path, {"client_id": "uavsched-demo.primary_1"}).mqtt.client_id == "uavsched-demo.primary_1"
    )


def test_the_default_client_id_is_derived_from_the_password(tmp_path: Path) -> None:
    first = load(tmp_path, {"username": "uavsched-demo", "password": "correct horse"}).mqtt.client_id
    again = load(tmp_path, {"username": "uavsched-demo", "password": "correct horse"}).mqtt.client_id
    other = load(tmp_path, {"username": "uavsched-demo", "password": "battery staple"}).mqtt.client_id
    north = load(tmp_path, {"username": "uavsched-demo", "password": "correct horse"}, "north").mqtt.client_id
    assert first is not None
    assert north is not None
    assert first == again  # stable: the broker keeps the persistent session across restarts
    assert first.startswith("uavsched-demo-")
    assert len(first) == len("uavsched-demo-") + 16
    assert other != first  # not to be had without the password
    assert north.startswith("uavsched-north-")
    assert north[-16:] != first[-16:]
    assert "horse" not in first


def test_the_default_client_id_from_a_password_file_and_from_a_client_key(tmp_path: Path, pki: Pki) -> None:
    secret = tmp_path / "mqtt-password.txt"
    secret.write_text("correct horse\n", encoding="utf-8")
    from_file = load(tmp_path, {"username": "u", "password_file": str(secret)}).mqtt.client_id
    inline = load(tmp_path, {"username": "u", "password": "correct horse"}).mqtt.client_id
    assert from_file == inline
    by_key = load(tmp_path, tls_mqtt(pki)).mqtt.client_id
    by_other_key = load(tmp_path, tls_mqtt(pki, "other")).mqtt.client_id
    assert by_key is not None
    assert by_key.startswith("uavsched-demo-")
    assert by_key != by_other_key


def test_without_any_secret_the_default_client_id_is_the_fleets(tmp_path: Path) -> None:
    # An anonymous broker admits anyone: no client id could protect the session there.
    assert load(tmp_path, {}).mqtt.client_id == "uavsched-demo"


def test_the_bus_wants_a_certificate_with_its_key() -> None:
    with pytest.raises(ValueError, match="both tls_cert_file and tls_key_file"):
        MqttBus("127.0.0.1", 8883, client_id="x", tls_cert_file="c.crt")
    with pytest.raises(ValueError, match="both tls_cert_file and tls_key_file"):
        MqttBus("127.0.0.1", 8883, client_id="x", tls_key_file="c.key")
