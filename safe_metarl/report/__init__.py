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
* `seeds.md`: the seed study ([`safe_metarl.report.seeds`][safe_metarl.report.seeds]):
  for every task and algorithm where two or more backbones have two or more seeds, the
  seeds' completion, continuous safety and fuel with their mean ± std, and Mamba2 against
  each other backbone (difference of the means, Welch's t, its p, the difference in seed
  spreads); `seeds.<format>` draws it: one row per task and algorithm, one column per
  metric, every seed a dot and the seeds' mean ± std a bar per backbone.
* `traj_<task>_<algo>.<format>`: the paper's trajectory panels from `trajectories.npz`
  (`python -m safe_metarl.evaluate ... save_trajectories=true`), one column per backbone
  (the lowest seed that has trajectories; a single case's panels wrap into two columns):
  cruise control: the `(d, v)` phase plane coloured by thrust, the headway margin $h(t)$, the CLF $V(t)$; docking: the `XY` path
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

Numbers use three significant digits, as the paper. Tasks (labels, groups, units, their
trajectory panel) are read from the task registry, `safe_metarl.envs.registry`. The jobs
live in `report.collect` (finding and grouping `eval.json` files), `report.tables` and
`report.plots`; figures use matplotlib's Agg backend (no display).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from safe_metarl.envs.registry import GROUPS, task_names
from safe_metarl.errors import ConfigError, exits_on_config_error
from safe_metarl.report.collect import bank_notes, collect, group
from safe_metarl.report.plots import (
    FORMATS,
    plot_meta_scatter,
    plot_scatter,
    plot_seeds,
    plot_trajectories,
)
from safe_metarl.report.seeds import seeds_markdown
from safe_metarl.report.tables import table_latex, table_markdown, table_vs_paper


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
    tables = (
        ("table3.md", table_markdown(groups)),
        ("table3.tex", table_latex(groups)),
        ("table3_vs_paper.md", table_vs_paper(groups)),
        ("seeds.md", seeds_markdown(groups)),
    )
    for name, text in tables:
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
        for name in GROUPS:
            path = plot_meta_scatter(groups, task_names(name), out, name, format, dpi)
            if path is not None:
                written.append(path)
        path = plot_seeds(groups, out, format, dpi)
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
