"""The report's figures: trajectory panels per task and algorithm, and the fuel-safety
scatters (per task, and the cooperative / adversarial overviews).

A task's own trajectory panel, the unit of its CLF and its extra series come from its
registry entry ([`TaskSpec`][safe_metarl.envs.registry.TaskSpec]); matplotlib (Agg, no
display) is imported only when a figure is drawn.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np

from safe_metarl.envs.registry import TaskSpec, TimeSeries
from safe_metarl.modules.registry import backbone_display
from safe_metarl.report.collect import (
    ALGO_LABELS,
    FIXED,
    FIXED_LABEL,
    Case,
    task_label,
    task_spec,
)
from safe_metarl.report.tables import _unit

#: figure file formats `report` writes (`--format`)
FORMATS = ("png", "pdf", "svg")
#: barrier name (a system's `barrier_names`) -> (what it measures, in words; its unit)
BARRIER_LABELS = {
    "headway": ("headway margin", "m"),
    "los_cone": ("line-of-sight cone margin", "-"),
    "los_lead": ("inside the leading edge", "m"),
    "los_trail": ("inside the trailing edge", "m"),
    "keep_out": ("keep-out distance", "m"),
    "keep_in": ("keep-in distance", "m"),
    "sun": ("Sun-exclusion angle", "rad"),
    "sun_cos": ("Sun-exclusion margin\ncos(FOV/2) - cos(θ_b),", "-"),  # two lines: long
}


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


def _barrier_panels(z) -> list[tuple[str, Callable]]:
    names = [str(n) for n in z["barrier_names"]]
    return [
        (
            f"h_{n}",
            lambda ax, z, sel, j=j, n=n: _time_panel(ax, z, z["h"][..., j], sel, barrier_label(n)),
        )
        for j, n in enumerate(names)
    ]


def _clf_panel(z, spec: TaskSpec | None) -> list[tuple[str, Callable]]:
    if "clf" not in z:
        return []
    label = f"CLF $V$ ({'-' if spec is None else spec.clf_unit})"
    return [("V", lambda ax, z, sel: _time_panel(ax, z, z["clf"], sel, label, zero_line=False))]


def _series_panel(s: TimeSeries) -> tuple[str, Callable]:
    return (
        s.key,
        lambda ax, z, sel: _time_panel(ax, z, s.scale * z[s.key], sel, s.label, zero_line=False),
    )


def trajectory_panels(task: str, z) -> list[tuple[str, Callable]]:
    """The rows of a task's trajectory figure, `[(name, draw(ax, z, episodes)), ...]`:
    the task's own panel (its registry entry's `plot`, where `z` holds what it needs),
    the barriers, the CLF and the task's extra series over time."""
    spec = task_spec(task)
    rows = []
    if spec is not None and spec.plot is not None and set(spec.plot_needs) <= set(z):
        plot = spec.plot
        rows.append(("xy", lambda ax, z, sel: plot(ax, z, sel, lambda e: _episode_colour(z, e))))
    rows += [*_barrier_panels(z), *_clf_panel(z, spec)]
    series = () if spec is None else spec.series
    return rows + [_series_panel(s) for s in series if s.key in z]


def plot_trajectories(
    task: str, cases: list[Case], out: Path, n_traj: int, format: str = "png", dpi: int = 200
) -> Path | None:
    """One figure of `cases` (one algorithm of a task), one column per backbone (a single
    case's panels wrap into two columns); `None` when no case saved trajectories.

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
    # one case: its panels wrap into two columns (a single column is too narrow for the
    # labels and the legend); several: one column per case, a panel per row
    wrap = 2 if len(cols) == 1 and nrows > 1 else 1
    grid_rows, grid_cols = -(-nrows // wrap), len(cols) * wrap
    fig, axes = _figure(grid_rows, grid_cols)

    def at(i: int, j: int):
        return axes[i // wrap, j * wrap + i % wrap]

    n = min([n_traj, *(z["state"].shape[0] for _, _, z in cols)])
    sel = list(range(n))
    from matplotlib.lines import Line2D

    handles: dict[str, object] = {}
    for j, ((c, rec, z), rows) in enumerate(zip(cols, panels)):
        seed = "" if rec.seed is None else f" (seed {rec.seed})"
        at(0, j).set_title(f"{c.label}{seed}", fontsize=10)
        for h in _episode_handles(z, sel):
            handles.setdefault(h.get_label(), h)
        for i in range(grid_rows * wrap):
            if i < len(rows):
                rows[i][1](at(i, j), z, sel)
                for h, lab in zip(*at(i, j).get_legend_handles_labels()):
                    handles.setdefault(lab, h)
            else:
                at(i, j).set_axis_off()
    if any(r[0].startswith("h_") for rows in panels for r in rows):
        handles["barrier boundary $h = 0$"] = Line2D([], [], color="k", ls="--", lw=0.8)
    k = 0
    for i in range(grid_rows):
        for j in range(grid_cols):
            if axes[i, j].axison:
                _letter(axes[i, j], k)
                k += 1
    fig.legend(
        list(handles.values()),
        list(handles),
        loc="outside lower center",
        ncols=min(2 * grid_cols, len(handles)),  # about two entries per panel's width
        fontsize=8,
        frameon=False,
    )
    label = task_label(task)
    fig.suptitle(f"{label}: the first {n} bank episodes", fontsize=10)
    return _save(fig, out, f"traj_{task}_{cases[0].algo}", format, dpi)


_MARKERS_ALGO = {"ppo": "o", "sac": "s", FIXED: "*"}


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
    ax.set_title(task_label(task), fontsize=11)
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
        ax.set_title(task_label(t), fontsize=9)
        _letter(ax, k)
    handles = [
        Line2D(
            [],
            [],
            ls="",
            marker="o",
            color=colours[b],
            markeredgecolor="k",
            label=backbone_display(b)[1],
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


def plot_seeds(
    groups: dict[str, list[Case]], out: Path, format: str = "png", dpi: int = 200
) -> Path | None:
    """The seed study as a figure (`seeds.md`'s tables): one row per task and algorithm
    with a seed study ([`seed_groups`][safe_metarl.report.seeds.seed_groups]), one
    column per metric; per backbone every seed's value as a dot and the seeds' mean ± one
    sample std as a bar. `None` when no task has a seed study yet."""
    from matplotlib.lines import Line2D

    from safe_metarl.report.seeds import metrics_of, seed_groups, seed_values

    found = seed_groups(groups)
    if not found:
        return None
    metrics = metrics_of([c for _, _, cases in found for c in cases])
    fig, axes = _figure(len(found), len(metrics), width=3.0, height=2.3)
    k = 0
    for i, (task, algo, cases) in enumerate(found):
        unit = next((str(r.summary.get("fuel_unit", "")) for c in cases for r in c.records), "")
        for j, m in enumerate(metrics):
            ax = axes[i, j]
            for x, c in enumerate(cases):
                v = seed_values(c, m)
                ok = v[np.isfinite(v)]
                ax.plot(np.full(ok.size, x), ok, ls="", marker="o", ms=4, color="C0", alpha=0.8)
                if ok.size > 1:
                    mean, std = c.stat(m.key)  # the table's mean ± sample std
                    ax.errorbar(x + 0.18, mean * m.scale, yerr=std * m.scale, fmt="_", ms=12,
                                color="k", capsize=3)  # fmt: skip
            ax.set_xticks(range(len(cases)), [backbone_display(c.backbone)[1] for c in cases])
            ax.set_xlim(-0.5, len(cases) - 0.5)
            fuel = m.key == "fuel_mean" and unit
            ax.set_ylabel(f"{m.axis} ({_unit(unit, False)})" if fuel else m.axis)
            ax.margins(y=0.15)
            ax.set_title(f"{task_label(task)}, {ALGO_LABELS.get(algo, algo.upper())}", fontsize=9)
            _letter(ax, k)
            k += 1
    handles = [
        Line2D([], [], ls="", marker="o", ms=4, color="C0", label="one training seed"),
        Line2D([], [], ls="", marker="_", ms=12, color="k", label="mean ± 1 std across seeds"),
    ]
    fig.legend(handles=handles, loc="outside lower center", ncols=2, fontsize=8, frameon=False)
    return _save(fig, out, "seeds", format, dpi)
