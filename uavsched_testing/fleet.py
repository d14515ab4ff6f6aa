"""Mock PX4 fleets for tests: started on loopback, sending to a UDP port the daemon listens on.

async with start_fleet(3, "baseline", seed=0, speedup=20.0) as fleet:
    fleet.mavlink_url          # udpin://127.0.0.1:<port>: what the daemon's vehicles connect to
    fleet.vehicles[0].soc      # the MockVehicles themselves, to poke and to check
    task = fleet.task("t1", east_m=2300.0, north_m=2000.0, deadline_in_s=1800.0)
"""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator, Mapping
from dataclasses import dataclass
from typing import Final

from mock_vehicle.geo import GeoOrigin
from mock_vehicle.px4.faults import FaultConfig
from mock_vehicle.px4.fleet import MockFleet
from mock_vehicle.px4.vehicle import MockVehicle
from mock_vehicle.scenarios import Scenario, Station, generate
from scheduler.mqtt_api import TaskSubmit
from uavsched_testing.brokers import LOOPBACK, free_udp_port
from uavsched_testing.defaults import DEFAULT_FLEET_SIZE, DEFAULT_SCENARIO, DEFAULT_SPEEDUP

DEFAULT_ALT_M: Final = 30.0

Faults = FaultConfig | Mapping[int, FaultConfig]
"""One fault set for every vehicle, or a mapping from system id to a fault set."""


def vehicle_id(mock: MockVehicle) -> str:
    """The id a daemon config gives this vehicle: its scenario name, made a valid identifier
    (a fleet larger than its scenario names the extra vehicles `uav0#3`; ids allow no `#`)."""
    return mock.setup.name.replace("#", "-")


@dataclass(frozen=True, eq=False)
class FleetHandle:
    """A started `MockFleet` and where it sends: `gcs_port` on `host`, at `speedup`."""

    mock: MockFleet
    gcs_port: int
    speedup: float
    host: str = LOOPBACK

    @property
    def scenario(self) -> Scenario:
        return self.mock.scenario

    @property
    def vehicles(self) -> list[MockVehicle]:
        return self.mock.vehicles

    @property
    def mavlink_url(self) -> str:
        """The URL a daemon (or any GCS) listens on to hear this fleet."""
        return f"udpin://{self.host}:{self.gcs_port}"

    @property
    def geo(self) -> GeoOrigin:
        o = self.scenario.origin
        return GeoOrigin(o.lat_deg, o.lon_deg, o.alt_m)

    @property
    def depot(self) -> Station:
        """The scenario's first station (where the built-in scenarios start every vehicle)."""
        return self.scenario.stations[0]

    @property
    def vehicle_ids(self) -> list[str]:
        return [vehicle_id(v) for v in self.vehicles]

    def by_sysid(self, sysid: int) -> MockVehicle:
        return self.mock.by_sysid(sysid)

    def vehicle(self, vehicle_id_: str) -> MockVehicle:
        """The mock vehicle the daemon knows as `vehicle_id_` (as in task statuses' `vehicle`)."""
        for v in self.vehicles:
            if vehicle_id(v) == vehicle_id_:
                return v
        raise KeyError(vehicle_id_)

    def to_geodetic(self, east_m: float, north_m: float) -> tuple[float, float]:
        """(lat_deg, lon_deg) of a point given in the scenario's local metres."""
        lat, lon, _ = self.geo.to_geodetic(east_m, north_m)
        return lat, lon

    def task(
        self,
        task_id: str,
        east_m: float,
        north_m: float,
        *,
        deadline_in_s: float,
        service_s: float = 0.0,
        alt: float = DEFAULT_ALT_M,
        priority: int = 1,
    ) -> TaskSubmit:
        """A task at a point in the scenario's local metres (east, north of the area's corner)."""
        lat, lon = self.to_geodetic(east_m, north_m)
        return TaskSubmit(
            id=task_id,
            lat=lat,
            lon=lon,
            alt=alt,
            deadline_in_s=deadline_in_s,
            service_s=service_s,
            priority=priority,
        )

    def scenario_task(
        self, index: int, *, deadline_in_s: float | None = None, alt: float = DEFAULT_ALT_M
    ) -> TaskSubmit:
        """The scenario's `index`-th task; its deadline, by default, as long after submission as
        the scenario has it after its release."""
        t = self.scenario.tasks[index]
        window = t.deadline_s - t.release_s if deadline_in_s is None else deadline_in_s
        return self.task(t.id, t.east_m, t.north_m, deadline_in_s=window, service_s=t.service_s, alt=alt)


@contextlib.asynccontextmanager
async def start_fleet(
    n: int | None = None,
    scenario: str | Scenario = DEFAULT_SCENARIO,
    *,
    seed: int = 0,
    speedup: float = DEFAULT_SPEEDUP,
    faults: Faults | None = None,
    signing_key: bytes | None = None,
    base_sysid: int = 1,
    gcs_port: int | None = None,
    host: str = LOOPBACK,
) -> AsyncIterator[FleetHandle]:
    """`n` mock vehicles placed as `scenario` says, sending MAVLink to `host:gcs_port`.

    `scenario` is a built-in name (generated with `n` vehicles and `seed`; `n` defaults to 3)
    or a `Scenario` (`n` defaults to its fleet). `seed` also seeds the vehicles' wind gusts.
    `gcs_port` None picks a free UDP port; give another fleet's `gcs_port` to put two fleets
    on one link. The vehicles stop (sockets closed, tasks ended) when the block ends.
    """
    if isinstance(scenario, str):
        scenario = generate(scenario, DEFAULT_FLEET_SIZE if n is None else n, seed)
    port = free_udp_port(host) if gcs_port is None else gcs_port
    mock = MockFleet(
        scenario,
        (host, port),
        count=n,
        speedup=speedup,
        base_sysid=base_sysid,
        seed=seed,
        signing_key=signing_key,
        faults=faults,
        local_host=host,
    )
    await mock.start()
    try:
        yield FleetHandle(mock, port, speedup, host)
    finally:
        await mock.stop()
