"""Checkpoints: weights in safetensors, a JSON manifest beside them. No pickle, ever.

A checkpoint is a directory:
- `manifest.json`: format and observation-spec versions, the algorithm, the full
  training config, the training scenario and seed, metrics, the command that
  made it, and the SHA-256 of every weights file;
- `model.safetensors`: what execution needs (AH-SMDP: the agent network,
  `agent.*`, and the micro Q network, `micro.*`; MAPPO / IPPO: the actor,
  `actor.*`; flat SMDP: the agent network, `agent.*`);
- `train_state.safetensors` (optional): what resuming needs (mixer, target
  networks, critic, value normaliser), so `uavsched train` can resume.

The manifest's `algorithm` (the config's `algo`) says which learner made the
checkpoint; `load_policy` dispatches on it (`ahsmdp`, `mappo`, `ippo`, `smdp`).
`load_policy(path)` refuses an unknown algorithm, a manifest of another format or observation-spec
version, a weights file whose hash differs from the manifest's (changed after
training), or missing tensors, each with a `PolicyLoadError` naming the reason.

Loading reads the tensors as numpy arrays and runs them in numpy (`numpy_agent`): an
operator's install, without torch (the `train` extra), loads every shipped checkpoint.
Only `save_checkpoint`, which training calls, imports torch.
"""

from __future__ import annotations

import hashlib
import json
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from safetensors.numpy import load_file as load_numpy

from policies.ahsmdp.config import TrainConfig
from policies.ahsmdp.numpy_agent import NumpyMlp, NumpyRnnAgent
from policies.ahsmdp.policy import AhSmdpPolicy, GreedyMicro
from policies.errors import PolicyLoadError
from policies.interface import Policy
from policies.observation import OBS_SPEC_VERSION
from policies.ppo.config import PpoConfig
from policies.smdp_flat.config import FlatSmdpConfig

if TYPE_CHECKING:
    import torch

__all__ = ["Manifest", "PolicyLoadError", "load_manifest", "load_policy", "save_checkpoint"]

FORMAT = "uavsched-policy"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
WEIGHTS = "model.safetensors"
TRAIN_STATE = "train_state.safetensors"

# Every learner's configuration; the manifest's `config.algo` says which one it is.
AnyTrainConfig = Annotated[TrainConfig | PpoConfig | FlatSmdpConfig, Field(discriminator="algo")]
ALGORITHMS = ("ahsmdp", "mappo", "ippo", "smdp")


class Manifest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    format: str
    format_version: int
    algorithm: str
    obs_spec_version: int
    config: AnyTrainConfig
    scenario: str
    n_vehicles: int
    seed: int
    episodes_trained: int
    wall_s: float
    metrics: dict[str, float] = {}
    command: str = ""
    created_utc: str
    torch_version: str
    sha256: dict[str, str]


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _prefixed(prefix: str, module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {f"{prefix}.{k}": v.detach().contiguous().clone() for k, v in module.state_dict().items()}


def save_checkpoint(
    out_dir: Path,
    config: AnyTrainConfig,
    execution: dict[str, torch.nn.Module],
    train_state: dict[str, torch.nn.Module],
    episodes_trained: int,
    wall_s: float,
    metrics: dict[str, float],
    command: str,
) -> Path:
    """Write the checkpoint into `out_dir` (files replaced atomically) and return it."""
    import torch  # training's: loading a checkpoint needs none
    from safetensors.torch import save_file

    out_dir.mkdir(parents=True, exist_ok=True)
    hashes: dict[str, str] = {}
    for filename, modules in ((WEIGHTS, execution), (TRAIN_STATE, train_state)):
        if not modules:
            continue
        tensors: dict[str, torch.Tensor] = {}
        for prefix, module in modules.items():
            tensors.update(_prefixed(prefix, module))
        tmp = out_dir / f".{filename}.tmp"
        save_file(tensors, str(tmp))
        tmp.replace(out_dir / filename)
        hashes[filename] = _sha256(out_dir / filename)
    manifest = Manifest(
        format=FORMAT,
        format_version=FORMAT_VERSION,
        algorithm=config.algo,
        obs_spec_version=OBS_SPEC_VERSION,
        config=config,
        scenario=config.env.scenario,
        n_vehicles=config.env.n,
        seed=config.seed,
        episodes_trained=episodes_trained,
        wall_s=wall_s,
        metrics=metrics,
        command=command,
        created_utc=datetime.now(UTC).isoformat(timespec="seconds"),
        torch_version=torch.__version__,
        sha256=hashes,
    )
    tmp = out_dir / f".{MANIFEST}.tmp"
    tmp.write_text(manifest.model_dump_json(indent=2) + "\n")
    tmp.replace(out_dir / MANIFEST)
    return out_dir


def checkpoint_dir(path: Path) -> Path:
    """The checkpoint directory for a path naming it or its manifest."""
    return path.parent if path.name == MANIFEST else path


def is_checkpoint(path: Path) -> bool:
    return (checkpoint_dir(path) / MANIFEST).is_file()


def load_manifest(path: Path) -> Manifest:
    directory = checkpoint_dir(path)
    file = directory / MANIFEST
    if not file.is_file():
        raise PolicyLoadError(f"{directory}: no {MANIFEST} (not a uavsched checkpoint)")
    try:
        raw: Any = json.loads(file.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise PolicyLoadError(f"{file}: unreadable manifest: {err}") from err
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise PolicyLoadError(f"{file}: not a {FORMAT} manifest")
    if raw.get("format_version") != FORMAT_VERSION:
        raise PolicyLoadError(
            f"{file}: checkpoint format version {raw.get('format_version')!r}, "
            f"this uavsched reads {FORMAT_VERSION}"
        )
    if raw.get("obs_spec_version") != OBS_SPEC_VERSION:
        raise PolicyLoadError(
            f"{file}: trained on observation spec v{raw.get('obs_spec_version')}, this uavsched "
            f"featurizes with v{OBS_SPEC_VERSION}; retrain the policy (see docs/training.md)"
        )
    if raw.get("algorithm") not in ALGORITHMS:
        raise PolicyLoadError(
            f"{file}: algorithm {raw.get('algorithm')!r} is not one this uavsched runs "
            f"({', '.join(ALGORITHMS)})"
        )
    try:
        manifest = Manifest.model_validate(raw)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise PolicyLoadError(f"{file}: invalid manifest at {where}: {first['msg']}") from err
    if manifest.algorithm != manifest.config.algo:
        raise PolicyLoadError(
            f"{file}: algorithm {manifest.algorithm!r} but a {manifest.config.algo!r} configuration"
        )
    return manifest


def load_tensors(path: Path, filename: str, manifest: Manifest) -> dict[str, np.ndarray[Any, Any]]:
    """The tensors of one weights file, after checking its hash against the manifest."""
    directory = checkpoint_dir(path)
    file = directory / filename
    expected = manifest.sha256.get(filename)
    if expected is None:
        raise PolicyLoadError(f"{directory}: the manifest lists no {filename}")
    if not file.is_file():
        raise PolicyLoadError(f"{file}: missing")
    if _sha256(file) != expected:
        raise PolicyLoadError(
            f"{file}: SHA-256 differs from the manifest's: the file was changed after training; refusing it"
        )
    try:
        return load_numpy(str(file))
    except Exception as err:  # safetensors raises its own error types for corrupt files
        raise PolicyLoadError(f"{file}: not a valid safetensors file: {err}") from err


def _sub(tensors: dict[str, np.ndarray[Any, Any]], prefix: str) -> dict[str, np.ndarray[Any, Any]]:
    n = len(prefix) + 1
    return {k[n:]: v.astype(np.float32) for k, v in tensors.items() if k.startswith(prefix + ".")}


def load_policy(path: Path) -> Policy:
    """The executable policy of a checkpoint, built by the learner its manifest names."""
    manifest = load_manifest(path)
    tensors = load_tensors(path, WEIGHTS, manifest)
    cfg = manifest.config
    name = f"{manifest.algorithm}:{checkpoint_dir(path).name}"
    weights_file = checkpoint_dir(path) / WEIGHTS
    policy: Policy
    try:
        if isinstance(cfg, PpoConfig):
            from policies.ppo.policy import PpoPolicy

            policy = PpoPolicy(NumpyMlp(_sub(tensors, "actor")), cfg.env.features, name=name)
            input_width = policy.actor.layers[0][0].shape[0]
        elif isinstance(cfg, FlatSmdpConfig):
            from policies.smdp_flat.policy import FlatSmdpPolicy

            policy = FlatSmdpPolicy(NumpyRnnAgent(_sub(tensors, "agent")), cfg.env.features, name=name)
            input_width = policy.agent.w1.shape[0]
        else:
            policy = _ahsmdp_policy(cfg, tensors, name)
            input_width = policy.agent.w1.shape[0]
    except KeyError as err:
        raise PolicyLoadError(f"{weights_file}: missing tensor {err}") from err
    expected = cfg.env.features.obs_dim
    if input_width != expected:
        raise PolicyLoadError(
            f"{weights_file}: the network's input is {input_width} wide, "
            f"the manifest's features give {expected}"
        )
    return policy


def _ahsmdp_policy(cfg: TrainConfig, tensors: dict[str, np.ndarray[Any, Any]], name: str) -> AhSmdpPolicy:
    agent = NumpyRnnAgent(_sub(tensors, "agent"))
    micro_w = _sub(tensors, "micro")
    micro = (
        GreedyMicro(NumpyMlp(micro_w), cfg.env.masking, cfg.env.reward) if cfg.env.micro and micro_w else None
    )
    return AhSmdpPolicy(agent, cfg.env.features, micro, name=name)
