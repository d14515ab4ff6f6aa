"""The paper's reported figures beside ours, claim by claim, with a plain verdict.

Each claim names the paper's figure (its §4 text, Table 2), what our `paper` profile
measured for the same comparison, and whether the claim's *ordering* holds here. The
paper's absolute numbers come from its own simulator, energy model and units, so only
orderings and relative sizes are compared; a claim whose rows are not all played says so.
"""

from __future__ import annotations

import itertools
import statistics
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from experiments.rows import Row
from policies.sim.paired import PairedComparison

Rows = Mapping[str, Sequence[Row]]


@dataclass(frozen=True)
class Claim:
    paper: str  # what the paper reports
    # (ours, holds: None when the run cannot judge it) or None when its rows are not played
    measure: Callable[[Rows], tuple[str, bool | None] | None]


def _get(rows: Rows, table: str, scenario: str, n: int, policy: str) -> Row | None:
    for row in rows.get(table, ()):
        if (row.scenario, row.n, row.policy) == (scenario, n, policy) and (
            row.per_train_seed or row.complete
        ):
            return row
    return None


def _trained_mean(row: Row, k: int) -> float:
    return statistics.fmean(t[k] for t in row.per_train_seed)


def _complete_trained(row: Row | None, rows: Rows, table: str) -> bool:
    return (
        row is not None
        and len(row.per_train_seed) > 0
        and all(len(r.per_train_seed) == len(row.per_train_seed) for r in rows.get(table, ()))
    )


def _baseline_makespan(rows: Rows) -> tuple[str, bool] | None:
    mappo = _get(rows, "scenarios", "baseline", 10, "mappo")
    ours = _get(rows, "scenarios", "baseline", 10, "pretrained")
    if mappo is None or ours is None:
        return None
    m, a = mappo.mean("makespan_s") / 60, ours.mean("makespan_s") / 60
    return f"MAPPO {m:.1f} min, AH-SMDP {a:.1f} min", m < a


def _temporal_completion(rows: Rows) -> tuple[float, float, float] | None:
    got = [_get(rows, "scenarios", "temporal", 10, p) for p in ("pretrained", "mappo", "ippo")]
    if any(r is None for r in got):
        return None
    a, m, i = (r.mean("completion_rate") for r in got if r is not None)
    return a, m, i


def _temporal(rows: Rows) -> tuple[str, bool] | None:
    got = _temporal_completion(rows)
    if got is None:
        return None
    a, m, i = got
    return f"AH-SMDP {a:.1%}, MAPPO {m:.1%}, independent PPO {i:.1%}", a > m and a > i


def _temporal_mappo(rows: Rows) -> tuple[str, bool] | None:
    got = _temporal_completion(rows)
    if got is None:
        return None
    _, m, i = got
    return f"MAPPO {m:.1%}, independent PPO {i:.1%}", m > i


def _zero_failures(rows: Rows) -> tuple[str, bool] | None:
    row = _get(rows, "scenarios", "multi_constraint", 10, "pretrained")
    if row is None:
        return None
    failed = sum(m.tasks_failed for m in row.episodes)
    lost = sum(m.vehicles_lost for m in row.episodes)
    return (
        f"{failed} failed tasks, {lost} vehicles lost over {len(row.episodes)} episodes",
        failed == 0 and lost == 0,
    )


def _n50(rows: Rows) -> tuple[str, bool] | None:
    mappo = _get(rows, "scale", "multi_constraint", 50, "mappo")
    ours = _get(rows, "scale", "multi_constraint", 50, "pretrained")
    if mappo is None or ours is None:
        return None
    mc, ac = mappo.mean("completion_rate"), ours.mean("completion_rate")
    me, ae = mappo.mean("energy_wh"), ours.mean("energy_wh")
    text = (
        f"MAPPO {mc:.1%} / {me:.0f} Wh, AH-SMDP {ac:.1%} / {ae:.0f} Wh ({100 * (ae / me - 1):+.0f} % energy)"
    )
    return text, abs(mc - ac) <= 0.02 and ae < me


def _n50_collapse(rows: Rows) -> tuple[str, bool] | None:
    got = [_get(rows, "scale", "multi_constraint", 50, p) for p in ("ippo", "ga")]
    if any(r is None for r in got):
        return None
    i, g = (r.mean("completion_rate") for r in got if r is not None)
    return f"independent PPO {i:.1%}, GA {g:.1%}", i < 0.05 and g < 0.05


def _decision_time(rows: Rows) -> tuple[str, bool | None] | None:
    row = _get(rows, "scale", "multi_constraint", 50, "pretrained")
    if row is None or row.decision_ms is None:
        return None
    return (
        f"{row.decision_ms:.2f} ms of CPU per decision epoch at N = 50 (median over seeds)",
        row.decision_ms < 1.0,
    )


ABLATION_ORDER = ("ahsmdp", "h-smdp", "ah-mdp", "a-smdp")


def _seed_count(rows: Sequence[Row | None]) -> str:
    first = next((r for r in rows if r is not None), None)
    k = len(first.per_train_seed) if first is not None else 0
    return f"{k} training seed{'s' if k != 1 else ''}"


def _ablation_completion(rows: Rows) -> tuple[str, bool] | None:
    got = [_get(rows, "ablations", "multi_constraint", 10, v) for v in ABLATION_ORDER]
    if not all(_complete_trained(r, rows, "ablations") for r in got):
        return None
    values = [_trained_mean(r, 0) for r in got if r is not None]
    text = ", ".join(f"{v} {c:.1%}" for v, c in zip(ABLATION_ORDER, values, strict=True))
    return f"{text} ({_seed_count(got)})", all(a > b for a, b in itertools.pairwise(values))


def _ablation_energy(rows: Rows) -> tuple[str, bool] | None:
    got = [_get(rows, "ablations", "multi_constraint", 10, v) for v in ABLATION_ORDER]
    if not all(_complete_trained(r, rows, "ablations") for r in got):
        return None
    energy = [_trained_mean(r, 1) for r in got if r is not None]
    text = ", ".join(
        f"{v} {100 * (e / energy[0] - 1):+.0f} %" for v, e in zip(ABLATION_ORDER[1:], energy[1:], strict=True)
    )
    return f"{text} ({_seed_count(got)})", all(e > energy[0] for e in energy[1:])


def _trend(rows: Rows, table: str, n: int, low: str, high: str, k: int) -> tuple[float, float] | None:
    a, b = _get(rows, table, "multi_constraint", n, low), _get(rows, table, "multi_constraint", n, high)
    if (
        not (_complete_trained(a, rows, table) and _complete_trained(b, rows, table))
        or a is None
        or b is None
    ):
        return None
    return _trained_mean(a, k), _trained_mean(b, k)


def _kappa(rows: Rows) -> tuple[str, bool] | None:
    comp = _trend(rows, "kappa_e", 10, "kappa_e=2", "kappa_e=11", 0)
    energy = _trend(rows, "kappa_e", 10, "kappa_e=2", "kappa_e=11", 1)
    if comp is None or energy is None:
        return None
    text = (
        f"κ_e 2 → 11 at N = 10: completion {comp[0]:.3f} → {comp[1]:.3f}, "
        f"energy {energy[0]:.0f} → {energy[1]:.0f} Wh"
    )
    return text, comp[1] < comp[0] and energy[1] < energy[0]


def _rho(rows: Rows) -> tuple[str, bool] | None:
    comp = _trend(rows, "rho_threshold", 10, "ahsmdp", "rho_threshold=0.8", 0)
    energy = _trend(rows, "rho_threshold", 50, "ahsmdp", "rho_threshold=0.8", 1)
    if comp is None or energy is None:
        return None
    text = (
        f"ρ_threshold 0.6 → 0.8: completion at N = 10 {comp[0]:.3f} → {comp[1]:.3f}, "
        f"energy at N = 50 {energy[0]:.0f} → {energy[1]:.0f} Wh"
    )
    return text, comp[1] < comp[0] and energy[1] > energy[0]


PAPER_CLAIMS = (
    Claim(
        "Baseline scenario: MAPPO's makespan (13.5 min) is shorter than AH-SMDP's (17.8 min)",
        _baseline_makespan,
    ),
    Claim(
        "Temporal scenario: AH-SMDP (98.7 %) completes more than MAPPO (70.2 %) and PPO (60.5 %)", _temporal
    ),
    Claim("Temporal scenario: MAPPO (70.2 %) completes more than independent PPO (60.5 %)", _temporal_mappo),
    Claim("Multi-constraint scenario: AH-SMDP records zero task failures", _zero_failures),
    Claim("N = 50: MAPPO and AH-SMDP both 84.0 %, at 2228 against 1590 energy units (−29 %)", _n50),
    Claim("N = 50: independent PPO and GA complete below 5 %", _n50_collapse),
    Claim("AH-SMDP decides in about 0.48 ms at N = 50 (read here: under 1 ms)", _decision_time),
    Claim(
        "Table 2 completion: AH-SMDP 100 % > H-SMDP 85 % > AH-MDP 70 % > A-SMDP 65 %", _ablation_completion
    ),
    Claim(
        "Table 2 energy: every ablation draws more (H-SMDP +85 %, A-SMDP +140 %, AH-MDP +180 %)",
        _ablation_energy,
    ),
    Claim("Fig. 10a: a larger κ_e lowers both energy and completion at N = 10", _kappa),
    Claim("Fig. 10b: ρ_threshold above 0.6 lowers completion at N = 10 and raises energy at N = 50", _rho),
)


def _behind(rows: Rows) -> list[str]:
    """Every (setting, baseline) whose completion is above AH-SMDP's with the interval above 0."""
    out = []
    for table in ("scenarios", "scale"):
        for row in rows.get(table, ()):
            ref = _get(rows, table, row.scenario, row.n, "pretrained")
            if row.policy == "pretrained" or ref is None or not row.complete or row.seeds != ref.seeds:
                continue
            d = PairedComparison(
                row.policy, "pretrained", row.scenario, row.n, row.seeds, row.episodes, ref.episodes
            ).completion_diff
            if d.low > 0:
                out.append(
                    f"{row.scenario} N = {row.n}: `{row.policy}` {d.mean:+.3f} [{d.low:+.3f}, {d.high:+.3f}]"
                )
    return sorted(set(out))


WHY_BEHIND = (
    "Why: the AH-SMDP allocation (QMIX over task slots) adds little over greedy once greedy may also fly "
    "fast (`greedy+micro:pretrained`, issue 12's diagnosis: a macro reward dominated by policy-independent "
    "costs, γ = 0.999/s, a global state without task positions or deadlines), while the rolling-horizon "
    "solvers plan every vehicle's route against the time windows and the battery at every epoch. The "
    "shipped default, `distilled:micro=pretrained`, learns the solver's allocation and keeps AH-SMDP's micro "
    "level: it is the learned policy that stands against the solver (docs/distilled.md)."
)


def claims_section(profile: str, rows: Rows) -> str:
    if profile != "paper":
        return ""
    lines = [
        "## The paper's claims on this simulator",
        "",
        "The paper's figures come from its own simulator and energy units, so what is compared is the "
        "ordering each claim makes. `pretrained` is AH-SMDP as trained here. Five seeds per row: "
        "docs/baselines.md has the same policies on 30 seeds, with tighter intervals.",
        "",
        "| the paper reports | here | holds? |",
        "|---|---|---|",
    ]
    for claim in PAPER_CLAIMS:
        got = claim.measure(rows)
        if got is None:
            lines.append(f"| {claim.paper} | (not all played yet) | — |")
        else:
            verdict = "see the benchmark" if got[1] is None else ("yes" if got[1] else "**no**")
            lines.append(f"| {claim.paper} | {got[0]} | {verdict} |")
    behind = _behind(rows)
    lines += ["", "### Where AH-SMDP falls behind a baseline", ""]
    if behind:
        lines += [
            "Completion above AH-SMDP's, paired on the same seeds, 95 % interval above 0:",
            "",
            *[f"- {b}" for b in behind],
            "",
            WHY_BEHIND,
        ]
    else:
        lines.append("Nowhere among the rows played so far.")
    return "\n".join(lines)
