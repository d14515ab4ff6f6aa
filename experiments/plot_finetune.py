"""Learning curves of the allocator's fine-tuning by the SMDP objective: each run's validation
score (the greedy policy's mean return per task over the validation settings; iteration 0 is
the start) and its validation completion per setting, against wall time.

    .venv/bin/python experiments/plot_finetune.py experiments/results/finetune/seed-*/metrics.csv \
        --out docs/img/finetune-curves.png
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

SETTINGS = ("multi_constraint10", "temporal10", "multi_constraint20", "temporal20")


def validated_rows(path: Path) -> list[dict[str, float]]:
    """The rows of a metrics.csv that carry a validation (iteration 0 included)."""
    with path.open(encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    return [{k: float(v) for k, v in r.items() if v not in ("", None)} for r in rows if r.get("score")]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("csv", type=Path, nargs="+", help="metrics.csv of each run (labelled by its folder)")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    fig, axes = plt.subplots(1, 1 + len(SETTINGS), figsize=(4.2 * (1 + len(SETTINGS)), 3.6))
    for path in a.csv:
        rows = validated_rows(path)
        minutes = [r["wall_s"] / 60.0 for r in rows]
        label = path.parent.name if path.name == "metrics.csv" else path.stem
        line = axes[0].plot(minutes, [r["score"] for r in rows], marker=".", label=label)[0]
        axes[0].axhline(rows[0]["score"], color=line.get_color(), linestyle=":", linewidth=0.8)
        for ax, key in zip(axes[1:], SETTINGS, strict=True):
            ax.plot(minutes, [r[f"{key}.completion"] for r in rows], marker=".", color=line.get_color())
            ax.axhline(rows[0][f"{key}.completion"], color=line.get_color(), linestyle=":", linewidth=0.8)
    axes[0].set_title("validation return per task")
    axes[0].legend(fontsize=8)
    for ax, key in zip(axes[1:], SETTINGS, strict=True):
        ax.set_title(f"{key}: completion")
    for ax in axes:
        ax.set_xlabel("wall time, min")
        ax.grid(alpha=0.3)
    fig.suptitle("fine-tuning by the SMDP objective, validation seeds 1000-1019 (dotted: the start)")
    fig.tight_layout()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out, dpi=110)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
