"""The distilled allocator's network: a candidate scorer and a speed head, both small MLPs
over one candidate's features (`candidates.py`).

Inference runs in numpy (no torch import, no per-call overhead: one decision at N = 50
stays well under a millisecond); training builds the same layers in torch
(`train_torch_module`) and copies the weights back. A checkpoint is a directory with
`weights.npz` and `manifest.json` (what it is, the feature names it was trained on, how
it was trained).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from policies.distill.candidates import CONTEXT_FEATURES, N_FEATURES, TASK_FEATURES
from policies.errors import PolicyLoadError
from policies.interface import FloatArray

KIND = "distilled-allocator"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class Mlp:
    """Dense layers with ReLU between them; `weights[i]` is (in, out)."""

    weights: tuple[FloatArray, ...]
    biases: tuple[FloatArray, ...]

    def __call__(self, x: FloatArray) -> FloatArray:
        h = x
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = h @ w
            h += b  # in place: the same sums as `h @ w + b`, one array fewer
            if i < last:
                np.maximum(h, 0.0, out=h)
        return h[..., 0]


@dataclass(frozen=True)
class AllocatorNet:
    """`score(x)`: a logit per candidate; `fast(x)`: the logit of flying the leg fast."""

    score: Mlp
    fast: Mlp
    mean: FloatArray  # feature normalisation, from the training data
    std: FloatArray

    def normalise(self, x: FloatArray) -> FloatArray:
        return (x - self.mean) / self.std


def _mlp_arrays(prefix: str, mlp: Mlp) -> dict[str, FloatArray]:
    out: dict[str, FloatArray] = {}
    for i, (w, b) in enumerate(zip(mlp.weights, mlp.biases, strict=True)):
        out[f"{prefix}.w{i}"], out[f"{prefix}.b{i}"] = w, b
    return out


def _mlp_from(arrays: Mapping[str, FloatArray], prefix: str) -> Mlp:
    ws, bs = [], []
    i = 0
    while f"{prefix}.w{i}" in arrays:
        ws.append(np.asarray(arrays[f"{prefix}.w{i}"], dtype=np.float64))
        bs.append(np.asarray(arrays[f"{prefix}.b{i}"], dtype=np.float64))
        i += 1
    if not ws:
        raise PolicyLoadError(f"weights.npz has no layers for {prefix!r}")
    return Mlp(tuple(ws), tuple(bs))


def feature_names() -> list[str]:
    return ["no_task", *TASK_FEATURES, *CONTEXT_FEATURES]


def save(net: AllocatorNet, directory: Path, provenance: Mapping[str, Any]) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    arrays = {**_mlp_arrays("score", net.score), **_mlp_arrays("fast", net.fast)}
    np.savez(directory / "weights.npz", mean=net.mean, std=net.std, **arrays)  # type: ignore[arg-type]
    manifest = {
        "kind": KIND,
        "format_version": FORMAT_VERSION,
        "features": feature_names(),
        **provenance,
    }
    (directory / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")


def load(directory: Path) -> tuple[AllocatorNet, dict[str, Any]]:
    """The net and the manifest of a checkpoint directory; `PolicyLoadError` says what is wrong."""
    manifest_path, weights_path = directory / "manifest.json", directory / "weights.npz"
    if not manifest_path.is_file() or not weights_path.is_file():
        msg = f"{directory}: not a distilled-allocator checkpoint (manifest.json, weights.npz)"
        raise PolicyLoadError(msg)
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as err:
        raise PolicyLoadError(f"{manifest_path}: {err}") from err
    if manifest.get("kind") != KIND:
        raise PolicyLoadError(f"{manifest_path}: kind {manifest.get('kind')!r}, expected {KIND!r}")
    if manifest.get("features") != feature_names():
        raise PolicyLoadError(
            f"{manifest_path}: trained on other features than this version computes; retrain it"
        )
    with np.load(weights_path) as data:
        arrays = {k: data[k] for k in data.files}
    net = AllocatorNet(_mlp_from(arrays, "score"), _mlp_from(arrays, "fast"), arrays["mean"], arrays["std"])
    if net.mean.shape != (N_FEATURES,) or net.score.weights[0].shape[0] != N_FEATURES:
        raise PolicyLoadError(f"{weights_path}: input size does not match {N_FEATURES} features")
    return net, manifest


def from_torch(score: Any, fast: Any, mean: FloatArray, std: FloatArray) -> AllocatorNet:
    """Copy two `torch.nn.Sequential` of Linear/ReLU layers into a numpy net."""

    def layers(seq: Any) -> Mlp:
        lin = [m for m in seq if hasattr(m, "weight")]
        return Mlp(
            tuple(m.weight.detach().double().numpy().T.copy() for m in lin),
            tuple(m.bias.detach().double().numpy().copy() for m in lin),
        )

    return AllocatorNet(layers(score), layers(fast), mean, std)


def mask_inputs(net: AllocatorNet, columns: Sequence[int]) -> AllocatorNet:
    """The net with the first-layer weights of `columns` zeroed in both heads: those inputs
    then change nothing, whatever their value (a feature ablation)."""
    if not columns:
        return net

    def masked(mlp: Mlp) -> Mlp:
        first = mlp.weights[0].copy()
        first[list(columns), :] = 0.0
        return Mlp((first, *mlp.weights[1:]), mlp.biases)

    return replace(net, score=masked(net.score), fast=masked(net.fast))


def torch_mlp(sizes: Sequence[int]) -> Any:
    import torch

    mods: list[Any] = []
    for i in range(len(sizes) - 1):
        mods.append(torch.nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            mods.append(torch.nn.ReLU())
    return torch.nn.Sequential(*mods)
