"""The paper's Table 3 and figures from evaluation outputs: `python -m safe_metarl.report`.

Usage:

```
python -m safe_metarl.report outputs --out report
python -m safe_metarl.report outputs/ppo outputs/eval/fixed --out report --trajectories 10
python -m safe_metarl.report outputs --out paper --format pdf
```

Every `eval.json` under the given directories (searched recursively) is one evaluation:
a training run (`outputs/<algo>/<backbone>/<task>/seed<k>/`, with `config.yaml`) or a
fixed-gain baseline (`outputs/eval/fixed/<task>/`, `algo: fixed`). Evaluations of the
same task, algorithm and backbone are the seeds of one *case* (a row of the table).
Written into `--out` (default `report/`):

* `table3.md` and `table3.tex`: the paper's Table 3 layout, rows grouped by task, one
  row per case: fuel mean ± std, quartiles `[Q1, Q2, Q3]`, safe %, completion % (`--`
  where the task has none), and two columns the paper lacks: safe % checked between samples
  too (`safe_continuous`) and QP-failure %. With one seed, fuel's ± is the spread over the
  bank's episodes; with several, every column is the mean ± std (`ddof=1`) across seeds of
  the per-seed values (quartiles: their mean across seeds) and `Seeds` counts them. The
  best value of each column within a task (lowest fuel and QP-failure %, highest safe and
  completion %), compared as displayed, is in bold where a task has two or more cases.
* `traj_<task>_<algo>.<format>`: the paper's trajectory panels from `trajectories.npz`
  (`python -m safe_metarl.evaluate ... save_trajectories=true`), one column per backbone
  (the lowest seed that has trajectories): cruise control: the `(d, v)` phase plane
  coloured by thrust, the headway margin $h(t)$, the CLF $V(t)$; docking: the `XY` path
  with the line-of-sight cone at the start and the end, $h(t)$, $V(t)$; inspection: the
  `XY` path over the keep-in annulus, the three barriers over time, coverage over time.
  Cases without trajectories are skipped with a printed note.
* `scatter_<task>.<format>`: fuel against safe % of every case, coloured by completion %,
  marker by algorithm; and `scatter_cooperative` / `scatter_adversarial`: all cases of
  the cooperative (adversarial) tasks, as the paper's Figs. 3 and 4, with **one panel per
  task** so that every fuel axis has one unit ($g_0$ s for cruise control, m/s for the
  spacecraft), colour by backbone and marker by algorithm.

Figures are paper-ready: `--format png|pdf|svg` (SVG keeps its text as text), `--dpi N`
(default 200) for raster output, axis labels in words with their units (barriers by what
they measure, e.g. "keep-in distance $h$ (m)", and $V$ with its unit), panels lettered
(a), (b), ..., and one legend below the panels that explains every line and marker and
never covers data. `table3.tex` lists the LaTeX packages it needs in its comment header
(`LATEX_PACKAGES`: multirow, amsmath).

Numbers use three significant digits, as the paper. Only numpy and matplotlib (Agg, no
display) are used.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from safe_metarl.errors import ConfigError, exits_on_config_error

#: task name -> the table's row-group label, in the paper's order
TASK_LABELS = {
    "cruise": "Cruise Control",
    "docking": "Cooperative Docking",
    "inspection": "Cooperative Inspection",
    "docking_adversarial": "Adversarial Docking",
    "inspection_adversarial": "Adversarial Inspection",
}
COOPERATIVE = ("cruise", "docking", "inspection")
ADVERSARIAL = ("docking_adversarial", "inspection_adversarial")
BACKBONE_LABELS = {"lstm": "LSTM", "gru": "GRU", "mamba2": "Mamba2", "mlp": "MLP"}
ALGO_LABELS = {"ppo": "PPO", "sac": "SAC"}
FIXED = "fixed"
FIXED_LABEL = "Fixed ICCBF"
#: LaTeX packages Table 3 uses, with the commands that need them
LATEX_PACKAGES = {
    "multirow": r"\multirow (the task column)",
    "amsmath": r"\boldsymbol (the header's maths)",
}
#: figure file formats `report` writes (`--format`)
FORMATS = ("png", "pdf", "svg")
#: barrier name (a system's `barrier_names`) -> (what it measures, in words; its unit)
BARRIER_LABELS = {
    "headway": ("headway margin", "m"),
    "los_cone": ("line-of-sight cone margin", "-"),
    "keep_out": ("keep-out distance", "m"),
    "keep_in": ("keep-in distance", "m"),
    "sun": ("Sun-exclusion angle", "rad"),
}
#: task family -> unit of its CLF `V`
CLF_UNITS = {"cruise": "m²/s²", "docking": "m²/s²"}
#: keys every eval.json must have
REQUIRED = ("task", "algo", "backbone", "fuel_mean", "fuel_std", "fuel_q1", "fuel_q2", "fuel_q3")
REQUIRED_RATES = ("safe_rate",)


# ----------------------------------------------------------------------------- collecting
@dataclass
class EvalRecord:
    """One `eval.json`: a seed of a case.

    Attributes:
        path: the `eval.json` file.
        summary: its contents.
        seed: the training seed (`config.yaml`'s `seed`, else `seed<k>` in the
            directory name); `None` for the fixed baseline or when unknown.
    """

    path: Path
    summary: dict
    seed: int | None = None

    @property
    def task(self) -> str:
        return str(self.summary["task"])

    @property
    def algo(self) -> str:
        return str(self.summary["algo"])

    @property
    def backbone(self) -> str:
        return str(self.summary["backbone"])

    @property
    def trajectories(self) -> Path | None:
        """`trajectories.npz` beside the `eval.json`, if it was written."""
        p = self.path.parent / "trajectories.npz"
        return p if p.is_file() else None


def _seed_of(run_dir: Path) -> int | None:
    cfg = run_dir / "config.yaml"
    if cfg.is_file():
        from omegaconf import OmegaConf

        seed = OmegaConf.load(cfg).get("seed")
        if seed is not None:
            return int(seed)
    m = re.fullmatch(r"seed(\d+)", run_dir.name)
    return int(m.group(1)) if m else None


def load_record(path: Path) -> EvalRecord:
    """Read one `eval.json`; errors name the file and what is wrong with it."""
    try:
        summary = json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(summary, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(summary).__name__}")
    missing = [k for k in (*REQUIRED, *REQUIRED_RATES) if k not in summary]
    if missing:
        raise ValueError(f"{path}: missing keys {missing} (is it an evaluate eval.json?)")
    seed = None if summary["algo"] == FIXED else _seed_of(Path(path).parent)
    return EvalRecord(Path(path), summary, seed)


def collect(dirs: Sequence[str | Path]) -> list[EvalRecord]:
    """Every `eval.json` under `dirs` (recursively; a directory may also be the file).

    Raises:
        FileNotFoundError: a directory does not exist, or none holds an `eval.json`.
        ValueError: an `eval.json` is malformed, or two files claim the same task,
            algorithm, backbone and seed.
    """
    if not dirs:
        raise ValueError("give at least one directory to search for eval.json")
    found: dict[Path, EvalRecord] = {}
    searched = []
    for d in map(Path, dirs):
        if not d.exists():
            raise FileNotFoundError(f"{d} does not exist")
        paths = [d] if d.is_file() else sorted(d.rglob("eval.json"))
        searched.append(str(d / "**" / "eval.json") if d.is_dir() else str(d))
        for p in paths:
            found.setdefault(p.resolve(), load_record(p))  # the same file given twice: once
    if not found:
        raise FileNotFoundError(
            "no eval.json found; searched " + ", ".join(searched) + " (run "
            "`python -m safe_metarl.evaluate` first, or point at the run directories)"
        )
    records = sorted(found.values(), key=lambda r: str(r.path))
    seen: dict[tuple, Path] = {}
    for r in records:
        k = (r.task, r.algo, r.backbone, r.seed)
        if k in seen:
            raise ValueError(
                f"two evaluations of task={r.task} algo={r.algo} backbone={r.backbone} "
                f"seed={r.seed}: {seen[k]} and {r.path}; pass directories that hold each once"
            )
        seen[k] = r.path
    return records


# ----------------------------------------------------------------------------- statistics
def _order(key: str, known: Sequence[str]) -> tuple[int, str]:
    return (known.index(key) if key in known else len(known), key)


@dataclass
class Case:
    """The evaluations of one task, algorithm and backbone (one per seed): a table row."""

    task: str
    algo: str
    backbone: str
    records: list[EvalRecord] = field(default_factory=list)

    @property
    def label(self) -> str:
        """`"Mamba2+PPO"`, or `"Fixed ICCBF"` for the baseline."""
        if self.algo == FIXED:
            return FIXED_LABEL
        b = BACKBONE_LABELS.get(self.backbone, self.backbone)
        return f"{b}+{ALGO_LABELS.get(self.algo, self.algo.upper())}"

    @property
    def n_seeds(self) -> int:
        return len(self.records)

    def values(self, key: str) -> np.ndarray:
        """`(n_seeds,)` float: `key` of every seed (NaN where missing or null)."""
        vals = [r.summary.get(key) for r in self.records]
        return np.array([np.nan if v is None else float(v) for v in vals], dtype=np.float64)

    def stat(self, key: str, spread_key: str | None = None) -> tuple[float, float | None]:
        """`(value, spread)` of a metric as the table shows it.

        One seed: its value and, if given, `spread_key` (fuel's std over episodes).
        Several seeds: the mean across seeds and their sample std (`ddof=1`). The value
        is NaN where no seed reports the metric.
        """
        v = self.values(key)
        ok = v[np.isfinite(v)]
        if ok.size == 0:
            return math.nan, None
        if self.n_seeds == 1:
            spread = None if spread_key is None else self.values(spread_key)[0]
            return float(ok[0]), (None if spread is None or not np.isfinite(spread) else spread)
        return float(ok.mean()), (float(ok.std(ddof=1)) if ok.size > 1 else None)

    @property
    def trajectory_record(self) -> EvalRecord | None:
        """The record of the lowest seed that saved trajectories (`None`: no seed did)."""
        with_traj = [r for r in self.records if r.trajectories is not None]
        return min(with_traj, key=lambda r: -1 if r.seed is None else r.seed, default=None)


def group(records: Iterable[EvalRecord]) -> dict[str, list[Case]]:
    """`{task: [Case, ...]}`: tasks in the paper's order, then the fixed baseline and the
    cases by backbone (LSTM, GRU, Mamba2, MLP) and algorithm (PPO, SAC), seeds ascending."""
    cases: dict[tuple, Case] = {}
    for r in records:
        k = (r.task, r.algo, r.backbone)
        cases.setdefault(k, Case(*k)).records.append(r)
    for c in cases.values():
        c.records.sort(key=lambda r: -1 if r.seed is None else r.seed)
    out: dict[str, list[Case]] = {}
    for task in sorted({k[0] for k in cases}, key=lambda t: _order(t, list(TASK_LABELS))):
        rows = [c for k, c in cases.items() if k[0] == task]
        rows.sort(
            key=lambda c: (
                c.algo != FIXED,
                _order(c.backbone, list(BACKBONE_LABELS)),
                _order(c.algo, list(ALGO_LABELS)),
            )
        )
        out[task] = rows
    return out


def bank_notes(groups: dict[str, list[Case]]) -> list[str]:
    """Warnings for tasks whose cases were not all evaluated on the same bank."""
    notes = []
    for task, cases in groups.items():
        banks = {
            (r.summary.get("bank_seed"), r.summary.get("episodes"))
            for c in cases
            for r in c.records
        }
        if len(banks) > 1:
            desc = ", ".join(f"bank_seed={b} episodes={n}" for b, n in sorted(banks, key=str))
            notes.append(f"note: {task} mixes evaluation banks ({desc}); rows are not comparable")
    return notes


# ---------------------------------------------------------------------------------- table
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
        label = TASK_LABELS.get(task, task)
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
            task = f"{TASK_LABELS.get(r['task'], r['task'])} ({_unit(r['unit'], False)})"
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
        lines.append(rf"\multirow{{{len(cases)}}}{{*}}{{{_escape(TASK_LABELS.get(task, task))}}}")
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


# -------------------------------------------------------------------------------- figures
def _figure(nrows: int, ncols: int, width: float = 3.6, height: float = 2.5):
    from matplotlib.figure import Figure  # the OO API: no pyplot state, no display needed

    fig = Figure(figsize=(width * ncols, height * nrows), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, axes


def _save(fig, out: Path, stem: str, format: str, dpi: int) -> Path:
    path = out / f"{stem}.{format}"
    # fixed metadata: the same data give the same file
    meta = {"pdf": {"CreationDate": None}, "svg": {"Date": None}}.get(format)
    import matplotlib

    # SVG text stays text (editable, searchable) instead of glyph outlines
    with matplotlib.rc_context({"svg.fonttype": "none"}):
        fig.savefig(path, format=format, dpi=dpi, metadata=meta)
    return path


def _letter(ax, i: int) -> None:
    """Panel letter (a), (b), ... at the top left of `ax`, outside the data."""
    ax.set_title(f"({chr(ord('a') + i)})", loc="left", fontsize=9, fontweight="bold")


def barrier_label(name: str) -> str:
    """Axis label of barrier `name`: what it measures, in words, and its unit."""
    words, unit = BARRIER_LABELS.get(name, (name.replace("_", " "), "-"))
    return f"{words} $h$ ({unit})"


def _episode_handles(z, sel) -> list:
    """Legend entries of the trajectory colours and the start marker."""
    from matplotlib.lines import Line2D

    safe = [bool(z["episode_safe"][e]) if "episode_safe" in z else True for e in sel]
    handles = [Line2D([], [], color="C0", lw=1.2, label="safe episode")]
    if not all(safe):
        handles.append(Line2D([], [], color="C3", lw=1.2, label="unsafe episode"))
    return handles


def _episode_colour(z, e: int) -> str:
    safe = z["episode_safe"][e] if "episode_safe" in z else True
    return "C0" if bool(safe) else "C3"


def _time_panel(ax, z, series: np.ndarray, sel, ylabel: str, zero_line: bool = True) -> None:
    t = z["t"]
    for e in sel:
        ax.plot(t, series[e], color=_episode_colour(z, e), lw=0.8, alpha=0.7)
    if zero_line:
        ax.axhline(0.0, color="k", ls="--", lw=0.8)
    ax.set_xlabel("time $t$ (s)")
    ax.set_ylabel(ylabel)


def _cruise_phase(ax, z, sel) -> None:
    from matplotlib.collections import LineCollection

    segs, mags = [], []
    for e in sel:
        d, v = z["state"][e, :, 0], z["state"][e, :, 1]
        u = np.abs(z["control"][e, :, 0])
        pts = np.stack((d, v), -1)
        seg = np.stack((pts[:-1], pts[1:]), 1)  # segment k runs under the control of step k
        ok = np.isfinite(seg).all((1, 2)) & np.isfinite(u)
        segs.append(seg[ok])
        mags.append(u[ok])
    seg, mag = np.concatenate(segs), np.concatenate(mags)
    lc = LineCollection(seg, cmap="viridis", linewidths=1.2)
    lc.set_array(mag)
    # one scale for every column of the figure: the bank's input bound, else the data's
    top = float(np.nanmax(z["u_max"][sel])) if "u_max" in z else float(mag.max(initial=0.0))
    lc.set_clim(0.0, top if top > 0 else 1.0)
    ax.add_collection(lc)
    for e in sel:
        ax.plot(
            *z["state"][e, 0, :2], "o", color="k", mfc="w", ms=4, zorder=3, label="initial state"
        )
    ax.autoscale()
    ax.figure.colorbar(lc, ax=ax, label="thrust $|u|$ ($g_0$)")
    ax.set_xlabel("distance to the lead car $d$ (m)")
    ax.set_ylabel("speed $v$ (m/s)")


def _last_index(row: np.ndarray) -> int:
    ok = np.flatnonzero(np.isfinite(row))
    return int(ok[-1]) if ok.size else 0


def _docking_xy(ax, z, sel) -> None:
    reach = 1.0
    for e in sel:
        px, py = z["state"][e, :, 0], z["state"][e, :, 1]
        ax.plot(px, py, color=_episode_colour(z, e), lw=0.8, alpha=0.7)
        ax.plot(px[0], py[0], "o", color=_episode_colour(z, e), ms=3, label="initial position")
        reach = max(reach, float(np.nanmax(np.hypot(px, py))))
    e = sel[0]
    rho, gamma = float(z["rho"][e]), float(z["gamma"][e])
    phi = z["port_angle"][e]
    for k, ls, name in ((0, "-", "cone at start"), (_last_index(phi), ":", "cone at end")):
        apex = rho * np.array([np.cos(phi[k]), np.sin(phi[k])])
        for s in (-1.0, 1.0):
            edge = apex + 1.1 * reach * np.array(
                [np.cos(phi[k] + s * gamma), np.sin(phi[k] + s * gamma)]
            )
            ax.plot(
                [apex[0], edge[0]],
                [apex[1], edge[1]],
                color="0.4",
                ls=ls,
                lw=1.0,
                label=name if s > 0 else None,
            )
    ax.plot(0.0, 0.0, "k+", ms=8, label="target centre")
    ax.set_xlabel("$p_x$ (m)")
    ax.set_ylabel("$p_y$ (m)")


def _inspection_xy(ax, z, sel) -> None:
    e = sel[0]
    r_in = float(z["chief_radius"][e] + z["deputy_radius"][e])
    r_out = float(z["keep_in_radius"][e])
    reach = r_in
    for e in sel:
        x, y = z["state"][e, :, 0], z["state"][e, :, 1]
        ax.plot(x, y, color=_episode_colour(z, e), lw=0.8, alpha=0.8, zorder=2)
        ax.plot(
            x[0], y[0], "o", color=_episode_colour(z, e), ms=3, zorder=2, label="initial position"
        )
        reach = max(reach, float(np.nanmax(np.hypot(x, y))))
    # zoom on the paths (the keep-in radius is ~10x the usual range), the annulus behind
    lim = min(1.15 * r_out, max(1.2 * reach, 3.0 * r_in))
    a = np.linspace(0.0, 2.0 * np.pi, 361)
    ax.fill(
        np.concatenate((r_out * np.cos(a), r_in * np.cos(a[::-1]))),
        np.concatenate((r_out * np.sin(a), r_in * np.sin(a[::-1]))),
        color="C2",
        alpha=0.12,
        lw=0,
        label=f"keep-in annulus ($R_{{max}}$ = {r_out:.0f} m)",
    )
    ax.plot(r_out * np.cos(a), r_out * np.sin(a), color="C2", lw=0.8)
    ax.fill(r_in * np.cos(a), r_in * np.sin(a), color="0.5", alpha=0.6, lw=0, label="keep-out zone")
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_xlabel("$x$ (m)")
    ax.set_ylabel("$y$ (m)")


def _barrier_panels(z) -> list[tuple[str, Callable]]:
    names = [str(n) for n in z["barrier_names"]]
    return [
        (
            f"h_{n}",
            lambda ax, z, sel, j=j, n=n: _time_panel(ax, z, z["h"][..., j], sel, barrier_label(n)),
        )
        for j, n in enumerate(names)
    ]


def _clf_panel(z, task: str = "") -> list[tuple[str, Callable]]:
    if "clf" not in z:
        return []
    label = f"CLF $V$ ({CLF_UNITS.get(task.split('_')[0], '-')})"
    return [("V", lambda ax, z, sel: _time_panel(ax, z, z["clf"], sel, label, zero_line=False))]


def trajectory_panels(task: str, z) -> list[tuple[str, Callable]]:
    """The rows of a task's trajectory figure, `[(name, draw(ax, z, episodes)), ...]`:
    the paper's layout for cruise control, docking and inspection, and the barriers (and
    the CLF) over time for any other task."""
    family = task.split("_")[0]
    if family == "cruise" and z["state"].shape[-1] >= 2 and "control" in z:
        return [("phase", _cruise_phase), *_barrier_panels(z), *_clf_panel(z, task)]
    if family == "docking" and {"rho", "gamma", "port_angle"} <= set(z):
        return [("xy", _docking_xy), *_barrier_panels(z), *_clf_panel(z, task)]
    if family == "inspection" and {"chief_radius", "keep_in_radius"} <= set(z):
        rows = [("xy", _inspection_xy), *_barrier_panels(z)]
        if "coverage" in z:
            rows.append(
                (
                    "coverage",
                    lambda ax, z, sel: _time_panel(
                        ax, z, 100.0 * z["coverage"], sel, "coverage (%)", zero_line=False
                    ),
                )
            )
        return rows
    return [*_barrier_panels(z), *_clf_panel(z, task)]


def plot_trajectories(
    task: str, cases: list[Case], out: Path, n_traj: int, format: str = "png", dpi: int = 200
) -> Path | None:
    """One figure of `cases` (one algorithm of a task), one column per backbone; `None`
    when no case saved trajectories.

    Panels are lettered (a), (b), ... row by row; one legend below the panels explains
    every line and marker (safe and unsafe episodes, initial positions, the barrier
    boundary $h = 0$, the scenario's geometry)."""
    cols = []
    for c in cases:
        rec = c.trajectory_record
        if rec is not None:
            with np.load(rec.trajectories, allow_pickle=False) as npz:
                cols.append((c, rec, dict(npz)))  # read once: NpzFile decompresses per access
    if not cols:
        return None
    panels = [trajectory_panels(task, z) for _, _, z in cols]
    nrows = max(len(p) for p in panels)
    fig, axes = _figure(nrows, len(cols))
    n = min([n_traj, *(z["state"].shape[0] for _, _, z in cols)])
    sel = list(range(n))
    from matplotlib.lines import Line2D

    handles: dict[str, object] = {}
    for j, ((c, rec, z), rows) in enumerate(zip(cols, panels)):
        seed = "" if rec.seed is None else f" (seed {rec.seed})"
        axes[0, j].set_title(f"{c.label}{seed}", fontsize=10)
        for h in _episode_handles(z, sel):
            handles.setdefault(h.get_label(), h)
        for i in range(nrows):
            if i < len(rows):
                rows[i][1](axes[i, j], z, sel)
                for h, lab in zip(*axes[i, j].get_legend_handles_labels()):
                    handles.setdefault(lab, h)
            else:
                axes[i, j].set_axis_off()
    if any(r[0].startswith("h_") for rows in panels for r in rows):
        handles["barrier boundary $h = 0$"] = Line2D([], [], color="k", ls="--", lw=0.8)
    k = 0
    for i in range(nrows):
        for j in range(len(cols)):
            if axes[i, j].axison:
                _letter(axes[i, j], k)
                k += 1
    fig.legend(
        list(handles.values()),
        list(handles),
        loc="outside lower center",
        ncols=min(2 * len(cols), len(handles)),  # about two entries per panel's width
        fontsize=8,
        frameon=False,
    )
    label = TASK_LABELS.get(task, task)
    fig.suptitle(f"{label}: the first {n} bank episodes", fontsize=10)
    return _save(fig, out, f"traj_{task}_{cases[0].algo}", format, dpi)


_MARKERS_ALGO = {"ppo": "o", "sac": "s", FIXED: "*"}
_MARKERS_TASK = {"cruise": "^", "docking": "o", "inspection": "s"}


def _algo_handles(cases: Iterable[Case]) -> list:
    """Legend entries of the markers, one per algorithm present."""
    from matplotlib.lines import Line2D

    algos = dict.fromkeys(c.algo for c in cases)
    return [
        Line2D(
            [],
            [],
            ls="",
            marker=_MARKERS_ALGO.get(a, "D"),
            color="w",
            markeredgecolor="k",
            ms=9 if a == FIXED else 7,
            label=FIXED_LABEL if a == FIXED else ALGO_LABELS.get(a, a.upper()),
        )
        for a in algos
    ]


def plot_scatter(
    task: str, cases: list[Case], out: Path, format: str = "png", dpi: int = 200
) -> Path:
    """Fuel against safe % of every case of a task, coloured by completion %, marker by
    algorithm; bars are ± one std (across seeds, or across episodes for one seed)."""
    from matplotlib.lines import Line2D

    fig, axes = _figure(1, 1, width=5.2, height=3.8)
    ax = axes[0, 0]
    comp = [c.stat("completion_rate")[0] for c in cases]
    has_comp = any(math.isfinite(v) for v in comp)
    sc = None
    for c, cv in zip(cases, comp):
        f, fs = c.stat("fuel_mean", "fuel_std")
        s, ss = c.stat("safe_rate")
        ax.errorbar(
            f, 100 * s, xerr=fs, yerr=None if ss is None else 100 * ss, fmt="none", ecolor="0.6"
        )
        sc = ax.scatter(
            [f],
            [100 * s],
            c=[100 * cv] if has_comp else "C0",
            cmap="viridis" if has_comp else None,
            vmin=0 if has_comp else None,
            vmax=100 if has_comp else None,
            marker=_MARKERS_ALGO.get(c.algo, "D"),
            s=90 if c.algo == FIXED else 50,
            edgecolors="k",
            zorder=3,
        )
        ax.annotate(c.label, (f, 100 * s), textcoords="offset points", xytext=(5, 4), fontsize=8)
    if has_comp and sc is not None:
        fig.colorbar(sc, ax=ax, label="completion (%)")
    unit = cases[0].records[0].summary.get("fuel_unit", "")
    ax.set_xlabel(f"fuel per episode ({_unit(str(unit), False)})")
    ax.set_ylabel("safe episodes (%)")
    ax.margins(x=0.12)
    ax.set_ylim(top=101.0)
    ax.set_title(TASK_LABELS.get(task, task), fontsize=11)
    bar = Line2D([], [], color="0.6", marker="|", ms=8, label="± 1 std")
    fig.legend(
        handles=[*_algo_handles(cases), bar],
        loc="outside lower center",
        ncols=4,
        fontsize=8,
        frameon=False,
    )
    return _save(fig, out, f"scatter_{task}", format, dpi)


def plot_meta_scatter(
    groups: dict[str, list[Case]],
    tasks: Sequence[str],
    out: Path,
    name: str,
    format: str = "png",
    dpi: int = 200,
):
    """All cases of `tasks` side by side (the paper's Figs. 3 and 4): one panel per task,
    so that each fuel axis has one unit (the tasks' units differ: $g_0$ s for cruise
    control, m/s for docking and inspection), fuel against safe %, colour by backbone and
    marker by algorithm, explained in one legend below the panels. `None` when none of
    `tasks` was evaluated."""
    present = [t for t in tasks if t in groups]
    if not present:
        return None
    from matplotlib.lines import Line2D

    trained = (c for t in present for c in groups[t] if c.algo != FIXED)
    backbones = list(dict.fromkeys(c.backbone for c in trained))
    colours = {b: f"C{i % 10}" for i, b in enumerate(backbones)}
    fig, axes = _figure(1, len(present), width=3.4, height=3.2)
    for k, (t, ax) in enumerate(zip(present, axes[0])):
        for c in groups[t]:
            f, _ = c.stat("fuel_mean")
            s, _ = c.stat("safe_rate")
            if not math.isfinite(f):
                continue  # fuel not reported
            ax.scatter(
                [f],
                [100 * s],
                marker=_MARKERS_ALGO.get(c.algo, "D"),
                color="w" if c.algo == FIXED else colours[c.backbone],
                edgecolors="k",
                s=110 if c.algo == FIXED else 55,
                zorder=3,
            )
        unit = groups[t][0].records[0].summary.get("fuel_unit", "")
        ax.set_xlabel(f"mean fuel per episode ({_unit(str(unit), False)})")
        ax.set_ylabel("safe episodes (%)")
        ax.margins(x=0.15, y=0.12)
        ax.set_ylim(top=101.0)
        ax.set_title(TASK_LABELS.get(t, t), fontsize=9)
        _letter(ax, k)
    handles = [
        Line2D(
            [],
            [],
            ls="",
            marker="o",
            color=colours[b],
            markeredgecolor="k",
            label=BACKBONE_LABELS.get(b, b),
        )
        for b in backbones
    ] + _algo_handles(c for t in present for c in groups[t])
    fig.legend(
        handles=handles,
        loc="outside lower center",
        ncols=min(6, len(handles)),
        fontsize=8,
        frameon=False,
    )
    return _save(fig, out, f"scatter_{name}", format, dpi)


# ---------------------------------------------------------------------------------- entry
def report(
    dirs: Sequence[str | Path],
    out: str | Path = "report",
    n_traj: int = 20,
    figures: bool = True,
    log: Callable[[str], None] = print,
    format: str = "png",
    dpi: int = 200,
) -> list[Path]:
    """Collect the evaluations under `dirs` and write the tables and figures into `out`.

    Args:
        dirs: directories searched recursively for `eval.json`.
        out: output directory (created).
        n_traj: episodes drawn per trajectory panel (the first `n_traj` of the bank).
        figures: also write the figures.
        log: where the notes and the written paths are printed.
        format: file format of the figures, one of `FORMATS` (`png`, `pdf`, `svg`).
        dpi: resolution of raster output (`png`, and any rasterised part of a PDF/SVG).

    Returns:
        The paths written.

    Examples:
        >>> from safe_metarl.report import report
        >>> paths = report(["outputs"], "report")  # doctest: +SKIP
    """
    if n_traj < 1:
        raise ValueError(f"n_traj must be >= 1, got {n_traj}")
    if format not in FORMATS:
        raise ValueError(f"unknown figure format {format!r}; valid choices: {', '.join(FORMATS)}")
    if not (isinstance(dpi, int) and dpi > 0):
        raise ValueError(f"dpi must be a positive integer, got {dpi!r}")
    records = collect(dirs)
    groups = group(records)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    log(f"found {len(records)} evaluations of {sum(map(len, groups.values()))} cases")
    for note in bank_notes(groups):
        log(note)
    written = []
    for name, text in (("table3.md", table_markdown(groups)), ("table3.tex", table_latex(groups))):
        (out / name).write_text(text)
        written.append(out / name)
    if figures:
        for task, cases in groups.items():
            for algo in dict.fromkeys(c.algo for c in cases):
                sub = [c for c in cases if c.algo == algo]
                path = plot_trajectories(task, sub, out, n_traj, format, dpi)
                if path is None:
                    dirs_s = ", ".join(str(r.path.parent) for c in sub for r in c.records)
                    log(
                        f"note: no trajectory figure for {task} {algo}: no trajectories.npz in "
                        f"{dirs_s} (evaluate with save_trajectories=true)"
                    )
                else:
                    written.append(path)
            written.append(plot_scatter(task, cases, out, format, dpi))
        for tasks, name in ((COOPERATIVE, "cooperative"), (ADVERSARIAL, "adversarial")):
            path = plot_meta_scatter(groups, tasks, out, name, format, dpi)
            if path is not None:
                written.append(path)
    for p in written:
        log(f"wrote {p}")
    return written


@exits_on_config_error
def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m safe_metarl.report",
        description="Table 3 (Markdown and LaTeX) and the paper's figures from eval.json "
        "files (and trajectories.npz) found under the given directories.",
    )
    parser.add_argument("dirs", nargs="+", metavar="DIR", help="searched recursively")
    parser.add_argument("--out", default="report", help="output directory (default: report)")
    parser.add_argument(
        "--trajectories",
        type=int,
        default=20,
        metavar="N",
        help="bank episodes drawn per trajectory panel (default: 20)",
    )
    parser.add_argument("--no-figures", action="store_true", help="write the tables only")
    parser.add_argument(
        "--format", choices=FORMATS, default="png", help="figure file format (default: png)"
    )
    parser.add_argument(
        "--dpi", type=int, default=200, metavar="N", help="raster resolution (default: 200)"
    )
    args = parser.parse_args(argv)
    if args.trajectories < 1:
        parser.error(f"--trajectories must be >= 1, got {args.trajectories}")
    try:
        report(
            args.dirs,
            args.out,
            n_traj=args.trajectories,
            figures=not args.no_figures,
            format=args.format,
            dpi=args.dpi,
        )
    except ConfigError:
        raise  # exit status 2 (exits_on_config_error)
    except (FileNotFoundError, ValueError) as e:  # the data found: not a usage error
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
