"""The shared planning pieces (policies/planning), the micro level's leg-start speed
(policies.micro.with_micro_speed), and the rule that no module reads another package's
private names."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import pytest

from mock_vehicle.scenarios.model import VehicleSpec
from policies.interface import (
    Charge,
    FleetArrays,
    FleetSnapshot,
    Hold,
    Serve,
    SpeedLevel,
    StationView,
    TaskView,
    VehicleStatus,
    VehicleView,
)
from policies.micro import LegOutcome, MicroAction, MicroContext, with_micro_speed
from policies.planning.idle import charge_target, idle_action
from policies.planning.margins import GreedyConfig
from policies.planning.slack import cruise_delay_s, flies_fast

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mavlink_bridge", "mock_vehicle", "policies", "scheduler", "experiments", "uavsched_testing")


def test_cruise_delay_is_the_leg_difference_times_the_margin() -> None:
    assert cruise_delay_s(130.0, 100.0, 1.1) == pytest.approx(33.0)


@pytest.mark.parametrize(
    ("slack_s", "delay_s", "fast"),
    [(100.0, 30.0, False), (100.0, 50.0, True), (59.0, 0.0, True), (1e6, math.inf, True)],
)
def test_the_slack_rule_flies_fast_when_the_slack_left_is_short(
    slack_s: float, delay_s: float, fast: bool
) -> None:
    # 60 s wanted in hand at the close: 100 − 30 leaves 70 (cruise), 100 − 50 leaves 50 (fast);
    # a leg cruise cannot fly at all (an infinite delay) is flown fast.
    assert flies_fast(slack_s, delay_s, 60.0) is fast


def _snapshot(
    vehicle: VehicleView, tasks: tuple[TaskView, ...], stations: tuple[StationView, ...]
) -> FleetSnapshot:
    return FleetSnapshot(
        time_s=0.0,
        fleet=FleetArrays.from_views([vehicle]),
        tasks=tasks,
        stations=stations,
        spec=VehicleSpec(),
    )


def _vehicle(east: float, soc: float, station_id: str | None = None, alt_m: float = 0.0) -> VehicleView:
    return VehicleView(
        "a", east, 0.0, alt_m=alt_m, soc=soc, state_of_health=1.0, usable_capacity_wh=60.0,
        status=VehicleStatus.LANDED if alt_m <= 0.0 else VehicleStatus.HOLDING, free=True,
        station_id=station_id,
    )  # fmt: skip


class _Always:
    """A micro hook that always answers `action` and records the contexts it was asked."""

    def __init__(self, action: MicroAction) -> None:
        self.action = action
        self.asked: list[MicroContext] = []

    def choose(self, ctx: MicroContext) -> MicroAction:
        self.asked.append(ctx)
        return self.action

    def leg_ended(self, vehicle: int, time_s: float, outcome: LegOutcome) -> None:
        return None


def test_with_micro_speed_sets_a_serves_speed_from_the_micro_level() -> None:
    task = TaskView("t", 2000.0, 0.0, 0.0, 3000.0, 60.0, 1)
    snap = _snapshot(_vehicle(0.0, 0.9), (task,), ())
    hook = _Always(MicroAction.FAST)
    assert with_micro_speed(hook, snap, "a", Serve("t", SpeedLevel.CRUISE)) == Serve("t", SpeedLevel.FAST)
    assert hook.asked[0].remaining_m == pytest.approx(2000.0)
    assert hook.asked[0].deadline_s == 3000.0
    assert with_micro_speed(_Always(MicroAction.ECO), snap, "a", Serve("t")) == Serve("t", SpeedLevel.ECO)


def test_with_micro_speed_leaves_other_actions_and_a_leg_already_flown() -> None:
    here = TaskView("t", 0.5, 0.0, 0.0, 3000.0, 60.0, 1)
    snap = _snapshot(_vehicle(0.0, 0.9), (here,), ())
    hook = _Always(MicroAction.FAST)
    charge = Charge("s", 0.85)
    assert with_micro_speed(hook, snap, "a", charge) is charge
    assert with_micro_speed(hook, snap, "a", Hold()) == Hold()
    assert with_micro_speed(hook, snap, "a", Serve("t")) == Serve("t")  # under a metre to go
    assert hook.asked == []


def test_idle_rule_tops_up_at_a_free_pad_and_holds_when_charged() -> None:
    pad = StationView("s", 0.0, 0.0, 1, 0, 0, 400.0, None, 0.8)
    cfg = GreedyConfig()
    low = _snapshot(_vehicle(0.0, 0.5, station_id="s"), (), (pad,))
    assert idle_action(low, low.vehicle("a"), False, {}, cfg) == Charge("s", cfg.charge_target_soc)
    # The one pad already claimed this epoch: no top-up.
    assert idle_action(low, low.vehicle("a"), False, {"s": 1}, cfg) == Hold()
    full = _snapshot(_vehicle(0.0, 0.95, station_id="s"), (), (pad,))
    assert idle_action(full, full.vehicle("a"), True, {}, cfg) == Hold()
    assert charge_target(pad, cfg) == cfg.charge_target_soc


def test_idle_rule_lands_an_airborne_vehicle_at_the_reachable_station() -> None:
    near, far = (
        StationView("near", 500.0, 0.0, 1, 0, 0, 400.0, None, 0.8),
        StationView("far", 9000.0, 0.0, 1, 0, 0, 400.0, None, 0.8),
    )
    snap = _snapshot(_vehicle(0.0, 0.6, alt_m=30.0), (), (far, near))
    assert idle_action(snap, snap.vehicle("a"), False, {}, GreedyConfig()) == Charge("near", 0.85)


def _private_imports(path: Path, root: Path = ROOT) -> list[str]:
    """`from PKG.x import _name` in `path` where PKG.x lies outside the file's own package."""
    parts = path.relative_to(root).with_suffix("").parts
    own = ".".join(parts[:-1])
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module.split(".")[0] not in PACKAGES:
                continue
            source_package = node.module.rsplit(".", 1)[0] if "." in node.module else node.module
            for alias in node.names:
                private = alias.name.startswith("_") and not alias.name.startswith("__")
                if private and source_package != own and node.module != own:
                    found.append(f"{path.relative_to(root)}:{node.lineno}: {node.module}.{alias.name}")
    return found


def test_no_module_imports_another_packages_private_names() -> None:
    files = [p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")]
    assert len(files) > 100  # the scan saw the code
    assert [hit for p in files for hit in _private_imports(p)] == []


def test_the_private_import_scan_finds_one(tmp_path: Path) -> None:
    # The scan itself: a private name taken from another package is reported, one from the
    # file's own package is not.
    probe = tmp_path / "policies" / "distill" / "probe.py"
    probe.parent.mkdir(parents=True)
    probe.write_text(
        "from policies.planning.routing import _assemble\nfrom policies.distill.epoch import _gather\n",
        encoding="utf-8",
    )
    assert _private_imports(probe, tmp_path) == [
        "policies/distill/probe.py:1: policies.planning.routing._assemble"
    ]
