"""The E-VRPTW-like training family (mock_vehicle/scenarios/evrptw_like.py): instances drawn
from a seed, in the benchmark's own format, whose planted routes serve every customer."""

from __future__ import annotations

import pytest

from mock_vehicle.scenarios import generate
from mock_vehicle.scenarios.evrptw_like import (
    FAMILY_NAME,
    FLEETS,
    family_fleet,
    generate_evrptw_like,
    random_instance,
)
from mock_vehicle.scenarios.evrptw_routes import check_route
from policies.distill.dagger import DaggerConfig

SEEDS = range(40)


def test_a_seed_draws_the_same_instance_and_other_seeds_draw_others() -> None:
    assert random_instance(5, 7) == random_instance(5, 7)
    assert random_instance(5, 7).instance != random_instance(5, 8).instance
    assert generate_evrptw_like(5, 7) == generate_evrptw_like(5, 7)


@pytest.mark.parametrize("seed", SEEDS)
def test_the_planted_routes_are_feasible_in_the_instance_and_serve_every_customer(seed: int) -> None:
    """The fleet can serve every customer: each planted route passes the format's own rules
    (windows, battery with full recharges at stations, load C, home by the depot's DueDate),
    and together they visit each customer once."""
    n = family_fleet(seed)
    drawn = random_instance(n, seed)
    assert len(drawn.routes) == n
    served: list[str] = []
    for route in drawn.routes:
        check = check_route(drawn.instance, route)
        assert check.feasible, f"seed {seed}: {route}: {check.reason}"
        served += list(check.service_start)
    assert sorted(served) == sorted(c.id for c in drawn.instance.customers)
    assert 1 <= len(served) <= 100


def test_the_family_spans_layouts_horizons_releases_and_fleets() -> None:
    draws = [random_instance(family_fleet(s), s).draw for s in range(60)]
    assert {d.layout for d in draws} == {"c", "r", "rc"}
    assert {d.horizon for d in draws} == {"short", "long"}
    assert {d.release for d in draws} == {"zero", "ready"}
    assert {family_fleet(s) for s in range(200)} == set(FLEETS)


@pytest.mark.parametrize("release", ["zero", "ready"])
def test_the_scenario_is_the_instance_imported_landed_with_the_given_fleet(release: str) -> None:
    scenario = generate_evrptw_like(3, 11, release=release)  # type: ignore[arg-type]
    drawn = random_instance(3, 11, release=release)  # type: ignore[arg-type]
    assert scenario.name == FAMILY_NAME
    assert scenario.seed == 11
    assert len(scenario.fleet.vehicles) == 3
    assert len(scenario.tasks) == len(drawn.instance.customers)
    assert {t.service_mode for t in scenario.tasks} == {"landed"}
    released_late = any(t.release_s > 0.0 for t in scenario.tasks)
    assert released_late is (release == "ready")


def test_generate_plays_the_family_and_dagger_refuses_unknown_scenarios() -> None:
    assert generate(FAMILY_NAME, 4, 5) == generate_evrptw_like(4, 5)
    assert generate("temporal", 4, 5).name == "temporal"
    with pytest.raises(ValueError, match="unknown"):
        DaggerConfig(scenarios=("temporal", "evrptw_unlike"))


def test_a_bad_fleet_is_refused() -> None:
    with pytest.raises(ValueError, match="n_vehicles"):
        random_instance(0, 1)
