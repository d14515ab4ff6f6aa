"""Many mock vehicles in one process, placed as a scenario says, sharing its stations."""

from __future__ import annotations

import asyncio
import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from mavlink_bridge.codec import SigningConfig
from mavlink_bridge.transport import Address
from mock_vehicle.geo import GeoOrigin
from mock_vehicle.px4.faults import FaultConfig
from mock_vehicle.px4.flight_record import FlightRecord
from mock_vehicle.px4.stations import StationRegistry
from mock_vehicle.px4.streams import StreamMode
from mock_vehicle.px4.vehicle import EventSink, MockVehicle, VehicleSetup
from mock_vehicle.scenarios.model import Scenario


def load_signing_key(path: str | Path) -> bytes:
    """A 32-byte MAVLink signing key from a file: 32 raw bytes, 64 hex digits, or a
    passphrase (hashed with SHA-256, as MAVProxy's `signing setup` does)."""
    raw = Path(path).read_bytes()
    if len(raw) == 32:
        return raw
    text = raw.decode("utf-8", errors="strict").strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    if not text:
        raise ValueError(f"{path}: empty signing key file")
    return hashlib.sha256(text.encode()).digest()


@dataclass(frozen=True)
class VehicleLink:
    """How one vehicle of a `MockFleet` is reached, when a fleet file says it (`links=`): its
    system id, where it sends first, and its MAVLink 2 signing key (None: unsigned)."""

    system_id: int
    gcs: Address
    signing_key: bytes | None = None


class MockFleet:
    """`count` vehicles (system ids base_sysid…), vehicle i placed like the scenario's i-th
    (wrapping around when there are more vehicles than the scenario has).

    All vehicles send to `gcs`, or with `port_per_vehicle` vehicle i to gcs port + i, as PX4
    SITL instance i talks to 14540 + i (one client per vehicle, e.g. one mavsdk_server each).
    `stream_mode` is the PX4 MAVLink mode of every vehicle's link (streams.py).

    `links` (one per scenario vehicle, in order) gives each vehicle its own system id, address
    and signing key instead, as a daemon's fleet file names them (`uavsched mock --config`);
    `count`, `base_sysid`, `port_per_vehicle` and `signing_key` are then not used."""

    def __init__(
        self,
        scenario: Scenario,
        gcs: Address,
        *,
        count: int | None = None,
        speedup: float = 1.0,
        base_sysid: int = 1,
        seed: int = 0,
        signing_key: bytes | None = None,
        faults: FaultConfig | Mapping[int, FaultConfig] | None = None,
        physics_dt_s: float = 0.1,
        on_event: EventSink | None = None,
        local_host: str = "127.0.0.1",
        port_per_vehicle: bool = False,
        stream_mode: StreamMode = StreamMode.NORMAL,
        links: Sequence[VehicleLink] | None = None,
    ) -> None:
        if links is not None and len(links) != scenario.n_vehicles:
            raise ValueError(f"{len(links)} links for the scenario's {scenario.n_vehicles} vehicles")
        n = scenario.n_vehicles if count is None or links is not None else count
        if n < 1:
            raise ValueError("a fleet needs at least one vehicle")
        if port_per_vehicle and gcs[1] + n - 1 > 65535:
            raise ValueError(f"--port-per-vehicle: ports {gcs[1]}…{gcs[1] + n - 1} do not fit below 65536")
        if links is None and not (base_sysid >= 1 and base_sysid + n - 1 <= 254):
            raise ValueError(f"system ids {base_sysid}…{base_sysid + n - 1} do not fit in 1–254")
        self.scenario = scenario
        self.stations = StationRegistry(scenario.stations)
        origin = GeoOrigin(scenario.origin.lat_deg, scenario.origin.lon_deg, scenario.origin.alt_m)
        signing = SigningConfig(signing_key) if signing_key is not None else None
        self.vehicles: list[MockVehicle] = []
        for i in range(n):
            cfg = scenario.fleet.vehicles[i % scenario.n_vehicles]
            link = links[i] if links is not None else None
            sysid = link.system_id if link is not None else base_sysid + i
            fault = (
                faults.get(sysid, FaultConfig()) if isinstance(faults, Mapping) else (faults or FaultConfig())
            )
            setup = VehicleSetup(
                system_id=sysid,
                name=cfg.id if i < scenario.n_vehicles else f"{cfg.id}#{i}",
                spec=scenario.fleet.spec,
                origin=origin,
                start_east_m=cfg.east_m,
                start_north_m=cfg.north_m,
                soc=cfg.soc,
                state_of_health=cfg.state_of_health,
                wind=scenario.wind,
                speedup=speedup,
                physics_dt_s=physics_dt_s,
                seed=seed,
                faults=fault,
                signing=_signing(link, signing),
                gcs=link.gcs if link is not None else (gcs[0], gcs[1] + i) if port_per_vehicle else gcs,
                local=(local_host, 0),
                stream_mode=stream_mode,
            )
            self.vehicles.append(MockVehicle(setup, self.stations, on_event))

    async def start(self) -> None:
        await asyncio.gather(*(v.start() for v in self.vehicles))

    async def stop(self) -> None:
        await asyncio.gather(*(v.stop() for v in self.vehicles))

    async def __aenter__(self) -> MockFleet:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    def records(self) -> dict[int, FlightRecord]:
        """Each vehicle's flight record (what it actually flew), by system id; readable from
        any thread, and after the fleet has stopped."""
        return {v.sysid: v.record for v in self.vehicles}

    def stranded(self) -> list[int]:
        """System ids of the vehicles down away from every station below their arming floor
        (`FlightRecord.stranded`)."""
        return [v.sysid for v in self.vehicles if v.record.stranded]

    def by_sysid(self, sysid: int) -> MockVehicle:
        for v in self.vehicles:
            if v.sysid == sysid:
                return v
        raise KeyError(sysid)


def _signing(link: VehicleLink | None, shared: SigningConfig | None) -> SigningConfig | None:
    if link is None:
        return shared
    return SigningConfig(link.signing_key) if link.signing_key is not None else None
