"""Checkpoints: a short training run saved and loaded back (no pickle), refusals with
their reasons, and resuming training in the same directory."""

from __future__ import annotations

import csv
import json
import pickle
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from mock_vehicle.scenarios import generate
from policies import registry
from policies.ahsmdp.checkpoint import MANIFEST, TRAIN_STATE, WEIGHTS, load_manifest
from policies.ahsmdp.config import TrainConfig
from policies.ahsmdp.policy import AhSmdpPolicy
from policies.ahsmdp.train import CSV_FIELDS, EpisodeLog, Trainer, TrainingError
from policies.envs.smdp import Alignment, EnvConfig
from policies.errors import PolicyLoadError
from policies.observation import OBS_SPEC_VERSION, FeatureConfig, featurize
from policies.registry import UnknownPolicyError
from policies.sim.event_sim import EventSimulator

TINY = TrainConfig(
    env=EnvConfig(scenario="baseline", n=2, features=FeatureConfig(k_tasks=4, m_stations=2, id_width=4)),
    episodes=3,
    batch_episodes=2,
    buffer_episodes=8,
    hidden_dim=8,
    mixer_embed_dim=4,
    micro_hidden_dim=8,
    micro_batch=16,
    micro_updates_per_episode=2,
    checkpoint_every=50,
    seed=0,
)


def _csv_rows(directory: Path) -> list[dict[str, str]]:
    with (directory / "metrics.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    return rows


def _state(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Trainer]:
    out = tmp_path_factory.mktemp("ckpt") / "run"
    trainer = Trainer(TINY, out, command="pytest")
    logs = trainer.train()
    assert [e.episode for e in logs] == [0, 1, 2]
    return out, trainer


@pytest.fixture
def copy_of(trained: tuple[Path, Trainer], tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(trained[0], dst)
    return dst


# ---------------------------------------------------------------- save / load


def test_training_writes_a_checkpoint(trained: tuple[Path, Trainer]) -> None:
    out, _ = trained
    for name in (MANIFEST, WEIGHTS, TRAIN_STATE, "metrics.csv"):
        assert (out / name).is_file(), name
    manifest = load_manifest(out)
    assert manifest.episodes_trained == 3
    assert manifest.obs_spec_version == OBS_SPEC_VERSION
    assert manifest.config == TINY
    assert set(manifest.sha256) == {WEIGHTS, TRAIN_STATE}
    rows = _csv_rows(out)
    assert [r["episode"] for r in rows] == ["0", "1", "2"]
    assert tuple(rows[0]) == CSV_FIELDS
    # Execution weights only in model.safetensors; the mixer and targets in the train state.
    keys = set(load_file(str(out / WEIGHTS)))
    assert keys
    assert all(k.startswith(("agent.", "micro.")) for k in keys)
    state_keys = set(load_file(str(out / TRAIN_STATE)))
    assert any(k.startswith("mixer.") for k in state_keys)
    assert any(k.startswith("target_agent.") for k in state_keys)


def test_load_round_trip_decides_in_the_simulator(trained: tuple[Path, Trainer]) -> None:
    out, trainer = trained
    policy = registry.load(out)
    assert isinstance(policy, AhSmdpPolicy)
    assert policy.micro is not None
    # The loaded numpy agent computes what the trained torch agent does.
    scen = generate("baseline", 2, 100)
    snap = EventSimulator(scen, policy, 100).snapshot(0.0)
    obs = featurize(snap, TINY.env.features)
    h = np.zeros((2, TINY.hidden_dim), dtype=np.float32)
    q_np, _ = policy.agent.forward(obs.obs, h)
    with torch.no_grad():
        q_t, _ = trainer.agent(torch.from_numpy(obs.obs), torch.from_numpy(h))
    np.testing.assert_allclose(q_np, q_t.numpy(), rtol=0, atol=1e-5)
    # And it runs whole episodes, at the training fleet size and another (shared parameters).
    for n in (2, 3):
        m = EventSimulator(generate("baseline", n, 101), registry.load(out), 101).run()
        assert m.tasks_total == 4 * n
        assert m.decision_epochs > 0
        assert 0.0 <= m.completion_rate <= 1.0
    # The manifest path names the checkpoint too.
    assert isinstance(registry.load(out / MANIFEST), AhSmdpPolicy)


def test_loading_uses_no_pickle(trained: tuple[Path, Trainer], monkeypatch: pytest.MonkeyPatch) -> None:
    out, _ = trained

    def forbidden(*args: object, **kwargs: object) -> None:
        raise AssertionError("pickle used while loading a checkpoint")

    monkeypatch.setattr(pickle, "load", forbidden)
    monkeypatch.setattr(pickle, "loads", forbidden)
    monkeypatch.setattr(pickle, "Unpickler", forbidden)
    monkeypatch.setattr(torch, "load", forbidden)
    monkeypatch.setattr(np, "load", forbidden)
    policy = registry.load(out)
    m = EventSimulator(generate("baseline", 2, 102), policy, 102).run()
    assert m.decision_epochs > 0


# ---------------------------------------------------------------- refusals


def test_tampered_weights_are_refused(copy_of: Path) -> None:
    weights = copy_of / WEIGHTS
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0x01  # one bit of the last tensor
    weights.write_bytes(bytes(data))
    with pytest.raises(PolicyLoadError, match="SHA-256"):
        registry.load(copy_of)


def test_other_obs_spec_version_is_refused(copy_of: Path) -> None:
    path = copy_of / MANIFEST
    raw = json.loads(path.read_text())
    raw["obs_spec_version"] = OBS_SPEC_VERSION + 1
    path.write_text(json.dumps(raw))
    with pytest.raises(PolicyLoadError) as info:
        registry.load(copy_of)
    message = str(info.value)
    assert f"observation spec v{OBS_SPEC_VERSION + 1}" in message
    assert f"v{OBS_SPEC_VERSION}" in message
    assert "retrain" in message


def test_missing_tensor_is_refused(copy_of: Path) -> None:
    # A weights file without the agent's output layer, its hash updated to match: refused by name.
    from safetensors.numpy import save_file

    from policies.ahsmdp.checkpoint import _sha256

    tensors = load_file(str(copy_of / WEIGHTS))
    del tensors["agent.fc2.weight"]
    save_file(tensors, str(copy_of / WEIGHTS))
    path = copy_of / MANIFEST
    raw = json.loads(path.read_text())
    raw["sha256"][WEIGHTS] = _sha256(copy_of / WEIGHTS)
    path.write_text(json.dumps(raw))
    with pytest.raises(PolicyLoadError, match="fc2.weight"):
        registry.load(copy_of)


def test_unknown_names_and_missing_paths(tmp_path: Path) -> None:
    with pytest.raises(UnknownPolicyError):
        registry.load("no-such-policy")
    with pytest.raises(UnknownPolicyError):
        registry.load(tmp_path / "does-not-exist")


def test_a_directory_that_is_not_a_checkpoint_is_an_unknown_policy(tmp_path: Path) -> None:
    # UnknownPolicyError: "neither a heuristic ... nor a checkpoint directory with a manifest.json".
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "notes.txt").write_text("not a checkpoint\n")
    with pytest.raises(UnknownPolicyError):
        registry.load(plain)


# ---------------------------------------------------------------- resume


def test_resume_after_an_interruption(tmp_path: Path) -> None:
    out = tmp_path / "run"
    cfg = TINY.model_copy(update={"episodes": 5})
    first = Trainer(cfg, out)

    def stop_after_three(entry: EpisodeLog) -> None:
        if entry.episode == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        first.train(stop_after_three)
    first.save({})  # what `uavsched train` does on Ctrl-C
    assert load_manifest(out).episodes_trained == 3
    saved_agent, saved_target = _state(first.agent), _state(first.macro.target_agent)

    second = Trainer(cfg, out)
    assert second.resume_if_possible() is True
    assert second.episode == 3
    for k, v in _state(second.agent).items():
        assert torch.equal(v, saved_agent[k]), k
    for k, v in _state(second.macro.target_agent).items():
        assert torch.equal(v, saved_target[k]), k
    logs = second.train()
    assert [e.episode for e in logs] == [3, 4]
    assert second.episode == 5
    assert load_manifest(out).episodes_trained == 5
    rows = _csv_rows(out)
    assert len(rows) == 5
    assert [r["episode"] for r in rows] == ["0", "1", "2", "3", "4"]


def test_resume_extends_training_to_more_episodes(tmp_path: Path) -> None:
    out = tmp_path / "run"
    Trainer(TINY, out).train()
    assert load_manifest(out).episodes_trained == 3
    more = Trainer(TINY.model_copy(update={"episodes": 5}), out)
    assert more.resume_if_possible() is True
    assert more.episode == 3
    more.train()
    assert more.episode == 5
    assert load_manifest(out).episodes_trained == 5
    assert len(_csv_rows(out)) == 5


@pytest.mark.parametrize(
    "change",
    [
        {"lr": 1e-3},
        {"seed": 1},
        {"hidden_dim": 16},
        {"env": TINY.env.model_copy(update={"alignment": Alignment.BARRIER})},
    ],
    ids=["lr", "seed", "hidden_dim", "alignment"],
)
def test_another_config_on_the_same_directory_is_refused(copy_of: Path, change: dict[str, Any]) -> None:
    other = Trainer(TINY.model_copy(update=change), copy_of)
    with pytest.raises(TrainingError, match="another configuration"):
        other.resume_if_possible()


def test_no_checkpoint_means_a_fresh_start(tmp_path: Path) -> None:
    trainer = Trainer(TINY, tmp_path / "fresh")
    assert trainer.resume_if_possible() is False
    assert trainer.episode == 0


def test_a_checkpoint_without_its_training_state_is_refused_by_name(tmp_path: Path) -> None:
    # What a results directory committed without train_state.safetensors (ignored by git) holds.
    out = tmp_path / "run"
    Trainer(TINY, out).train()
    (out / TRAIN_STATE).unlink()
    more = Trainer(TINY.model_copy(update={"episodes": 5}), out)
    with pytest.raises(TrainingError, match="without train_state.safetensors"):
        more.resume_if_possible()
