"""The daemon flies the shipped policy unless its config names another, and says which at start."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import pytest

from policies.distill.policy import DEFAULT_CHECKPOINT as DISTILLED_CHECKPOINT
from policies.distill.policy import DistilledPolicy
from policies.greedy import GreedyPolicy
from policies.registry import DEFAULT_POLICY, PRETRAINED_POLICY
from scheduler.config import DaemonConfig
from scheduler.daemon import Daemon


def config(tmp_path: Path, **changes: Any) -> DaemonConfig:
    data: dict[str, Any] = {
        "fleet_id": "demo",
        "origin": {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0},
        "area": {"width_m": 2000.0, "height_m": 1500.0},
        "vehicles": [{"id": "v1", "url": "udpin://127.0.0.1:9"}],
        "stations": [{"id": "s1", "lat_deg": 47.40, "lon_deg": 8.55}],
        "mqtt": {"url": "mqtt://127.0.0.1:9"},
        "store_path": str(tmp_path / "store.db"),
        **changes,
    }
    return DaemonConfig.model_validate(data)


def start_log(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == "scheduler.daemon" and "policy" in r.message]


def test_a_config_without_a_policy_flies_the_shipped_one_and_logs_its_checkpoints(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    cfg = config(tmp_path)  # no `policy`
    assert cfg.policy == DEFAULT_POLICY
    caplog.set_level(logging.INFO, logger="scheduler.daemon")
    daemon = Daemon(cfg)  # not started: what it loaded is all this test needs
    try:
        assert isinstance(daemon.policy, DistilledPolicy)
        assert daemon.policy.micro is not None  # micro=pretrained: the legs flown by the micro level
    finally:
        daemon.store.close()
    assert start_log(caplog) == [
        f"policy {DEFAULT_POLICY!r} (distilled; checkpoints: {DISTILLED_CHECKPOINT}, {PRETRAINED_POLICY})"
    ]


def test_a_heuristic_is_logged_without_a_checkpoint(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="scheduler.daemon")
    daemon = Daemon(config(tmp_path, policy="greedy"))
    try:
        assert isinstance(daemon.policy, GreedyPolicy)
    finally:
        daemon.store.close()
    assert start_log(caplog) == ["policy 'greedy' (greedy; no checkpoint)"]
