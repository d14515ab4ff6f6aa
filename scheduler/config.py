"""The daemon's configuration: a YAML file plus `UAVSCHED_…` environment overrides.

    config = load_config("fleet.yaml")            # env from os.environ
    config = load_config("fleet.yaml", env={...})  # or from a given mapping (tests)

The environment wins over the file. Nested fields take `__`:
`UAVSCHED_MQTT__PASSWORD=s3cret`, `UAVSCHED_TIME_SCALE=20`,
`UAVSCHED_THRESHOLDS__BATTERY_CRITICAL_PCT=20`; a nested override merges into
what the file says (the rest of `mqtt:` stays). A list (`vehicles`, `stations`)
is replaced whole, as JSON: `UAVSCHED_VEHICLES='[{"id": "a", "url": "…"}]'`.

Relative paths (`store_path`, `signing_key_file`, `password_file`, `ca_file`,
`cert_file`, `key_file`) are taken from the config file's directory, whichever source set them; with
no file, from the working directory. Files named in the config must exist;
`load_config` also reads every secret file once, so a bad key or an empty
password file fails at load and not at the first connection; the TLS files are
loaded as the connection will load them (a CA that is no certificate, a key
that does not match its certificate, a key file every user may read: errors).

Every problem raises `ConfigError`, one message naming the file and each
failing field with its reason. Secrets are `SecretStr`: they show as
`'**********'` in `str`/`repr`, and validation errors never carry input values.

Geography: `origin` is the south-west corner of the operating area; local
ENU east/north are metres from it, and the area is the rectangle
[0, width_m] × [0, height_m].
"""

from __future__ import annotations

import hashlib
import os
import re
import ssl
import stat
import sys
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, Self
from urllib.parse import urlsplit

import yaml
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PrivateAttr,
    SecretStr,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError
from pydantic_settings import (
    BaseSettings,
    EnvSettingsSource,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    SettingsError,
)

from mock_vehicle.geo import GeoOrigin
from mock_vehicle.scenarios.io import format_validation_error
from mock_vehicle.scenarios.model import Station, VehicleSpec
from policies.errors import PolicyLoadError
from policies.registry import (
    DEFAULT_POLICY,
    MANIFEST,
    PRETRAINED_POLICY,
    REGISTRY,
    UnknownPolicyError,
    is_available,
    parse_spec,
)
from policies.registry import load as load_policy_spec

if TYPE_CHECKING:
    from policies.interface import Policy

ENV_PREFIX = "UAVSCHED_"
ENV_NESTED_DELIMITER = "__"
MIN_PASSPHRASE_CHARS = 12  # a passphrase is hashed into the key: a short one is guessable offline
MAVLINK_SCHEMES = ("udpin", "udp", "udpout", "tcp", "serial")
MQTT_DEFAULT_PORTS = {"mqtt": 1883, "mqtts": 8883}
LogLevel = Literal["DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"]


class ConfigError(ValueError):
    """A configuration that cannot be read or used; the message names the file and the fields."""


# ---- load context: where relative paths start, which environment to read ----


@dataclass(frozen=True)
class _LoadContext:
    base_dir: Path | None
    environ: Mapping[str, str] | None


_CONTEXT: ContextVar[_LoadContext | None] = ContextVar("uavsched_config_context", default=None)


@contextmanager
def _loading(ctx: _LoadContext) -> Iterator[None]:
    token = _CONTEXT.set(ctx)
    try:
        yield
    finally:
        _CONTEXT.reset(token)


def _resolve(path: Path) -> Path:
    path = path.expanduser()
    ctx = _CONTEXT.get()
    if path.is_absolute() or ctx is None or ctx.base_dir is None:
        return path
    return ctx.base_dir / path


def _existing_file(path: Path) -> Path:
    path = _resolve(path)
    if not path.is_file():
        raise ValueError(f"no such file: {path}")
    return path


ConfigPath = Annotated[Path, AfterValidator(_resolve)]
ExistingFile = Annotated[Path, AfterValidator(_existing_file)]


# ---- field types ----

_HEX_KEY_RE = re.compile(r"[0-9A-Fa-f]{64}")

Identifier = Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,32}$")]
PositiveFloat = Annotated[float, Field(gt=0.0)]
Percent = Annotated[float, Field(gt=0.0, le=100.0)]


def _upper(value: Any) -> Any:
    return value.upper() if isinstance(value, str) else value


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, hide_input_in_errors=True)


class OriginConfig(_Model):
    """Geodetic position (WGS84) of the area's south-west corner, the ENU origin."""

    lat_deg: Annotated[float, Field(ge=-90.0, le=90.0)]
    lon_deg: Annotated[float, Field(ge=-180.0, le=180.0)]
    alt_m: float


class AreaConfig(_Model):
    """The operating area: [0, width_m] east × [0, height_m] north of the origin."""

    width_m: PositiveFloat
    height_m: PositiveFloat

    def contains_local(self, east_m: float, north_m: float) -> bool:
        return 0.0 <= east_m <= self.width_m and 0.0 <= north_m <= self.height_m


class VehicleEntry(_Model):
    """One vehicle: where its MAVLink link is and which system id it flies as.

    Several vehicles may share a `url` (one link carries them all); a link signs
    for all its vehicles, so those must share one signing key (checked by `load_config`).
    """

    id: Identifier
    url: str
    system_id: Annotated[int, Field(ge=1, le=254)] = 1
    state_of_health: Annotated[float, Field(gt=0.0, le=1.0)] = 1.0
    signing_key_file: ExistingFile | None = None
    signing_key: SecretStr | None = None
    _key_read: bytes | None = PrivateAttr(default=None)  # the key file's key, read once

    @field_validator("url")
    @classmethod
    def _mavlink_url(cls, url: str) -> str:
        expected = (
            "expected udpin://HOST:PORT, udpout://HOST:PORT, udp://HOST:PORT, tcp://HOST:PORT "
            "or serial:///DEVICE[?baud=N]"
        )
        parts = urlsplit(url)
        if parts.scheme not in MAVLINK_SCHEMES:
            raise ValueError(f"unsupported scheme {parts.scheme!r}; {expected}")
        if parts.scheme == "serial":
            if not parts.path:
                raise ValueError(f"no serial device; {expected}")
            return url
        try:
            port = parts.port
        except ValueError:
            raise ValueError(f"bad port; {expected}") from None
        if not parts.hostname or port is None or port == 0:
            raise ValueError(expected)
        return url

    @field_validator("signing_key")
    @classmethod
    def _hex_key(cls, key: SecretStr | None) -> SecretStr | None:
        if key is not None and not _HEX_KEY_RE.fullmatch(key.get_secret_value()):
            raise ValueError("signing_key must be 64 hex digits (a 32-byte key)")
        return key

    @model_validator(mode="after")
    def _one_key_source(self) -> Self:
        if self.signing_key is not None and self.signing_key_file is not None:
            raise ValueError("give signing_key or signing_key_file, not both")
        return self

    def signing_key_bytes(self) -> bytes | None:
        """The 32-byte MAVLink signing key, or None for an unsigned link.

        A key file holds 32 raw bytes, 64 hex digits, or a passphrase of at least
        `MIN_PASSPHRASE_CHARS` characters (hashed with SHA-256); it must not be readable
        or writable by other users. Read once (later calls give the same bytes); raises
        `ConfigError` when it cannot be read, is empty, too short or too open.
        """
        if self.signing_key is not None:
            return bytes.fromhex(self.signing_key.get_secret_value())
        if self.signing_key_file is None:
            return None
        if self._key_read is None:
            self._key_read = _read_signing_key(self.signing_key_file)
        return self._key_read


def _read_signing_key(path: Path) -> bytes:
    from mock_vehicle.px4.fleet import load_signing_key  # heavy import: only when needed

    try:
        mode = path.stat().st_mode
        if mode & 0o006:
            raise ConfigError(
                f"{path}: signing key file is open to other users (mode {mode & 0o777:o}); chmod 600 it"
            )
        raw = path.read_bytes()
        key = load_signing_key(path)
    except OSError as err:
        raise ConfigError(f"{path}: cannot read signing key file: {err.strerror or err}") from err
    except UnicodeDecodeError:
        raise ConfigError(
            f"{path}: signing key file is neither 32 raw bytes, 64 hex digits nor a UTF-8 passphrase"
        ) from None
    except ValueError as err:
        raise ConfigError(str(err)) from err
    text = raw.decode("utf-8", errors="replace").strip()
    is_key = len(raw) == 32 or (len(text) == 64 and _HEX_KEY_RE.fullmatch(text) is not None)
    if not is_key and len(text) < MIN_PASSPHRASE_CHARS:
        raise ConfigError(
            f"{path}: signing passphrase is {len(text)} characters; use at least {MIN_PASSPHRASE_CHARS} "
            "(or a 32-byte key: 64 hex digits)"
        )
    return key


class StationEntry(_Model):
    """A charging station: `pads` pads charging at `charge_power_w`, or swapping packs in `swap_time_s`."""

    id: Identifier
    lat_deg: Annotated[float, Field(ge=-90.0, le=90.0)]
    lon_deg: Annotated[float, Field(ge=-180.0, le=180.0)]
    pads: Annotated[int, Field(ge=1)] = 1
    charge_power_w: PositiveFloat = 400.0
    swap_time_s: PositiveFloat | None = None
    # The charge above which the charger tapers (constant voltage): what the policies' estimate
    # of when a pad frees up reads, as the simulator's stations have it.
    cv_knee_soc: Annotated[float, Field(gt=0.0, le=1.0)] = 0.8


CLIENT_ID_RE = re.compile(r"[A-Za-z0-9_.-]{1,128}")


def _safe_client_id(value: str | None) -> str | None:
    if value is not None and not CLIENT_ID_RE.fullmatch(value):
        raise ValueError(
            "1 to 128 of A-Z a-z 0-9 _ . - (no '/', '+', '#' or spaces: a broker's ACL may put the "
            "client id into a topic, as mosquitto's %c does)"
        )
    return value


class MqttConfig(_Model):
    """The broker: `mqtt://HOST[:PORT]` (1883) or `mqtts://HOST[:PORT]` (8883, TLS).

    Credentials go in `username` and `password` (or `password_file`), never in the url; a
    client certificate in `cert_file` and `key_file` (TLS only). `client_id` not given:
    `DaemonConfig` derives one no one can guess without the credentials (`default_client_id`).
    """

    url: str = "mqtt://127.0.0.1:1883"
    username: str | None = None
    password: SecretStr | None = None
    password_file: ExistingFile | None = None
    tls: bool = False  # filled from the scheme when not given: True iff mqtts
    ca_file: ExistingFile | None = None
    cert_file: ExistingFile | None = None
    key_file: ExistingFile | None = None
    client_id: Annotated[str | None, AfterValidator(_safe_client_id)] = None
    keepalive_s: Annotated[int, Field(ge=1, le=65535)] = 10

    @model_validator(mode="before")
    @classmethod
    def _tls_from_scheme(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("tls") is None:
            url = data.get("url", cls.model_fields["url"].default)
            data = {**data, "tls": isinstance(url, str) and url.lower().startswith("mqtts://")}
        return data

    @field_validator("url")
    @classmethod
    def _mqtt_url(cls, url: str) -> str:
        expected = "expected mqtt://HOST[:PORT] or mqtts://HOST[:PORT]"
        parts = urlsplit(url)
        if parts.scheme not in MQTT_DEFAULT_PORTS:
            raise ValueError(f"unsupported scheme {parts.scheme!r}; {expected}")
        if parts.username is not None or parts.password is not None:
            raise ValueError("put credentials in mqtt.username and mqtt.password, not in the url")
        try:
            port = parts.port
        except ValueError:
            raise ValueError(f"bad port; {expected}") from None
        if not parts.hostname or port == 0 or parts.path not in ("", "/") or parts.query or parts.fragment:
            raise ValueError(expected)
        return url

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        if self.password is not None and self.password_file is not None:
            raise ValueError("give password or password_file, not both")
        if (self.password is not None or self.password_file is not None) and self.username is None:
            raise ValueError("a password needs a username")
        if self.scheme == "mqtts" and not self.tls:
            raise ValueError("mqtts:// means TLS: use mqtt:// for a plain connection")
        if self.ca_file is not None and not self.tls:
            raise ValueError("ca_file is given but TLS is off")
        if (self.cert_file is None) != (self.key_file is None):
            raise ValueError("a client certificate needs both cert_file and key_file")
        if self.cert_file is not None and not self.tls:
            raise ValueError("cert_file and key_file are given but TLS is off")
        return self

    @property
    def scheme(self) -> str:
        return urlsplit(self.url).scheme

    @property
    def host(self) -> str:
        hostname = urlsplit(self.url).hostname
        if hostname is None:  # unreachable: the url was validated
            raise ConfigError(f"mqtt.url {self.url!r} has no host")
        return hostname

    @property
    def port(self) -> int:
        parts = urlsplit(self.url)
        return parts.port or MQTT_DEFAULT_PORTS[parts.scheme]

    def password_value(self) -> str | None:
        """The password (from `password`, or `password_file` read and stripped), or None."""
        if self.password is not None:
            return self.password.get_secret_value()
        if self.password_file is None:
            return None
        path = self.password_file
        try:
            text = path.read_text(encoding="utf-8").strip()
        except OSError as err:
            raise ConfigError(f"{path}: cannot read password file: {err.strerror or err}") from err
        except UnicodeDecodeError:
            raise ConfigError(f"{path}: password file is not UTF-8 text") from None
        if not text:
            raise ConfigError(f"{path}: empty password file")
        return text

    def check_tls_files(self) -> list[str]:
        """Load the TLS files as the connection will (problems, each naming its field)."""
        problems: list[str] = []
        context = ssl.create_default_context(ssl.Purpose.SERVER_AUTH)
        if self.ca_file is not None:
            try:
                context.load_verify_locations(cafile=self.ca_file)
            except (OSError, ssl.SSLError) as err:
                problems.append(f"mqtt.ca_file: {self.ca_file}: not a readable PEM CA certificate ({err})")
        if self.cert_file is not None and self.key_file is not None:
            try:
                mode = self.key_file.stat().st_mode
            except OSError as err:
                problems.append(f"mqtt.key_file: {self.key_file}: {err.strerror or err}")
                return problems
            if mode & stat.S_IROTH:
                problems.append(
                    f"mqtt.key_file: {self.key_file} is readable by every user "
                    f"(mode {stat.S_IMODE(mode):04o}); chmod 600 it"
                )
            try:
                context.load_cert_chain(self.cert_file, self.key_file)
            except (OSError, ssl.SSLError) as err:
                problems.append(
                    f"mqtt.cert_file/key_file: {self.cert_file} and {self.key_file} are not a PEM "
                    f"certificate and its private key ({err})"
                )
        return problems

    def default_client_id(self, fleet_id: str) -> str:
        """`uavsched-<fleet_id>-<16 hex digits>`, the digits derived from the password (or the
        TLS client key): stable across restarts, so the broker keeps the daemon's persistent
        session, and not to be guessed without the secret, so nobody else can connect with it
        to take that session over. With no secret at all (an anonymous broker, which admits
        anyone anyway): `uavsched-<fleet_id>`. A changed secret gives another id: pin
        `client_id` to keep the session across a credential change.
        """
        secret = self._secret_bytes()
        if secret is None:
            return f"uavsched-{fleet_id}"
        # A slow hash: the id is seen by the broker's operators and logs, the password must not
        # be recoverable from it by trying candidates quickly.
        digest = hashlib.pbkdf2_hmac("sha256", secret, f"uavsched mqtt client id/{fleet_id}".encode(), 20_000)
        return f"uavsched-{fleet_id}-{digest[:8].hex()}"

    def _secret_bytes(self) -> bytes | None:
        try:
            password = self.password_value()
        except ConfigError:
            password = None  # reported by load_config with the file's problem
        if password is not None:
            return password.encode()
        if self.key_file is not None:
            try:
                return self.key_file.read_bytes()
            except OSError:
                return None  # reported by check_tls_files
        return None


class ThresholdsConfig(_Model):
    """Safety thresholds the supervisor applies whatever the policy says."""

    battery_critical_pct: Percent = 15.0  # at or below: go to charge now
    battery_reserve_pct: Annotated[float, Field(ge=0.0, lt=100.0)] = 8.0  # kept on arrival
    command_failures_out_of_service: Annotated[int, Field(ge=1)] = 3  # refusals in a row
    command_timeouts_out_of_service: Annotated[int, Field(ge=1)] = 8  # unanswered in a row
    command_retry_backoff_s: PositiveFloat = 5.0  # first pause after an unanswered one; doubles
    heartbeat_timeout_s: PositiveFloat = 3.0
    # Readings and their age (scheduler/freshness.py), in mission seconds: older than this, a
    # vehicle is not dispatchable (and in the air with a silent battery, sent to charge).
    battery_max_age_s: PositiveFloat = 30.0
    position_max_age_s: PositiveFloat = 10.0
    # PX4's battery failsafe as the daemon assumes it when a vehicle does not answer for its
    # BAT_CRIT_THR / BAT_EMERGEN_THR parameters (PX4's defaults); read from each vehicle otherwise.
    failsafe_critical_pct: Percent = 7.0
    failsafe_emergency_pct: Percent = 5.0
    # In the air, a vehicle whose charge on arrival at its best station (estimated with this
    # margin on the energy) would be within `reach_margin_pct` of its own critical threshold
    # is sent there now, before PX4's failsafe returns it home or lands it in the field.
    reach_margin_pct: Annotated[float, Field(ge=0.0, lt=50.0)] = 2.0
    reach_energy_margin: Annotated[float, Field(ge=1.0, le=3.0)] = 1.2
    # A vehicle not seen over its task within factor × its expected leg + slack (mission s)
    # loses the task (no progress: it acknowledges everything and crawls).
    progress_timeout_factor: Annotated[float, Field(ge=1.0)] = 2.0
    progress_timeout_slack_s: Annotated[float, Field(ge=0.0)] = 60.0

    @model_validator(mode="after")
    def _ordered(self) -> Self:
        if self.failsafe_emergency_pct > self.failsafe_critical_pct:
            raise ValueError(
                f"failsafe_emergency_pct ({self.failsafe_emergency_pct}) must not exceed "
                f"failsafe_critical_pct ({self.failsafe_critical_pct})"
            )
        if self.battery_reserve_pct > self.battery_critical_pct:
            raise ValueError(
                f"battery_reserve_pct ({self.battery_reserve_pct}) must not exceed "
                f"battery_critical_pct ({self.battery_critical_pct})"
            )
        return self


# ---- environment source over a given mapping ----


class _MappingEnvSource(EnvSettingsSource):
    """`EnvSettingsSource` reading a given mapping instead of `os.environ`."""

    def __init__(self, settings_cls: type[BaseSettings], environ: Mapping[str, str]) -> None:
        self._environ = dict(environ)
        super().__init__(settings_cls)

    def _load_env_vars(self) -> Mapping[str, str | None]:
        if self.case_sensitive:
            return dict(self._environ)
        return {k.lower(): v for k, v in self._environ.items()}


class DaemonConfig(BaseSettings):
    """Everything the daemon needs: fleet, area, broker, policy, store, thresholds."""

    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX,
        env_nested_delimiter=ENV_NESTED_DELIMITER,
        extra="forbid",
        frozen=True,
        hide_input_in_errors=True,
    )

    fleet_id: Identifier
    origin: OriginConfig
    area: AreaConfig
    vehicles: Annotated[list[VehicleEntry], Field(min_length=1)]
    stations: Annotated[list[StationEntry], Field(min_length=1)]
    mqtt: Annotated[MqttConfig, Field(validate_default=True)] = MqttConfig()
    # A registry name (with options), or a checkpoint path; the default is the shipped one.
    policy: Annotated[str, Field(min_length=1)] = DEFAULT_POLICY
    store_path: Annotated[ConfigPath, Field(validate_default=True)] = Path("uavsched.db")
    time_scale: PositiveFloat = 1.0  # mission seconds per wall second
    vehicle_spec: VehicleSpec = VehicleSpec()
    thresholds: ThresholdsConfig = ThresholdsConfig()
    watchdog_s: PositiveFloat = 5.0
    # Intake limits: beyond them a submission is answered `rejected` (overloaded), never dropped.
    max_pending_submissions: Annotated[int, Field(ge=1)] = 5000  # parsed, waiting for the store
    max_open_tasks: Annotated[int, Field(ge=1)] = 5000  # accepted and not yet finished
    log_level: Annotated[LogLevel, BeforeValidator(_upper)] = "INFO"
    log_format: Literal["text", "json"] = "text"  # json: one object per line, for log shippers

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        # First wins: the environment over the init kwargs (the YAML file). No dotenv, no secrets dir.
        ctx = _CONTEXT.get()
        if ctx is not None and ctx.environ is not None:
            env_settings = _MappingEnvSource(settings_cls, ctx.environ)
        return env_settings, init_settings

    @field_validator("mqtt")
    @classmethod
    def _default_client_id(cls, mqtt: MqttConfig, info: ValidationInfo) -> MqttConfig:
        fleet_id = info.data.get("fleet_id")
        if mqtt.client_id is None and isinstance(fleet_id, str):
            return mqtt.model_copy(update={"client_id": mqtt.default_client_id(fleet_id)})
        return mqtt

    @field_validator("policy")
    @classmethod
    def _known_policy(cls, spec: str) -> str:
        problem = policy_problem(spec)
        if problem is not None:  # no "Value error, " prefix: the reason reads as the registry says it
            raise PydanticCustomError("policy", "{reason}", {"reason": problem})
        return spec

    @field_validator("vehicles")
    @classmethod
    def _unique_vehicles(cls, vehicles: list[VehicleEntry]) -> list[VehicleEntry]:
        ids: dict[str, int] = {}
        links: dict[tuple[str, int], int] = {}
        for i, v in enumerate(vehicles):
            if v.id in ids:
                raise ValueError(f"duplicate vehicle id {v.id!r} (vehicles.{ids[v.id]} and vehicles.{i})")
            ids[v.id] = i
            key = (v.url, v.system_id)
            if key in links:
                raise ValueError(
                    f"vehicles.{links[key]} and vehicles.{i} are both system {v.system_id} on {v.url}"
                )
            links[key] = i
        return vehicles

    @field_validator("stations")
    @classmethod
    def _stations_in_area(cls, stations: list[StationEntry], info: ValidationInfo) -> list[StationEntry]:
        ids: dict[str, int] = {}
        for i, s in enumerate(stations):
            if s.id in ids:
                raise ValueError(f"duplicate station id {s.id!r} (stations.{ids[s.id]} and stations.{i})")
            ids[s.id] = i
        origin, area = info.data.get("origin"), info.data.get("area")
        if isinstance(origin, OriginConfig) and isinstance(area, AreaConfig):
            geo = _geo(origin)
            for i, s in enumerate(stations):
                east, north, _ = geo.to_local(s.lat_deg, s.lon_deg)
                if not area.contains_local(east, north):
                    raise ValueError(
                        f"station {s.id!r} (stations.{i}) is {east:.0f} m east, {north:.0f} m north of the "
                        f"origin: outside the area {area.width_m:g} × {area.height_m:g} m"
                    )
        return stations

    # ---- helpers ----

    def describe_policy(self, loaded: Policy | None = None) -> str:
        """`policy`, the loaded policy's name and its checkpoints, for the start-up log."""
        return describe_policy(self.policy, loaded)

    def geo(self) -> GeoOrigin:
        return _geo(self.origin)

    def to_local(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """(east_m, north_m) of a geodetic point, from the origin."""
        east, north, _ = self.geo().to_local(lat_deg, lon_deg)
        return east, north

    def contains(self, lat_deg: float, lon_deg: float) -> bool:
        """Whether a geodetic point lies inside the area rectangle."""
        return self.area.contains_local(*self.to_local(lat_deg, lon_deg))

    def station_positions(self) -> dict[str, tuple[float, float]]:
        """Station id → (east_m, north_m), in config order."""
        return {s.id: self.to_local(s.lat_deg, s.lon_deg) for s in self.stations}

    def local_stations(self) -> list[Station]:
        """The stations as the scenario model has them (local ENU positions), for snapshots and policies."""
        return [
            Station(
                id=s.id,
                east_m=east,
                north_m=north,
                pads=s.pads,
                charge_power_w=s.charge_power_w,
                swap_time_s=s.swap_time_s,
            )
            for s in self.stations
            for east, north in (self.to_local(s.lat_deg, s.lon_deg),)
        ]


def _geo(origin: OriginConfig) -> GeoOrigin:
    return GeoOrigin(origin.lat_deg, origin.lon_deg, origin.alt_m)


# ---- loading ----


def _env_names_for(err: ValidationError, environ: Mapping[str, str]) -> list[str]:
    """The environment variables that set a failing field, a structure above it, or a part of it."""
    paths = {
        name: name[len(ENV_PREFIX) :].lower().split(ENV_NESTED_DELIMITER)
        for name in environ
        if name.upper().startswith(ENV_PREFIX)
    }
    names: list[str] = []
    for e in err.errors():
        loc = [str(p).lower() for p in e["loc"]]
        for name, path in paths.items():
            n = min(len(loc), len(path))
            if loc[:n] == path[:n] and name not in names:
                names.append(name)
    return names


def _read_yaml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"{path}: cannot read config file: {err.strerror or err}") from err
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: config file is not UTF-8 text") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        detail = " ".join(str(err).split())  # one line: YAML errors span several
        raise ConfigError(f"{path}: not valid YAML: {detail}") from err
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    # Keys like `_env_prefix` would reach BaseSettings as its own init options: no field starts with `_`.
    odd = [str(k) for k in data if not isinstance(k, str) or k.startswith("_")]
    if odd:
        raise ConfigError(f"{path}: {'; '.join(f'{k}: Extra inputs are not permitted' for k in odd)}")
    return data


def _check_secrets(config: DaemonConfig) -> list[str]:
    """Read every secret file once; vehicles sharing a link must share its signing key."""
    problems: list[str] = []
    keys: dict[str, tuple[int, bytes | None]] = {}
    for i, v in enumerate(config.vehicles):
        try:
            key = v.signing_key_bytes()
        except ConfigError as err:
            problems.append(f"vehicles.{i}.signing_key_file: {err}")
            continue
        if v.url in keys and keys[v.url][1] != key:
            problems.append(
                f"vehicles.{i}: vehicles on {v.url} must share one signing key (a link signs for all "
                f"its vehicles), but vehicles.{keys[v.url][0]} has another"
            )
        keys.setdefault(v.url, (i, key))
    try:
        config.mqtt.password_value()
    except ConfigError as err:
        problems.append(f"mqtt.password_file: {err}")
    problems += config.mqtt.check_tls_files()
    return problems


def load_config(path: Path | str | None, env: Mapping[str, str] | None = None) -> DaemonConfig:
    """Read `path` (YAML; None: nothing), apply `UAVSCHED_…` overrides from `env`
    (None: `os.environ`), validate, and read the secret files once. A `UAVSCHED_`
    variable that names no setting is an error, not silently ignored.

    Raises `ConfigError` naming the file and every failing field.
    """
    file = Path(path) if path is not None else None
    label = str(file) if file is not None else "<environment>"
    data = _read_yaml(file) if file is not None else {}
    environ = os.environ if env is None else env
    unknown = sorted(
        name
        for name in environ
        if name.upper().startswith(ENV_PREFIX)
        and name[len(ENV_PREFIX) :].lower().split(ENV_NESTED_DELIMITER)[0] not in DaemonConfig.model_fields
    )
    if unknown:  # a typo must not pass for an override that silently did nothing
        raise ConfigError(f"{label}: environment: {'; '.join(f'{n}: no such setting' for n in unknown)}")
    ctx = _LoadContext(base_dir=file.absolute().parent if file is not None else None, environ=environ)
    try:
        with _loading(ctx):
            config = DaemonConfig(**data)
    except ValidationError as err:
        message = f"{label}: {format_validation_error(err)}"
        from_env = _env_names_for(err, environ)
        if from_env:
            message += f" (set in the environment: {', '.join(from_env)})"
        raise ConfigError(message) from err
    except SettingsError as err:  # an environment value that is not the JSON a list/model needs
        match = re.search(r'field "(\w+)"', str(err))
        name = ENV_PREFIX + match.group(1).upper() if match else "a UAVSCHED_ variable"
        raise ConfigError(
            f"{label}: environment: {name} is not valid JSON (a list or a section given whole must be JSON)"
        ) from err
    problems = _check_secrets(config)
    if problems:
        raise ConfigError(f"{label}: {'; '.join(problems)}")
    return config


# ---- the policy, as the daemon reports it ----


def _checkpoint_dir(path: Path) -> Path | None:
    if path.name == MANIFEST and path.is_file():
        return path.parent
    return path if (path / MANIFEST).is_file() else None


def policy_checkpoints(spec: str) -> list[Path]:
    """The checkpoint directories `spec` loads its weights from (none for a heuristic), for the
    daemon's start-up log: a checkpoint path; a learned entry's own (`pretrained`); any option
    naming one (`micro=pretrained`, `greedy+micro:runs/x`); and, for an entry whose module has a
    `DEFAULT_CHECKPOINT` (`distilled`), that one unless a `checkpoint=` option replaces it (read
    off the module only once loading the policy imported it: nothing is imported for this)."""
    parsed = parse_spec(spec)
    if parsed.path is not None:
        return [d for d in (_checkpoint_dir(parsed.path),) if d is not None]
    if parsed.name is None:  # unreachable: a spec is a path or a name
        return []
    entry = REGISTRY[parsed.name]
    found: list[Path] = [] if entry.checkpoint is None else [entry.checkpoint]
    module = sys.modules.get(entry.module) if entry.module is not None else None
    if module is not None and "checkpoint" not in parsed.options:
        default = getattr(module, "DEFAULT_CHECKPOINT", None)
        if isinstance(default, Path):
            found.append(default)
    for value in parsed.options.values():
        directory = PRETRAINED_POLICY if value == "pretrained" else _checkpoint_dir(Path(value))
        if directory is not None and directory not in found:
            found.append(directory)
    return found


def describe_policy(spec: str, loaded: Policy | None = None) -> str:
    """What the daemon logs at start: `spec`, the loaded policy's name, the checkpoints."""
    paths = policy_checkpoints(spec)
    where = f"checkpoints: {', '.join(map(str, paths))}" if paths else "no checkpoint"
    return f"{spec!r} ({loaded.name}; {where})" if loaded is not None else f"{spec!r} ({where})"


def policy_problem(spec: str) -> str | None:
    """What is wrong with a policy spec that shows without loading it (None: nothing): a name the
    registry does not know, options that do not parse, an entry whose module or checkpoint is
    missing. Options a policy refuses, and checkpoints that do not load, show only when it is
    loaded (`load_policy`); nothing is imported or read here beyond finding the module."""
    try:
        parsed = parse_spec(spec)
    except (UnknownPolicyError, PolicyLoadError) as err:
        return str(err)
    if parsed.name is None or is_available(parsed.name):
        return None
    entry = REGISTRY[parsed.name]
    if entry.checkpoint is not None:
        return f"policy {parsed.name!r} is not available: no checkpoint at {entry.checkpoint}; {entry.hint}"
    return f"policy {parsed.name!r} is not available: {entry.module} is not installed"


def load_policy(
    config: DaemonConfig, path: Path | str | None, env: Mapping[str, str] | None = None
) -> Policy:
    """`config.policy` loaded, as `load_config` loaded `config` from `path` and `env`: a policy that
    does not load raises `ConfigError` naming the file, the field and the reason (and
    `UAVSCHED_POLICY` when the environment set it), as every other bad setting does."""
    try:
        return load_policy_spec(config.policy)
    except (UnknownPolicyError, PolicyLoadError, OSError) as err:
        label = str(path) if path is not None else "<environment>"
        environ = os.environ if env is None else env
        from_env = [n for n in environ if n.upper() == f"{ENV_PREFIX}POLICY"]
        note = f" (set in the environment: {from_env[0]})" if from_env else ""
        raise ConfigError(f"{label}: policy: {err}{note}") from err
