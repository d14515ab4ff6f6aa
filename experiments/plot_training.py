"""Training curves from a run's metrics.csv: completion rate and return per episode
(raw and a moving average), with the greedy dispatcher's held-out completion as a line.

    .venv/bin/python experiments/plot_training.py policies/pretrained/ahsmdp-multi_constraint/metrics.csv \
        --greedy 0.868 --out docs/img/training-curve.png
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    if len(x) < window:
        return x
    kernel = np.ones(window) / window
    return np.convolve(x, kernel, mode="valid")


def flatten_episode(completion: np.ndarray, window: int = 100, tolerance: float = 0.02) -> int:
    """The first episode at which the moving average comes within `tolerance` of its plateau
    (the mean of the last 300 episodes' completion)."""
    ma = moving_average(completion, window)
    plateau = float(np.mean(completion[-300:]))
    reached = np.flatnonzero(ma >= plateau - tolerance)
    return int(reached[0]) + window - 1 if reached.size else len(completion) - 1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("csv", type=Path)
    ap.add_argument(
        "--greedy", type=float, default=None, help="greedy's held-out completion, drawn as a line"
    )
    ap.add_argument("--window", type=int, default=100)
    ap.add_argument("--validation", type=Path, default=None, help="validation.csv of the same run")
    ap.add_argument("--out", type=Path, default=Path("training-curve.png"))
    a = ap.parse_args()
    with a.csv.open() as f:
        rows = list(csv.DictReader(f))
    ep = np.array([int(r["episode"]) for r in rows])
    completion = np.array([float(r["completion_rate"]) for r in rows])
    ret = np.array([float(r["return"]) for r in rows])
    wall = np.array([float(r["wall_s"]) for r in rows])
    flat = flatten_episode(completion, a.window)
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    ax1.plot(ep, completion, color="#9ecae1", lw=0.6, label="per episode (training seeds, ε-greedy)")
    ma_x = ep[a.window - 1 :] if len(ep) >= a.window else ep
    ax1.plot(
        ma_x, moving_average(completion, a.window), color="#08519c", lw=2, label=f"{a.window}-episode mean"
    )
    if a.greedy is not None:
        ax1.axhline(a.greedy, color="#d94801", ls="--", label=f"greedy, held-out seeds ({a.greedy:.3f})")
    if a.validation is not None:
        with a.validation.open() as f:
            val = list(csv.DictReader(f))
        ax1.plot(
            [int(r["episode"]) for r in val],
            [float(r["completion_rate"]) for r in val],
            "o-",
            color="#54278f",
            ms=3,
            lw=1,
            label="validation, greedy decoding (seeds 900–909)",
        )
    ax1.axvline(flat, color="grey", ls=":", label=f"flattens ≈ episode {flat}")
    ax1.set_ylabel("completion rate")
    ax1.set_ylim(0, 1)
    ax1.legend(loc="lower right", fontsize=8)
    ax2.plot(ep, ret, color="#c7e9c0", lw=0.6)
    ax2.plot(ma_x, moving_average(ret, a.window), color="#006d2c", lw=2)
    ax2.set_ylabel("return Σ_i Σ_K R_i,K")
    ax2.set_xlabel("episode")
    fig.suptitle(f"AH-SMDP training: {len(rows)} episodes, {wall[-1] / 60:.1f} min wall")
    fig.tight_layout()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out, dpi=110)
    print(f"{a.out}: {len(rows)} episodes, wall {wall[-1]:.0f} s, curve flattens at episode {flat}")


if __name__ == "__main__":
    main()
