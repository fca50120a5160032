"""Table 3 in Markdown and LaTeX from the grouped cases
([`group`][safe_metarl.report.collect.group])."""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from safe_metarl.report.collect import Case, task_label

#: LaTeX packages Table 3 uses, with the commands that need them
LATEX_PACKAGES = {
    "multirow": r"\multirow (the task column)",
    "amsmath": r"\boldsymbol (the header's maths)",
}


def fmt(x: float | None, digits: int = 3) -> str:
    """`x` to `digits` significant digits, the paper's style (`0.440`, `20.1`,
    `1043`); `"--"` for `None` or NaN."""
    if x is None or not math.isfinite(x):
        return "--"
    if x == 0:
        return f"{0.0:.{digits - 1}f}"
    mag = math.floor(math.log10(abs(x))) + 1
    s = f"{x:.{max(0, digits - mag)}f}"
    if math.floor(math.log10(abs(float(s)))) + 1 > mag:  # rounding added a digit: 9.996
        s = f"{x:.{max(0, digits - mag - 1)}f}"
    return s


@dataclass
class Column:
    """A table column: `key` of `eval.json`, shown as a percentage or not, and which
    direction is best (`"min"`/`"max"`)."""

    key: str
    best: str
    percent: bool = False
    spread_key: str | None = None


FUEL = Column("fuel_mean", "min", spread_key="fuel_std")
QUARTILES = (Column("fuel_q1", "min"), Column("fuel_q2", "min"), Column("fuel_q3", "min"))
RATES = (
    Column("safe_rate", "max", percent=True),
    Column("completion_rate", "max", percent=True),
    Column("safe_rate_continuous", "max", percent=True),
    Column("qp_failure_rate", "min", percent=True),
)
HEADERS_MD = ("Safe (%)", "Compl. (%)", "Safe cont. (%)", "QP fail (%)")
HEADERS_TEX = (
    r"\textbf{Safe (\%)}",
    r"\textbf{Compl.\ (\%)}",
    r"\textbf{Safe cont.\ (\%)}",
    r"\textbf{QP fail (\%)}",
)


@dataclass
class Entry:
    """A cell of the table: a displayed value, its spread (or `None`), and bold or not."""

    value: str
    spread: str | None = None
    bold: bool = False

    def md(self) -> str:
        s = self.value if self.spread is None else f"{self.value} ± {self.spread}"
        return f"**{s}**" if self.bold and self.value != "--" else s

    def tex(self, math_mode: bool = False) -> str:
        if self.value == "--":
            return "--"
        s = self.value if self.spread is None else rf"{self.value} \pm {self.spread}"
        if self.bold:
            s = rf"\mathbf{{{s}}}"
        elif self.spread is None and not math_mode:
            return s  # a plain number, as the paper's "98.8"
        return s if math_mode else f"${s}$"


def _entries(cases: list[Case], col: Column, spread: bool = True) -> list[Entry]:
    """The column's entries of one task (with their spread unless `spread=False`), with
    the best (as displayed) in bold."""
    scale = 100.0 if col.percent else 1.0
    out = []
    for c in cases:
        v, sp = c.stat(col.key, col.spread_key)
        show = spread and sp is not None
        out.append(Entry(fmt(v * scale), fmt(sp * scale) if show else None))
    shown = [float(e.value) for e in out if e.value != "--"]
    if len(shown) >= 2:
        best = min(shown) if col.best == "min" else max(shown)
        for e in out:
            e.bold = e.value != "--" and float(e.value) == best
    return out


def table_rows(groups: dict[str, list[Case]]) -> list[dict]:
    """The table's content, one dict per case (`task`, `case`, `seeds`, `fuel`,
    `quartiles` (3 entries), `rates` (4 entries), `unit`), grouped by task."""
    rows = []
    for task, cases in groups.items():
        fuel = _entries(cases, FUEL)
        quart = [_entries(cases, q, spread=False) for q in QUARTILES]
        rates = [_entries(cases, col) for col in RATES]
        units = {str(r.summary.get("fuel_unit", "")) for c in cases for r in c.records}
        for i, c in enumerate(cases):
            rows.append(
                {
                    "task": task,
                    "case": c.label,
                    "seeds": c.n_seeds,
                    "fuel": fuel[i],
                    "quartiles": [q[i] for q in quart],
                    "rates": [r[i] for r in rates],
                    "unit": " / ".join(sorted(units)),
                }
            )
    return rows


def _caption(groups: dict[str, list[Case]], tex: bool) -> str:
    by_unit: dict[str, list[str]] = {}
    for task, cases in groups.items():
        unit = str(cases[0].records[0].summary.get("fuel_unit", "?"))
        label = task_label(task)
        by_unit.setdefault(unit, []).append(_escape(label) if tex else label)
    units = "; ".join(f"{_unit(u, tex)} for {', '.join(ts)}" for u, ts in by_unit.items())
    pm, pct = (r"$\pm$", r"\%") if tex else ("±", "%")
    q = r"$[Q_1, Q_2, Q_3]$" if tex else "[Q1, Q2, Q3]"
    lq, rq = ("``", "''") if tex else ('"', '"')
    return (
        f"Performance summary. Fuel is mean {pm} std with quartiles {q} ({units}); with one "
        f"seed the spread is over the bank's episodes, with several every column is the mean "
        f"{pm} std across seeds of the per-seed values (quartiles: their mean). "
        f"{lq}Safe{rq} is the {pct} of safe episodes (checked at the samples), {lq}Safe "
        f"cont.{rq} also between samples; {lq}Compl.{rq} is the docking-success rate "
        f"(docking) or the mean surface coverage (inspection); {lq}QP fail{rq} the {pct} of "
        f"episodes with a failed safety QP. Best value per column within each task in bold."
    )


def _unit(u: str, tex: bool) -> str:
    if u == "g0*s":
        return r"$g_0\,$s" if tex else "g0·s"
    return _escape(u) if tex else u.replace("*", "·")


def _escape(s: str) -> str:
    for a, b in (("\\", r"\textbackslash{}"), ("_", r"\_"), ("%", r"\%"), ("&", r"\&")):
        s = s.replace(a, b)
    return s


def table_markdown(groups: dict[str, list[Case]]) -> str:
    """Table 3 as a GitHub-flavoured Markdown table (bold as `**...**`)."""
    head = ["Task", "Case", "Seeds", "Fuel μ ± σ", "[Q1, Q2, Q3]", *HEADERS_MD]
    lines = [
        "# Table 3: performance summary",
        "",
        _caption(groups, tex=False),
        "",
        "| " + " | ".join(head) + " |",
        "|" + "|".join(["---", "---", "--:", "--:", ":-:", *[":-:"] * len(HEADERS_MD)]) + "|",
    ]
    last = None
    for r in table_rows(groups):
        task = ""
        if r["task"] != last:
            task = f"{task_label(r['task'])} ({_unit(r['unit'], False)})"
            last = r["task"]
        q = "[" + ", ".join(e.md() for e in r["quartiles"]) + "]"
        cells = [task, r["case"], str(r["seeds"]), r["fuel"].md(), q, *[e.md() for e in r["rates"]]]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def table_latex(groups: dict[str, list[Case]]) -> str:
    r"""Table 3 as LaTeX in the paper's layout; its comment header lists the packages it
    needs (`LATEX_PACKAGES`)."""
    lines = [
        "% generated by `python -m safe_metarl.report`; the preamble needs:",
        *(f"%   \\usepackage{{{pkg}}}  % {why}" for pkg, why in LATEX_PACKAGES.items()),
        r"\begin{table*}[hbt]",
        r"\centering",
        r"\footnotesize",
        r"\setlength{\tabcolsep}{5pt}",
        r"\renewcommand{\arraystretch}{1.15}",
        r"\caption{" + _caption(groups, tex=True) + "}",
        r"\label{tab:coop_uncoop_summary}",
        r"\begin{tabular}{@{}l l c r c c c c c@{}}",
        r"\hline",
        " & ".join(
            [
                r"\textbf{Task}",
                r"\textbf{Case}",
                r"\textbf{Seeds}",
                r"$\boldsymbol{\mu \pm \sigma}$",
                r"$\boldsymbol{[Q_1,\,Q_2,\,Q_3]}$",
                *HEADERS_TEX,
            ]
        )
        + r" \\",
        r"\hline",
    ]
    rows = table_rows(groups)
    for task, cases in groups.items():
        lines.append(rf"\multirow{{{len(cases)}}}{{*}}{{{_escape(task_label(task))}}}")
        for r in (r for r in rows if r["task"] == task):
            q = "$[" + r",\,".join(e.tex(math_mode=True) for e in r["quartiles"]) + "]$"
            if all(e.value == "--" for e in r["quartiles"]):
                q = "--"
            cells = [
                _escape(r["case"]),
                str(r["seeds"]),
                r["fuel"].tex(),
                q,
                *[e.tex() for e in r["rates"]],
            ]
            lines.append("& " + " & ".join(cells) + r" \\")
        lines.append(r"\hline")
    lines += [r"\end{tabular}", r"\end{table*}"]
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------ beside the paper's
#: the paper's Table 3 as data (`report/paper_table3.csv`, shipped with the package)
PAPER_TABLE = Path(__file__).with_name("paper_table3.csv")


def paper_rows(path: Path = PAPER_TABLE) -> dict[tuple[str, str], dict]:
    """`{(task label, "Mamba2+PPO"): row}` of the paper's Table 3 (percentages as given)."""
    out = {}
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            vals = {k: (float(v) if v not in ("", None) else None) for k, v in row.items()
                    if k not in ("task", "backbone", "algo")}  # fmt: skip
            out[(row["task"], f"{row['backbone']}+{row['algo']}")] = vals
    return out


def _per_seed(case: Case, key: str, scale: float = 1.0) -> str:
    v = case.values(key)
    v = v[np.isfinite(v)]
    return "--" if v.size == 0 else fmt(float(v.mean()) * scale)


def table_vs_paper(groups: dict[str, list[Case]], paper: dict | None = None) -> str:
    """Our Table 3 beside the paper's, cell by cell, with each cell's frames and wall time.

    Ours: the mean across seeds (fuel in our unit, shown with the task; the paper's is
    N·s for cruise control and m/s otherwise). A paper cell we did not
    run shows "not run"; a cell of ours the paper does not have (the MLP, the fixed gains)
    shows "--" on the paper's side.
    """
    paper = paper_rows() if paper is None else paper
    lines = [
        "| Task | Case | Seeds | Frames / seed | Train min / seed | Fuel ours | Fuel paper "
        "| Safe % ours | Safe % paper | Compl. % ours | Compl. % paper |",
        "|---|---|--:|--:|--:|--:|--:|--:|--:|--:|--:|",
    ]
    seen = set()
    tasks = list(groups)
    tasks += [t for t in dict.fromkeys(k[0] for k in paper) if t not in
              {task_label(x) for x in groups}]  # fmt: skip
    for task in tasks:
        label = task_label(task) if task in groups else task
        cases = groups.get(task, [])
        units = {r.summary.get("fuel_unit") for c in cases for r in c.records} - {None}
        shown = f"{label} ({_unit(units.pop(), False)})" if len(units) == 1 else label
        for c in cases:
            p = paper.get((label, c.label), {})
            seen.add((label, c.label))
            lines.append(
                f"| {shown} | {c.label} | {c.n_seeds} | {_per_seed(c, 'frames')} "
                f"| {_per_seed(c, 'train_seconds', 1 / 60)} | {_per_seed(c, 'fuel_mean')} "
                f"| {fmt(p.get('fuel_mean'))} | {_per_seed(c, 'safe_rate', 100)} "
                f"| {fmt(p.get('safe_pct'))} | {_per_seed(c, 'completion_rate', 100)} "
                f"| {fmt(p.get('completion_pct'))} |"
            )
        for (t, case), p in paper.items():
            if t == label and (t, case) not in seen:
                seen.add((t, case))
                lines.append(
                    f"| {shown} | {case} | not run | | | | {fmt(p.get('fuel_mean'))} | "
                    f"| {fmt(p.get('safe_pct'))} | | {fmt(p.get('completion_pct'))} |"
                )
    return "\n".join(lines) + "\n"
