"""The E-VRPTW benchmark shipped in experiments/data/evrptw: the instance set and its
best-known solutions, the distance an episode is measured by, and the profile's jobs run
through a sweep into a report."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import pytest

from experiments.episode_cache import EpisodeCache
from experiments.evrptw_bench import (
    DATA_DIR,
    EvrptwJob,
    EvrptwTable,
    best_known,
    instance_path,
    play_instance,
    size_class,
    small_instances,
)
from experiments.profiles import PROFILES, Profile
from experiments.runner import run_profile
from mock_vehicle.scenarios import import_evrptw, parse_evrptw, read_evrptw

PARAMS = """Q Vehicle fuel tank capacity /500.0/
C Vehicle load capacity /100.0/
r fuel consumption rate /1.0/
g inverse refueling rate /1.0/
v average Velocity /1.0/"""


def test_the_shipped_set_is_schneiders_with_a_best_known_solution_for_each() -> None:
    files = {p.stem for p in DATA_DIR.glob("*.txt")}
    assert files == set(best_known())
    sizes = Counter(size_class(name) for name in files)
    assert sizes == {"5": 12, "10": 12, "15": 12, "100": 56}
    assert len(small_instances()) == 36
    for name in files:
        instance = read_evrptw(instance_path(name))
        assert len(instance.customers) == int(size_class(name))
        bks = best_known()[name]
        assert bks.vehicles >= 1
        assert bks.distance > 0.0
        assert bks.reference
        assert bks.read_from


def test_an_unknown_instance_is_refused_with_the_names_that_exist() -> None:
    with pytest.raises(ValueError, match="no shipped E-VRPTW instance 'c999C5'.*c101C5"):
        EvrptwJob("greedy", "c999C5", "zero")


def test_the_distance_is_the_track_flown_and_the_way_home_in_instance_units() -> None:
    # One customer 10 units east of the depot: out and home is 20 units, whatever the scale.
    text = f"""StringID Type x y demand ReadyTime DueDate ServiceTime
D0 d 0.0 0.0 0.0 0.0 1000.0 0.0
S0 f 0.0 0.0 0.0 0.0 1000.0 0.0
C1 c 10.0 0.0 10.0 0.0 900.0 10.0

{PARAMS}
"""
    played = play_instance(parse_evrptw(text), "greedy", "zero", 1, 0)
    assert played.metrics.tasks_completed == 1
    assert played.vehicles_used == 1
    assert played.home_units == pytest.approx(10.0, abs=1e-6)
    assert played.distance_units == pytest.approx(20.0, abs=1e-6)


def test_an_evrptw_sweep_plays_each_job_once_and_reports_served_and_distance(tmp_path: Path) -> None:
    table = EvrptwTable("evrptw-test", "E-VRPTW test", ("greedy",), ("c101C5",))
    profile = Profile("evrptw-test", "one instance", (table,))
    first = run_profile(profile, tmp_path, workers=1)
    assert (first.played, first.failed) == (2, [])
    for release in ("zero", "ready"):
        job = EvrptwJob("greedy", "c101C5", release)
        payload = EpisodeCache(tmp_path / "episodes").find(job)
        assert payload is not None
        assert payload["job"] == job.key
        assert payload["n"] == best_known()["c101C5"].vehicles
        assert payload["metrics"]["tasks_total"] == 5
        assert math.isfinite(payload["distance_units"])
        assert payload["distance_units"] > 0.0
        assert "import-evrptw" in payload["command"]
        assert f"--release {release}" in payload["command"]
    again = run_profile(profile, tmp_path, workers=1)
    assert (again.played, again.skipped) == (0, 2)
    report = (tmp_path / "README.md").read_text()
    static = EpisodeCache(tmp_path / "episodes").find(EvrptwJob("greedy", "c101C5", "zero"))
    assert static is not None
    served = static["metrics"]["tasks_completed"]
    assert f"| c101C5 | zero | 2 / 257.75 | {served}/5" in report
    assert (tmp_path / "evrptw-test.png").is_file()


def test_the_evrptw_profile_plays_every_small_instance_static_and_dynamic() -> None:
    profile = PROFILES["evrptw"]
    jobs = profile.jobs(Path("unused"))
    small = {j.instance for j in jobs if isinstance(j, EvrptwJob) and size_class(j.instance) != "100"}
    assert small == set(small_instances())
    assert {j.release for j in jobs if isinstance(j, EvrptwJob)} == {"zero", "ready"}


def test_the_feature_shift_script_records_the_offered_candidates() -> None:
    from experiments.distilled_shift import NAMES, candidate_features
    from policies.distill.candidates import N_FEATURES

    job = EvrptwJob("greedy", "rc108C15", "zero")
    seen = candidate_features(import_evrptw(instance_path(job.instance), n_vehicles=job.n, release="zero"), 2)
    assert seen.shape[1] == N_FEATURES == len(NAMES)
    assert len(seen) > 0
    assert (seen[:, 0] == 0.0).all()  # task candidates only, not the "no task" entries
