"""The report of a profile: OUT/README.md with every table, its figures (PNG) and sweep.json.

Each table is read from OUT's episode cache and training results (`experiments.rows`;
nothing is recomputed), so the report
can be rewritten at any time and shows what is there: a row whose episodes are not all
played says how many are missing instead of a number. Statistics: mean ± std over the
evaluation seeds (policies) or over the training seeds (trained variants: each training
seed's mean over the evaluation seeds first); paired differences use the same seeds
(`policies.sim.paired`), with a 95 % Student-t interval.
"""

from __future__ import annotations

import csv
import json
import os
import platform
import statistics
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from experiments.daemon_parity import DaemonParityTable, daemon_parity_section
from experiments.episode_cache import CODE_VERSION, EpisodeCache, version_text
from experiments.evrptw_bench import EvrptwTable
from experiments.evrptw_report import evrptw_section
from experiments.jobs import EPISODES
from experiments.paper_claims import claims_section
from experiments.profiles import AnyTable, Profile, Table, TrainedTable
from experiments.rows import Row, table_rows
from experiments.sweep import AnyJob, SweepReport, TrainJob, code_version
from policies.sim.paired import PairedComparison

# The paper's variance column: the spread of the per-episode training return once training
# has converged, taken here as its last 30 % of episodes.
CONVERGED_FRACTION = 0.3


def _ms(value: float | None) -> str:
    return "—" if value is None else f"{value:.2f}"


def _pm(values: Sequence[float], fmt: str) -> str:
    if not values:
        return "—"
    mean = statistics.fmean(values)
    std = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{mean:{fmt}} ± {std:{fmt}}"


def _paired(row: Row, ref: Row | None, whole: bool = True) -> tuple[str, str, str]:
    """Δ completion [95 % CI], W/T/L and the energy ratio against `ref` on the same seeds
    (`whole`: only when both rows have every episode the profile plays)."""
    if ref is None or ref is row or not row.episodes or row.seeds != ref.seeds:
        return "", "", ""
    if whole and not (row.complete and ref.complete):
        return "", "", ""
    c = PairedComparison(row.policy, ref.policy, row.scenario, row.n, row.seeds, row.episodes, ref.episodes)
    d = c.completion_diff
    w, t, lose = c.wins_ties_losses
    ratio = row.mean("energy_wh") / ref.mean("energy_wh") if ref.mean("energy_wh") > 0 else float("nan")
    return f"{d.mean:+.3f} [{d.low:+.3f}, {d.high:+.3f}]", f"{w}/{t}/{lose}", f"{ratio:.2f}×"


def _policy_table(table: Table, rows: list[Row]) -> str:
    lines = [
        "| setting | policy | completion | energy Wh | makespan min | failure rate | lost "
        f"| ms / epoch | Δ completion vs {table.reference} (95 % CI) | W/T/L | energy vs {table.reference} |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        head = f"| {row.scenario} N={row.n} | {row.policy} "
        if not row.complete:
            lines.append(
                head + f"| ({row.expected - len(row.episodes)} of {row.expected} episodes missing) |||||||||"
            )
            continue
        ref = next(
            (r for r in rows if (r.policy, r.scenario, r.n) == (table.reference, row.scenario, row.n)), None
        )
        delta, wtl, energy = _paired(row, ref)
        lines.append(
            head + f"| {row.mean('completion_rate'):.3f} ± {row.std('completion_rate'):.3f} "
            f"| {row.mean('energy_wh'):.0f} ± {row.std('energy_wh'):.0f} | {row.mean('makespan_s') / 60:.1f} "
            f"| {row.mean('failure_rate'):.3f} | {sum(m.vehicles_lost for m in row.episodes)} "
            f"| {_ms(row.decision_ms)} | {delta} | {wtl} | {energy} |"
        )
    return "\n".join(lines)


def training_curve(table: TrainedTable, out: Path, variant: str, train_seed: int) -> list[dict[str, str]]:
    path = table.train_job(variant, train_seed).checkpoint(out) / "metrics.csv"
    try:
        with path.open(encoding="utf-8") as f:
            return list(csv.DictReader(f))
    except OSError:
        return []


def converged_variance(curve: list[dict[str, str]]) -> float | None:
    tail = curve[int(len(curve) * (1 - CONVERGED_FRACTION)) :]
    returns = [float(r["return"]) for r in tail]
    return statistics.pvariance(returns) if len(returns) > 1 else None


def _train_wall_s(table: TrainedTable, out: Path, variant: str) -> list[float]:
    walls = []
    for seed in table.train_seeds:
        try:
            walls.append(
                float(json.loads(table.train_job(variant, seed).result_path(out).read_text())["train_wall_s"])
            )
        except (OSError, ValueError, KeyError):
            continue
    return walls


def _ratio(value: float, ref: float) -> str:
    return f"{100 * (value / ref - 1):+.1f} %" if ref else "—"


def _ablation_table(table: TrainedTable, rows: list[Row], out: Path) -> str:
    seeds = len(table.train_seeds)
    lines = [
        f"| setting | variant | makespan min | makespan vs {table.reference} | completion | "
        f"energy Wh | energy vs {table.reference} | return variance σ² | σ² vs {table.reference} "
        "| lost | Δ completion (95 % CI) | train s | training seeds |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    variances: dict[str, float | None] = {}
    for variant in table.variants:
        vs = [converged_variance(training_curve(table, out, variant, s)) for s in table.train_seeds]
        kept = [v for v in vs if v is not None]
        variances[variant] = statistics.fmean(kept) if kept else None
    for row in rows:
        head = f"| {row.scenario} N={row.n} | {row.policy} "
        if not row.per_train_seed:
            lines.append(head + f"| (0 of {seeds} training seeds played) ||||||||||||")
            continue
        ref = next(
            (r for r in rows if (r.policy, r.scenario, r.n) == (table.reference, row.scenario, row.n)), None
        )
        comp = [c for c, _, _ in row.per_train_seed]
        energy = [e for _, e, _ in row.per_train_seed]
        makespan = [m / 60 for _, _, m in row.per_train_seed]
        # Compared with the reference only on the same training seeds.
        ref_ok = ref is not None and ref.train_seeds_played == row.train_seeds_played
        ms_vs = _ratio(statistics.fmean(makespan), ref.mean("makespan_s") / 60) if ref_ok and ref else ""
        e_vs = _ratio(statistics.fmean(energy), ref.mean("energy_wh")) if ref_ok and ref else ""
        var, ref_var = variances[row.policy], variances.get(table.reference)
        var_vs = _ratio(var, ref_var) if var is not None and ref_var else ""
        delta, _, _ = _paired(row, ref, whole=False) if ref_ok else ("", "", "")
        walls = _train_wall_s(table, out, row.policy)
        is_ref = row.policy == table.reference
        lines.append(
            head + f"| {_pm(makespan, '.1f')} | {'—' if is_ref else ms_vs} "
            f"| {_pm(comp, '.3f')} | {_pm(energy, '.0f')} | {'—' if is_ref else e_vs} "
            f"| {'—' if var is None else f'{var:.1f}'} | {'—' if is_ref else var_vs} "
            f"| {sum(m.vehicles_lost for m in row.episodes)} | {delta} "
            f"| {f'{statistics.fmean(walls):.0f}' if walls else '—'} "
            f"| {_played(row, seeds)} |"
        )
    return "\n".join(lines)


def _played(row: Row, planned: int) -> str:
    got = ", ".join(map(str, row.train_seeds_played))
    if len(row.train_seeds_played) == planned:
        return got
    return f"{got} ({len(row.train_seeds_played)} of {planned})"


def _parameter_value(variant: str, table: TrainedTable, default: float) -> float:
    return default if variant == table.reference else float(variant.split("=", 1)[1])


SENSITIVITY_DEFAULTS = {"kappa_e": 5.0, "rho_threshold": 0.6}


def _sensitivity_table(table: TrainedTable, rows: list[Row]) -> str:
    default = SENSITIVITY_DEFAULTS[table.name]
    lines = [
        f"| setting | {table.name} | completion | energy Wh | makespan min | lost | training seeds |",
        "|---|---|---|---|---|---|---|",
    ]
    ordered = sorted(rows, key=lambda r: (r.n, _parameter_value(r.policy, table, default)))
    for row in ordered:
        value = _parameter_value(row.policy, table, default)
        head = f"| {row.scenario} N={row.n} | {value:g}{' (default)' if value == default else ''} "
        if not row.per_train_seed:
            lines.append(head + f"| (0 of {len(table.train_seeds)} training seeds played) |||||")
            continue
        comp = [c for c, _, _ in row.per_train_seed]
        energy = [e for _, e, _ in row.per_train_seed]
        makespan = [m / 60 for _, _, m in row.per_train_seed]
        lines.append(
            head + f"| {_pm(comp, '.3f')} | {_pm(energy, '.0f')} | {_pm(makespan, '.1f')} "
            f"| {sum(m.vehicles_lost for m in row.episodes)} | {_played(row, len(table.train_seeds))} |"
        )
    return "\n".join(lines)


# ---- figures ---------------------------------------------------------------------------


def _colour(i: int) -> Any:
    """Distinct colours for up to 20 lines (matplotlib's default cycle repeats after 10)."""
    return plt.get_cmap("tab20")(i % 20)


def _finish(fig: Any, path: Path, title: str) -> None:
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")


def _band(
    ax: Any,
    xs: Sequence[float],
    means: Sequence[float],
    stds: Sequence[float],
    label: str,
    colour: Any = None,
) -> None:
    ax.plot(xs, means, marker="o", label=label, color=colour)
    low = [m - s for m, s in zip(means, stds, strict=True)]
    high = [m + s for m, s in zip(means, stds, strict=True)]
    ax.fill_between(xs, low, high, alpha=0.15, color=colour)


def _bars(table: Table, rows: list[Row], path: Path) -> bool:
    if not any(r.complete for r in rows):
        return False
    scenarios = list(dict.fromkeys(r.scenario for r in rows))
    policies = list(table.policies)
    fig, axes = plt.subplots(1, 2, figsize=(14, 4.5))
    width = 0.8 / max(1, len(policies))
    for k, (field, label) in enumerate((("completion_rate", "completion"), ("energy_wh", "energy Wh"))):
        ax = axes[k]
        for i, policy in enumerate(policies):
            got = [next((r for r in rows if (r.policy, r.scenario) == (policy, s)), None) for s in scenarios]
            means = [r.mean(field) if r is not None and r.complete else 0.0 for r in got]
            errs = [r.std(field) if r is not None and r.complete else 0.0 for r in got]
            xs = [j + (i - (len(policies) - 1) / 2) * width for j in range(len(scenarios))]
            ax.bar(xs, means, width, yerr=errs, label=policy, capsize=2, color=_colour(i))
        ax.set_xticks(range(len(scenarios)), scenarios)
        ax.set_ylabel(label)
    axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    _finish(fig, path, table.title)
    plt.close(fig)
    return True


def _scale(table: Table, rows: list[Row], path: Path) -> bool:
    if not any(r.complete for r in rows):
        return False
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.5))
    panels = (
        ("completion_rate", "completion"),
        ("energy_wh", "energy Wh"),
        ("decision_ms", "policy CPU ms / decision epoch"),
    )
    for i, policy in enumerate(table.policies):
        got = sorted((r for r in rows if r.policy == policy and r.complete), key=lambda r: r.n)
        if not got:
            continue
        ns = [r.n for r in got]
        for ax, (field, label) in zip(axes, panels, strict=True):
            if field == "decision_ms":
                timed = [(r.n, r.decision_ms) for r in got if r.decision_ms is not None]
                ax.plot(
                    [n for n, _ in timed], [ms for _, ms in timed], marker="o", label=policy, color=_colour(i)
                )
                ax.set_yscale("log")
            else:
                means = [r.mean(field) for r in got]
                stds = [r.std(field) for r in got]
                _band(ax, ns, means, stds, policy, _colour(i))
            ax.set_xlabel("N (vehicles)")
            ax.set_ylabel(label)
    axes[2].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    _finish(fig, path, table.title)
    plt.close(fig)
    return True


def _moving_average(values: list[float], window: int) -> list[float]:
    out, total = [], 0.0
    for i, v in enumerate(values):
        total += v
        if i >= window:
            total -= values[i - window]
        out.append(total / min(i + 1, window))
    return out


def _curves(table: TrainedTable, out: Path, path: Path) -> bool:
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
    drawn = False
    for variant in table.variants:
        curves = [training_curve(table, out, variant, s) for s in table.train_seeds]
        curves = [c for c in curves if c]
        if not curves:
            continue
        length = min(len(c) for c in curves)
        window = max(1, min(50, length // 10))
        for ax, field in zip(axes, ("completion_rate", "return"), strict=True):
            smooth = [_moving_average([float(r[field]) for r in c[:length]], window) for c in curves]
            mean = [statistics.fmean(col) for col in zip(*smooth, strict=True)]
            low = [min(col) for col in zip(*smooth, strict=True)]
            high = [max(col) for col in zip(*smooth, strict=True)]
            xs = list(range(length))
            ax.plot(xs, mean, label=f"{variant} ({len(curves)} seeds)")
            ax.fill_between(xs, low, high, alpha=0.15)
            ax.set_xlabel("training episode")
            ax.set_ylabel(f"{field} (moving average of {window})")
        drawn = True
    if drawn:
        axes[1].legend(fontsize=7)
        _finish(fig, path, f"{table.title}: training curves, band = min..max over training seeds")
    plt.close(fig)
    return drawn


def _sensitivity(table: TrainedTable, rows: list[Row], path: Path) -> bool:
    default = SENSITIVITY_DEFAULTS[table.name]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    drawn = False
    for n in sorted({r.n for r in rows}):
        got = sorted(
            (r for r in rows if r.n == n and r.per_train_seed),
            key=lambda r: _parameter_value(r.policy, table, default),
        )
        if not got:
            continue
        xs = [_parameter_value(r.policy, table, default) for r in got]
        for ax, k, label in ((axes[0], 0, "completion"), (axes[1], 1, "energy Wh")):
            means = [statistics.fmean(t[k] for t in r.per_train_seed) for r in got]
            stds = [
                statistics.stdev(t[k] for t in r.per_train_seed) if len(r.per_train_seed) > 1 else 0.0
                for r in got
            ]
            _band(ax, xs, means, stds, f"N = {n}")
            ax.axvline(default, color="grey", linestyle=":", linewidth=1)
            ax.set_xlabel(table.name)
            ax.set_ylabel(label)
        drawn = True
    if drawn:
        axes[0].legend()
        _finish(fig, path, f"{table.title} (band: ± std over training seeds)")
    plt.close(fig)
    return drawn


# ---- the report --------------------------------------------------------------------------


def _section(table: AnyTable, rows: list[Row], out: Path) -> str:
    if isinstance(table, EvrptwTable):
        return evrptw_section(table, out)
    if isinstance(table, DaemonParityTable):
        return daemon_parity_section(table, out)
    parts = [f"## {table.title}", ""]
    if isinstance(table, Table):
        parts.append(
            f"Seeds {_seeds(table.seeds)}; mean ± std over them; Δ and W/T/L paired with "
            f"`{table.reference}` on the same seeds. ms / epoch: the median over the seeds of the policy's "
            "CPU time in `decide()` per decision epoch (`decide_cpu_s`; — for episodes copied in from "
            "results that predate it); `benchmarks/bench_decision.py` times one decision on fixed "
            "snapshots."
        )
        parts += ["", _policy_table(table, rows)]
        if table.figure != "none":
            png = f"{table.name}.png"
            if (_bars if table.figure == "bars" else _scale)(table, rows, out / png):
                parts += ["", f"![{table.title}]({png})"]
    else:
        scenario, n = table.train
        parts.append(
            f"Trained on {scenario} N = {n} for {table.episodes} episodes with training seeds "
            f"{_seeds(table.train_seeds)}; the final checkpoint (no selection) played on seeds "
            f"{_seeds(table.seeds)}. "
            "Mean ± std over training seeds of each seed's mean."
        )
        parts.append("")
        if table.kind == "ablation":
            parts += [
                "Ratios are against the full model as the paper computes them (variant / AH-SMDP − 1); "
                "σ² is the variance of the training return over the last "
                f"{CONVERGED_FRACTION:.0%} of episodes, "
                "mean over training seeds.",
                "",
                _ablation_table(table, rows, out),
            ]
            png = f"{table.name}-training.png"
            if _curves(table, out, out / png):
                parts += ["", f"![training curves]({png})"]
        else:
            parts += ["", _sensitivity_table(table, rows)]
            png = f"{table.name}.png"
            if _sensitivity(table, rows, out / png):
                parts += ["", f"![{table.title}]({png})"]
    if table.note:
        parts += ["", table.note]
    return "\n".join(parts)


def _seeds(seeds: Sequence[int]) -> str:
    s = sorted(seeds)
    return f"{s[0]}–{s[-1]}" if s == list(range(s[0], s[-1] + 1)) and len(s) > 1 else ", ".join(map(str, s))


@dataclass(frozen=True)
class RunInfo:
    """How the sweep behind a report was run, for its header."""

    started: float  # UTC epoch seconds
    command: str  # the command as typed
    rerun: str = ""  # the command that resumes this folder, when the typed one names no --out
    full_command: str = ""  # the command for every table, when `command` ran some (--only)
    reused: int = 0  # episodes copied in from `reuse`
    reuse: Path | None = None
    ray_address: str | None = None


def _results(profile: Profile, out: Path, cache: EpisodeCache) -> tuple[list[AnyJob], list[str], float]:
    """The profile's jobs, the keys of those without a result, and the wall hours the results hold."""
    jobs = profile.jobs(out)
    missing: list[str] = []
    seconds = 0.0
    for job in jobs:
        payload = _train_payload(job.result_path(out)) if isinstance(job, TrainJob) else cache.find(job)
        if payload is None:
            missing.append(job.key)
            continue
        wall = payload.get("wall_s", payload.get("metrics", {}).get("wall_s", 0.0))
        seconds += float(wall) if isinstance(wall, int | float) else 0.0
    return jobs, missing, seconds / 3600


def _train_payload(path: Path) -> dict[str, Any] | None:
    try:
        payload = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return payload if isinstance(payload, dict) else None


def _versions_line(versions: Mapping[str, int]) -> list[str]:
    if set(versions) <= {CODE_VERSION}:
        return []
    several = "several code versions" if len(versions) > 1 else "another code version"
    return [
        f"- Built from episodes of {several}: {version_text(versions)}; this code is {CODE_VERSION} "
        '(docs/experiments.md, "Episode caches")'
    ]


def _header(
    profile: Profile, report: SweepReport, run: RunInfo, done: tuple[int, int, float], versions: Counter[str]
) -> list[str]:
    have, total, hours = done
    to_go = total - have
    command = f"- Command: `{run.command}`"
    if run.rerun and run.rerun != run.command:
        command += f" (to resume into this folder: `{run.rerun}`)"
    if run.full_command and run.full_command not in (run.command, run.rerun):
        command += f" (everything: `{run.full_command}`)"
    when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(run.started))
    header = [
        f"# Profile `{profile.name}`",
        "",
        f"{profile.description[0].upper()}{profile.description[1:]}.",
        "",
        command,
        f"- Date: {when}; code {code_version()}; machine {platform.node()} ({platform.machine()}, "
        f"{_cpus()} CPUs); backend {'ray' if run.ray_address else 'process pool'}",
        f"- This run: {report.played} jobs run, {report.skipped} already done, {len(report.failed)} failed, "
        f"in {report.wall_s:.0f} s wall; {have} of {total} jobs have results"
        + (f" ({to_go} to go: run the command again to finish)" if to_go else ""),
        f"- Compute in the results held: {hours:.1f} h of job wall time (one core each)",
        *_versions_line(versions),
    ]
    if run.reuse is not None:
        header.append(
            f"- {run.reused} episode results copied in from `{run.reuse}` (the same policy, resolved to its "
            "parameters and files; each record names the code version and commit it was played at)"
        )
    if report.failed:
        header.append(f"- Failed (logs in `failed/`): {', '.join(report.failed)}")
    return header


def write_report(profile: Profile, out: Path, report: SweepReport, run: RunInfo) -> None:
    """OUT/README.md, the figures beside it, and OUT/sweep.json."""
    out.mkdir(parents=True, exist_ok=True)
    cache = EpisodeCache(out / EPISODES)
    all_rows = {t.name: table_rows(t, out, cache) for t in profile.tables}
    jobs, missing, hours = _results(profile, out, cache)
    versions = cache.versions(j for j in jobs if not isinstance(j, TrainJob))
    header = _header(profile, report, run, (len(jobs) - len(missing), len(jobs), hours), versions)
    body = [_section(t, all_rows[t.name], out) for t in profile.tables]
    claims = claims_section(profile.name, all_rows)
    text = "\n".join(header) + "\n\n" + "\n\n".join(body + ([claims] if claims else [])) + "\n"
    (out / "README.md").write_text(text, encoding="utf-8")
    summary: dict[str, Any] = {
        "profile": profile.name,
        "command": run.command,
        "rerun": run.rerun or run.command,
        "code_version": code_version(),
        "results_code_versions": dict(sorted(versions.items())),
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(run.started)),
        "host": platform.node(),
        "backend": "ray" if run.ray_address is not None else "process-pool",
        "jobs": report.total,
        "played": report.played,
        "skipped": report.skipped,
        "reused": run.reused,
        "failed": report.failed,
        "missing": missing,
        "wall_s": report.wall_s,
        "episode_cache": cache.path.name,
        "results": sorted(j.key for j in jobs),
    }
    (out / "sweep.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")


def _cpus() -> int:
    return os.cpu_count() or 1
