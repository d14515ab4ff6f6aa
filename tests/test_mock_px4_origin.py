"""The built-in scenarios put their depot, where every vehicle starts, on PX4 SITL's default home."""

from __future__ import annotations

import pytest

from mock_vehicle.geo import GeoOrigin
from mock_vehicle.scenarios import builtin_scenario_names, generate

SITL_HOME = (47.397742, 8.545594, 488.0)  # PX4_HOME_LAT / LON / ALT of PX4 SITL


@pytest.mark.parametrize("name", builtin_scenario_names())
@pytest.mark.parametrize(("n", "seed"), [(1, 0), (10, 3), (50, 7)])
def test_the_depot_and_every_vehicle_start_on_sitl_home(name: str, n: int, seed: int) -> None:
    scenario = generate(name, n, seed)
    o = scenario.origin
    geo = GeoOrigin(o.lat_deg, o.lon_deg, o.alt_m)
    depot = scenario.stations[0]
    lat, lon, alt = geo.to_geodetic(depot.east_m, depot.north_m)
    assert (lat, lon, alt) == pytest.approx(SITL_HOME, abs=1e-8)  # about a millimetre
    assert {(v.east_m, v.north_m) for v in scenario.fleet.vehicles} == {(depot.east_m, depot.north_m)}
    # The local frame is unchanged: the area still starts at (0, 0) and holds every task.
    assert all(scenario.area.contains(t.east_m, t.north_m) for t in scenario.tasks)
