"""The seed study: backbones compared across training seeds (`seeds.md` of the report).

For every task and algorithm where at least two backbones have two or more seeds, one
table of the per-seed values and their mean ± sample std (`ddof=1`) of completion,
continuous safety and fuel, and one table comparing a reference backbone (Mamba2, the
paper's, where it has seeds) with each other backbone: the difference of the means,
Welch's t with its Welch-Satterthwaite degrees of freedom and two-sided p-value, and the
difference in units of the seeds' spread (the difference over the root mean square of
the two sample stds). With three seeds these are indicative, not a test at a stated
level; the page says so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from safe_metarl.modules.registry import backbone_display
from safe_metarl.report.collect import ALGO_LABELS, FIXED, Case, task_label
from safe_metarl.report.tables import fmt

#: the backbone the others are compared with (the paper's), where it has seeds
REFERENCE = "mamba2"


@dataclass(frozen=True)
class Metric:
    """A compared quantity: `key` of `eval.json`, its table label, its axis label in the
    figure (fuel's unit is the task's), and `scale` to display (100 for a rate in %)."""

    key: str
    label: str
    axis: str
    scale: float = 1.0


METRICS = (
    Metric("completion_rate", "Compl. (%)", "completion (%)", 100.0),
    Metric("safe_rate_continuous", "Safe cont. (%)", "safe, continuous (%)", 100.0),
    Metric("fuel_mean", "Fuel", "fuel per episode"),
)


@dataclass(frozen=True)
class Comparison:
    """`a` against `b` on one metric, across seeds (display units).

    Attributes:
        diff: mean of `a` minus mean of `b`.
        t: Welch's t (NaN where both spreads are 0 and the means differ, or fewer
            than two seeds on a side; 0 where everything is equal).
        dof: Welch-Satterthwaite degrees of freedom (NaN where t is).
        p: two-sided p-value of t (NaN where t is).
        in_spread: `diff` over the root mean square of the two sample stds (NaN where
            both are 0).
    """

    diff: float
    t: float
    dof: float
    p: float
    in_spread: float


def _finite(v: np.ndarray) -> np.ndarray:
    return v[np.isfinite(v)]


def welch(a: np.ndarray, b: np.ndarray) -> Comparison:
    """Compare the seeds' values `a` and `b` (NaNs dropped; see `Comparison`)."""
    a, b = _finite(np.asarray(a, float)), _finite(np.asarray(b, float))
    nan = math.nan
    if a.size == 0 or b.size == 0:
        return Comparison(nan, nan, nan, nan, nan)
    diff = float(a.mean() - b.mean())
    if a.size < 2 or b.size < 2:
        return Comparison(diff, nan, nan, nan, nan)
    va, vb = float(a.var(ddof=1)), float(b.var(ddof=1))
    rms = math.sqrt((va + vb) / 2)
    in_spread = diff / rms if rms > 0 else nan
    se2 = va / a.size + vb / b.size
    if se2 == 0:
        zero = diff == 0
        return Comparison(diff, 0.0 if zero else nan, nan, 1.0 if zero else nan, in_spread)
    from scipy import stats

    t = diff / math.sqrt(se2)
    dof = se2**2 / ((va / a.size) ** 2 / (a.size - 1) + (vb / b.size) ** 2 / (b.size - 1))
    p = float(2 * stats.t.sf(abs(t), dof))
    return Comparison(diff, float(t), float(dof), p, in_spread)


def studied(cases: list[Case]) -> list[Case]:
    """The learned cases with two or more seeds (the fixed gains are not a seed study)."""
    return [c for c in cases if c.algo != FIXED and c.n_seeds >= 2]


def seed_groups(groups: dict[str, list[Case]]) -> list[tuple[str, str, list[Case]]]:
    """`[(task, algo, cases), ...]` where at least two backbones have two or more seeds."""
    out = []
    for task, cases in groups.items():
        multi = studied(cases)
        for algo in dict.fromkeys(c.algo for c in multi):
            sub = [c for c in multi if c.algo == algo]
            if len(sub) >= 2:
                out.append((task, algo, sub))
    return out


def seed_values(case: Case, m: Metric) -> np.ndarray:
    """`(n_seeds,)` the seeds' values of `m` in display units (NaN where missing)."""
    return case.values(m.key) * m.scale


def _mean_std(case: Case, m: Metric) -> str:
    """The seeds' mean ± sample std as the table shows it (`Case.stat`, scaled)."""
    mean, std = case.stat(m.key)
    if not math.isfinite(mean):
        return "--"
    return fmt(mean * m.scale) + ("" if std is None else f" ± {fmt(std * m.scale)}")


def _seed_list(case: Case, m: Metric) -> str:
    return ", ".join(fmt(float(x)) for x in seed_values(case, m))


def _num(x: float, digits: int = 2) -> str:
    return "--" if not math.isfinite(x) else f"{x:+.{digits}f}"


def _signed(x: float) -> str:
    """A difference to three significant digits, with its sign (`+6.33`, `-0.0812`)."""
    if not math.isfinite(x):
        return "--"
    return ("-" if x < 0 else "+") + fmt(abs(x))


def _p(x: float) -> str:
    return "--" if not math.isfinite(x) else (f"{x:.3f}" if x >= 0.001 else "<0.001")


def _backbone(case: Case) -> str:
    return backbone_display(case.backbone)[1]


def metrics_of(cases: list[Case]) -> list[Metric]:
    """The metrics some case reports (inspection and docking have completion; cruise not)."""
    return [m for m in METRICS if any(np.isfinite(c.values(m.key)).any() for c in cases)]


def seed_table(task: str, algo: str, cases: list[Case]) -> str:
    """One task and algorithm: per-seed values, mean ± std, and the comparison with
    `REFERENCE` (where it is among `cases`)."""
    metrics = metrics_of(cases)
    units = sorted({str(r.summary.get("fuel_unit", "")) for c in cases for r in c.records} - {""})
    fuel = f"Fuel ({' / '.join(units)})" if units else "Fuel"
    labels = [fuel if m.key == "fuel_mean" else m.label for m in metrics]
    lines = [
        f"### {task_label(task)}, {ALGO_LABELS.get(algo, algo.upper())}",
        "",
        "Each cell lists the seeds' values in the order of the Seeds column, then their "
        "mean ± sample std.",
        "",
        "| Backbone | Seeds | " + " | ".join(labels) + " |",
        "|---|---|" + "---|" * len(metrics),
    ]
    for c in cases:
        cells = [f"{_seed_list(c, m)} (**{_mean_std(c, m)}**)" for m in metrics]
        its = ", ".join(str(r.seed) for r in c.records)
        lines.append(f"| {_backbone(c)} | {its} | " + " | ".join(cells) + " |")
    ref = next((c for c in cases if c.backbone == REFERENCE), None)
    if ref is not None and len(cases) > 1:
        name = _backbone(ref)
        lines += [
            "",
            f"{name} against each other backbone: Δ is {name}'s mean minus the other's (for "
            "fuel, negative is less), t Welch's (its degrees of freedom), p two-sided, and "
            "Δ / spread the difference over the root mean square of the two seed stds.",
            "",
            f"| Against | Quantity | {name} | Other | Δ | t (dof) | p | Δ / spread |",
            "|---|---|--:|--:|--:|--:|--:|--:|",
        ]
        for c in cases:
            if c is ref:
                continue
            for m, lab in zip(metrics, labels, strict=True):
                w = welch(seed_values(ref, m), seed_values(c, m))
                dof = "" if not math.isfinite(w.dof) else f" ({w.dof:.1f})"
                lines.append(
                    f"| {_backbone(c)} | {lab} | {_mean_std(ref, m)} "
                    f"| {_mean_std(c, m)} | {_signed(w.diff)} | {_num(w.t)}{dof} "
                    f"| {_p(w.p)} | {_num(w.in_spread)} |"
                )
    return "\n".join(lines) + "\n"


def seeds_markdown(groups: dict[str, list[Case]]) -> str:
    """`seeds.md`: the seed study of every task and algorithm that has one, or a line
    saying none has (so the page always builds)."""
    found = seed_groups(groups)
    head = (
        "Backbones compared across training seeds, on the same evaluation bank. With two or "
        "three seeds per backbone Welch's t and its p are indicative, not a test at a stated "
        "level.\n\n"
    )
    if not found:
        return head + "No task has two backbones with two or more seeds yet.\n"
    return head + "\n".join(seed_table(t, a, cs) for t, a, cs in found)
