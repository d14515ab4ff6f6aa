"""The mock vehicles a daemon's fleet file names (`uavsched mock --config fleet.yaml`).

One file for both sides: the daemon (`uavsched run --config`) listens where the file says, and
the mock starts exactly the file's vehicles — their ids, system ids, the ports they send to (one
each, or one shared, as the `url`s say), their signing keys, the file's stations and area, its
`vehicle_spec`, and its `time_scale` as the mock's speed-up — so the two agree without matching
ports by hand.

The file has no home per vehicle (PX4 takes its home where it is armed): vehicle i starts
landed, fully charged, at station i modulo the number of stations, in the file's order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from urllib.parse import urlsplit

from mock_vehicle.px4.fleet import VehicleLink
from mock_vehicle.scenarios.model import Area, Fleet, Origin, Scenario, Station, VehicleConfig
from scheduler.config import ConfigError, DaemonConfig

# The mock sends first; a daemon link that listens (udpin://, and udp:// as the bridge reads it)
# is the only kind it can reach without being told another address.
_LISTENING_SCHEMES = ("udpin", "udp")
# The scenario the mock flies has no tasks; its horizon is never reached by the mock itself.
_HORIZON_S = 86_400.0


@dataclass(frozen=True)
class FileFleet:
    """What `MockFleet` needs to fly a fleet file: the world (as a scenario without tasks), one
    link per vehicle in the file's order, and the speed-up (the file's `time_scale`)."""

    scenario: Scenario
    links: tuple[VehicleLink, ...]
    speedup: float


def fleet_from_config(config: DaemonConfig) -> FileFleet:
    """The mock fleet of a loaded fleet file; `ConfigError` naming the vehicle whose link the
    mock cannot serve (only links the daemon listens on: `udpin://HOST:PORT`)."""
    stations = _stations(config)
    vehicles: list[VehicleConfig] = []
    links: list[VehicleLink] = []
    for i, entry in enumerate(config.vehicles):
        parts = urlsplit(entry.url)
        if parts.scheme not in _LISTENING_SCHEMES or parts.hostname is None or parts.port is None:
            raise ConfigError(
                f"vehicles.{i} ({entry.id}): url {entry.url!r}: `uavsched mock --config` serves links "
                "the daemon listens on (udpin://HOST:PORT); for udpout://, tcp:// or serial:// start "
                "the mock with --gcs instead"
            )
        home = stations[i % len(stations)]
        vehicles.append(
            VehicleConfig(
                id=entry.id,
                east_m=home.east_m,
                north_m=home.north_m,
                state_of_health=entry.state_of_health,
            )
        )
        links.append(VehicleLink(entry.system_id, (parts.hostname, parts.port), entry.signing_key_bytes()))
    scenario = Scenario(
        name=f"fleet {config.fleet_id}",
        description="the vehicles and stations of a daemon's fleet file",
        origin=Origin(**config.origin.model_dump()),
        area=Area(**config.area.model_dump()),
        fleet=Fleet(spec=config.vehicle_spec, vehicles=vehicles),
        stations=stations,
        tasks=[],
        horizon_s=_HORIZON_S,
    )
    return FileFleet(scenario, tuple(links), config.time_scale)


def _stations(config: DaemonConfig) -> list[Station]:
    """The file's stations as the mock's world has them, the charger's taper knee included."""
    stations = []
    for entry, local in zip(config.stations, config.local_stations(), strict=True):
        # The file allows 1.0 (no taper); the world's charger model wants a knee below full.
        knee = entry.cv_knee_soc if entry.cv_knee_soc < 1.0 else math.nextafter(1.0, 0.0)
        stations.append(local.model_copy(update={"cv_knee_soc": knee}))
    return stations
