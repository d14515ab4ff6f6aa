"""The report section of an E-VRPTW table (`experiments.evrptw_bench`): customers served
with the best-known solution's fleet, and the distance flown against the best-known
distance, per policy, static and dynamic, by instance size; then every instance.

A distance ratio is shown only where a policy served every customer: a route that drops
customers is shorter for it, so a ratio there would flatter it.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib.pyplot as plt

from experiments.episode_cache import EpisodeCache
from experiments.evrptw_bench import RELEASES, EvrptwJob, EvrptwTable, best_known, size_class
from experiments.jobs import EPISODES

RELEASE_WORDS = {"zero": "static (all known at t = 0)", "ready": "dynamic (released at ReadyTime)"}


@dataclass(frozen=True)
class Result:
    policy: str
    instance: str
    release: str
    served: int
    total: int
    distance: float  # instance units
    vehicles_used: int
    lost: int
    energy_wh: float
    decision_ms: float

    @property
    def all_served(self) -> bool:
        return self.served == self.total

    @property
    def ratio(self) -> float:
        return self.distance / best_known()[self.instance].distance


def read_results(table: EvrptwTable, out: Path) -> dict[tuple[str, str, str], Result]:
    """The played jobs' results by (policy, instance, release); missing ones are absent."""
    cache = EpisodeCache(out / EPISODES)
    results: dict[tuple[str, str, str], Result] = {}
    for job in table.jobs(out):
        payload = cache.find(job)
        try:
            if payload is None:
                continue
            m = payload["metrics"]
            results[(job.policy, job.instance, job.release)] = Result(
                job.policy,
                job.instance,
                job.release,
                int(m["tasks_completed"]),
                int(m["tasks_total"]),
                float(payload["distance_units"]),
                int(payload["vehicles_used"]),
                int(m["vehicles_lost"]),
                float(m["energy_wh"]),
                1000 * float(m["decide_cpu_s"]) / max(1, int(m["decision_epochs"])),
            )
        except (ValueError, KeyError, TypeError):
            continue
    return results


def _classes(table: EvrptwTable) -> list[str]:
    return sorted({size_class(i) for i in table.instances}, key=int)


def _ratio_text(ratios: Sequence[float]) -> str:
    if not ratios:
        return "—"
    if len(ratios) == 1:
        return f"{ratios[0]:.2f}"
    return f"{statistics.median(ratios):.2f} ({min(ratios):.2f}–{max(ratios):.2f})"


def _summary(table: EvrptwTable, results: dict[tuple[str, str, str], Result]) -> str:
    lines = [
        "| release | customers | policy | instances played | customers served | all served | "
        "distance / best-known, median (range) where all served | vehicles used (best-known) | "
        "energy Wh, mean | lost | ms / epoch, median |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for release in table.releases:
        for cls in _classes(table):
            names = [i for i in table.instances if size_class(i) == cls]
            for policy in table.policies:
                got = [results[(policy, i, release)] for i in names if (policy, i, release) in results]
                played = f"{len(got)} / {len(names)}"
                if not got:
                    lines.append(f"| {release} | {cls} | {policy} | {played} | — | — | — | — | — | — | — |")
                    continue
                served = sum(r.served for r in got)
                total = sum(r.total for r in got)
                whole = [r for r in got if r.all_served]
                used = statistics.fmean(r.vehicles_used for r in got)
                fleet = statistics.fmean(best_known()[r.instance].vehicles for r in got)
                share = f"{served} / {total} ({served / total:.1%})"
                lines.append(
                    f"| {release} | {cls} | {policy} | {played} | {share} | "
                    f"{len(whole)} | {_ratio_text([r.ratio for r in whole])} | {used:.1f} ({fleet:.1f}) | "
                    f"{statistics.fmean(r.energy_wh for r in got):.0f} | {sum(r.lost for r in got)} | "
                    f"{statistics.median(r.decision_ms for r in got):.2f} |"
                )
    return "\n".join(lines)


def _detail(table: EvrptwTable, results: dict[tuple[str, str, str], Result]) -> str:
    head = "| instance | release | best-known vehicles / distance | " + " | ".join(table.policies) + " |"
    lines = [head, "|" + "---|" * (3 + len(table.policies))]
    for instance in table.instances:
        bks = best_known()[instance]
        for release in table.releases:
            cells = []
            for policy in table.policies:
                r = results.get((policy, instance, release))
                if r is None:
                    cells.append("—")
                else:
                    ratio = f", {r.ratio:.2f}×" if r.all_served else ""
                    cells.append(f"{r.served}/{r.total}{ratio}" + (f", {r.lost} lost" if r.lost else ""))
            lines.append(
                f"| {instance} | {release} | {bks.vehicles} / {bks.distance:.2f} | "
                + " | ".join(cells)
                + " |"
            )
    return "\n".join(lines)


def _figure(table: EvrptwTable, results: dict[tuple[str, str, str], Result], path: Path) -> bool:
    if not results:
        return False
    classes = _classes(table)
    fig, axes = plt.subplots(1, len(table.releases), figsize=(5 * len(table.releases), 3.6), squeeze=False)
    width = 0.8 / len(table.policies)
    for ax, release in zip(axes[0], table.releases, strict=True):
        for k, policy in enumerate(table.policies):
            heights = []
            for cls in classes:
                got = [
                    results[(policy, i, release)]
                    for i in table.instances
                    if size_class(i) == cls and (policy, i, release) in results
                ]
                total = sum(r.total for r in got)
                heights.append(sum(r.served for r in got) / total if total else 0.0)
            xs = [c + (k - (len(table.policies) - 1) / 2) * width for c in range(len(classes))]
            ax.bar(xs, heights, width, label=policy, color=plt.get_cmap("tab10")(k))
        ax.set_xticks(range(len(classes)), [f"{c} customers" for c in classes])
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("customers served")
        ax.set_title(RELEASE_WORDS[release])
    axes[0][-1].legend(fontsize=7, loc="lower left")
    fig.suptitle(table.title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def evrptw_section(table: EvrptwTable, out: Path) -> str:
    results = read_results(table, out)
    expected = len(table.jobs(out))
    parts = [
        f"## {table.title}",
        "",
        f"{len(results)} of {expected} episodes played. Each instance is imported with the landed "
        "service (the instance's feasible routes stay feasible when flown) and the fleet of its "
        "best-known solution, and played once (seed 0, calm wind); "
        + ", ".join(f"`{r}`: {RELEASE_WORDS[r]}" for r in table.releases if r in RELEASES)
        + ". Distance is the ground track flown, in the instance's units; its ratio to the best-known "
        "distance is given only where every customer was served. The best-known figures, the paper each "
        "is attributed to and the file it was read from are in `experiments/data/evrptw/bks.csv`; the "
        "literature minimises vehicles first, then distance, and knows every customer in advance, "
        "so the dynamic rows are held to a bar set with more information than they have.",
        "",
        _summary(table, results),
    ]
    png = f"{table.name}.png"
    if _figure(table, results, out / png):
        parts += ["", f"![{table.title}]({png})"]
    parts += ["", "<details><summary>Every instance: served / total, distance / best-known</summary>", ""]
    parts += [_detail(table, results), "", "</details>"]
    if table.note:
        parts += ["", table.note]
    return "\n".join(parts)


__all__ = ["EvrptwJob", "Result", "evrptw_section", "read_results"]
