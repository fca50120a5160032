"""What the noise-robust margin costs and buys: a task's fixed gains (or a trained policy)
on one bank with noise on, for `filter.margin=none`, `da` and `filter.robust=k`.

```
python tools/robust_study.py --task docking --episodes 500      # -> results/robust/docking.json
python tools/robust_study.py --plot --table --write-docs docs/robust.md  # figure + docs table
python tools/robust_study.py --task docking_adversarial --uncover-model-error \
    --out results/robust/ablation/docking_adversarial_spin_uncovered.json
python tools/robust_study.py --task inspection --rows none,da    # some rows; the rest later
```

Each row is written to the output file as soon as it ends, beside the rows already there
(a row named by `--rows` is run again and replaced; without `--rows`, rows already in the
file are kept and skipped), so a long study (inspection: about 1.5 h a row here) can be
split across sessions or cores: two processes on one file write only their own rows. A
row's rollout saves its progress to `outputs/robust_partial/` every 10 minutes and resumes
from it. The fixed gains' `da` row is the study's fixed-gain baseline of the same bank:
`--fixed-cache DIR` (default `results/fixed_cache`) stores its per-episode results there
under `eval.fixed_cache`'s key, so the study's cells of that task read it instead of
running it again.

`--uncover-model-error` is an ablation: the robust rows without the cover of the parameters
the filter is told late (`filter.robust_model_error=false`: the adversarial chief's spin),
to measure what covering it costs.

Each row holds the bank's safe rates (ours: no failed QP and no negative barrier; the
true state's, at the samples and between them), the QP failure rate, fuel, completion,
the count of steps whose true state left the safe set (the env's RK4 substeps,
`violation_steps_total`) and, for tasks whose recorded parameters are the integrated ones
and which have no push, the same count from a dense re-integration of every recorded step
at 64 stages (`safe_metarl.evaluation.dense`).
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import sys
import time
from pathlib import Path

from omegaconf import OmegaConf, open_dict

from safe_metarl.algos.common import make_base_env
from safe_metarl.api import env_config
from safe_metarl.evaluate import load_run
from safe_metarl.evaluation.dense import dense_violations
from safe_metarl.evaluation.digest import NUMERICS_DIGEST
from safe_metarl.evaluation.paired import fixed_cache_key, store_fixed
from safe_metarl.evaluation.rollout import fixed_policy, run_bank
from safe_metarl.runtime import configure_process

SETTINGS = (("none", None), ("da", None), ("da", 1.0), ("da", 2.0), ("da", 3.0))
KEEP = (
    "safe_rate",
    "safe_rate_continuous",
    "h_safe_rate",
    "h_safe_rate_continuous",
    "qp_failure_rate",
    "violation_steps_total",
    "fuel_mean",
    "completion_rate",
)
OUT = Path("results/robust")
PARTIAL = Path("outputs/robust_partial")


def label(margin: str, robust: float | None) -> str:
    return margin if robust is None else f"robust {robust:g}"


def bank_row(cfg, policy, keep: tuple[str, ...], partial: Path | None = None,
             fixed_cache: Path | None = None) -> dict:  # fmt: skip
    """One bank rollout of `policy` under `cfg`: the `keep` entries of its summary, the
    dense re-integration's violating steps (`None`, with the reason, where it does not
    apply) and the wall time. `tools/filter_table.py` uses it too.

    `partial`: the rollout's progress file (`run_bank`). `fixed_cache`: a folder to store
    the per-episode results in as the fixed-gain baseline of `cfg` (`eval.fixed_cache`);
    only for the fixed gains."""
    t0 = time.perf_counter()
    summary, per, rollout = run_bank(cfg, policy, progress=True, partial=partial)
    if fixed_cache is not None:
        store_fixed(Path(fixed_cache), cfg, per)
    row = {k: summary.get(k) for k in keep}
    try:
        base = make_base_env(cfg.task, int(cfg.eval.episodes), 0)
        steps, _ = dense_violations(base, rollout, filter_substeps=int(cfg.filter.substeps))
        row["dense_violation_steps"] = int(steps.sum())
    except ValueError as e:  # a push, or parameters the filter is told late
        row["dense_violation_steps"] = None
        row["dense_note"] = str(e)
    row["seconds"] = round(time.perf_counter() - t0, 1)  # this process's (a resumed row: since)
    row["code"] = NUMERICS_DIGEST[:16]  # the numerical code that made it
    return row


def run(task: str, episodes: int, bank_seed: int, run_dir: str | None,
        uncover_model_error: bool = False, rows: list[str] | None = None,
        out: Path | None = None, fixed_cache: Path | None = None) -> dict:  # fmt: skip
    """The rows of one task (all of `SETTINGS`, or the `rows` named), each merged into
    `out` as it ends (rows of another run of the same study are kept)."""
    # the ablation: the robust rows only, without the cover of parameters told late
    settings = [s for s in SETTINGS if s[1] is not None] if uncover_model_error else SETTINGS
    names = [label(*s) for s in settings]
    if rows is not None:
        unknown = sorted(set(rows) - set(names))
        if unknown:
            raise SystemExit(f"--rows: unknown {unknown}; choose from {names}")
    head = {
        "task": task,
        "model_error": "not covered (ablation)" if uncover_model_error else "covered",
        "policy": run_dir or "fixed gains",
        "episodes": episodes,
        "bank_seed": bank_seed,
    }
    res = {**head, "rows": {}}
    for margin, robust in settings:
        name = label(margin, robust)
        done = _read(out, head)["rows"] if out is not None else {}
        if rows is None and name in done:
            code = done[name].get("code")
            note = "" if code == NUMERICS_DIGEST[:16] else (
                f"; made by other numerical code ({code or 'unrecorded'}): rerun it with --rows"
            )  # fmt: skip
            print(task, name, "already in", out, f"(skipped{note})", flush=True)
            res["rows"][name] = done[name]
            continue
        if rows is not None and name not in rows:
            continue
        if run_dir:
            cfg, policy = load_run(Path(run_dir))
            cfg = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
            with open_dict(cfg):
                cfg.filter.margin, cfg.filter.robust = margin, robust
        else:
            cfg = env_config(task, noise=True, margin=margin, robust=robust)
        with open_dict(cfg):
            cfg.filter.robust_model_error = not uncover_model_error
            cfg.eval = OmegaConf.create(
                {"episodes": episodes, "bank_seed": bank_seed, "bank_file": None}
            )
        policy = policy if run_dir else fixed_policy(cfg)
        # the paper's filter with the fixed gains is the study's fixed-gain baseline
        cache = fixed_cache if (not run_dir and robust is None and margin == "da") else None
        partial = PARTIAL / f"{task}-{name.replace(' ', '')}-{fixed_cache_key(cfg)}.pt"
        row = bank_row(cfg, policy, KEEP, partial=partial, fixed_cache=cache)
        res["rows"][name] = row
        print(task, name, json.dumps(row), flush=True)
        if out is not None:
            _merge(out, head, name, row)
    return res


def _read(out: Path, head: dict) -> dict:
    """The study file at `out` (empty rows where there is none); one of another setup
    (task, bank, policy) is refused rather than mixed with."""
    if not out.is_file():
        return {**head, "rows": {}}
    d = json.loads(out.read_text())
    clash = {k: (d.get(k), v) for k, v in head.items() if d.get(k) != v}
    if clash:
        raise SystemExit(f"{out} holds another study ({clash}): choose another --out")
    return d


def _merge(out: Path, head: dict, name: str, row: dict) -> None:
    """Write `row` into `out` beside its other rows, in `SETTINGS` order, atomically."""
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.with_name(f".{out.name}.lock"), "w") as lock:  # two processes, one file
        fcntl.flock(lock, fcntl.LOCK_EX)
        _merge_locked(out, head, name, row)


def _merge_locked(out: Path, head: dict, name: str, row: dict) -> None:
    d = _read(out, head)
    d["rows"][name] = row
    order = [label(*s) for s in SETTINGS]
    rank = {n: i for i, n in enumerate(order)}  # a name of another version of this tool: last
    d["rows"] = dict(sorted(d["rows"].items(), key=lambda kv: rank.get(kv[0], len(order))))
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(d, indent=1) + "\n")
    tmp.replace(out)


def plot(out_png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = [f for f in sorted(OUT.glob("*.json")) if "rows" in json.loads(f.read_text())]
    if not files:
        raise SystemExit(f"no {OUT}/*.json: run the study first")
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6))
    names = [
        label(*s) for s in SETTINGS
    ]  # every file on the same axis, gaps where a row is missing
    xs = range(len(names))

    def col(d: dict, key: str, scale=1.0) -> list[float]:
        rows = d["rows"]
        return [
            float("nan") if rows.get(n, {}).get(key) is None else scale * rows[n][key]
            for n in names
        ]

    for f in files:
        d = json.loads(f.read_text())
        fuel0 = d["rows"].get("da", {}).get("fuel_mean")  # no da row yet: no fuel ratio
        name = f"{d['task']} ({d['episodes']} cases)"
        axes[0].plot(xs, col(d, "safe_rate", 100), "o-", label=name)
        axes[1].plot(xs, col(d, "qp_failure_rate", 100), "o-")
        axes[2].plot(xs, col(d, "fuel_mean", 1 / fuel0 if fuel0 else float("nan")), "o-")
        axes[3].plot(xs, col(d, "completion_rate", 100), "o-")
    titles = (
        "safe episodes (%)",
        "QP failures (%)",
        "fuel / fuel with margin da",
        "completion (%; docked, coverage)",
    )
    for ax, t in zip(axes, titles, strict=True):
        ax.set_xticks(list(xs), names, rotation=20)
        ax.set_title(t)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Fixed gains, noise on: the margin against the noise-robust margin")
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=120)
    print(f"wrote {out_png}")


TABLE_MARK = "<!-- generated: python tools/robust_study.py --table --write-docs docs/robust.md -->"


def table(folder: Path = OUT) -> str:
    """The docs table of every `folder/*.json`, tasks in the docs' order (rows are in
    `SETTINGS` order in the files: `_merge`)."""
    lines = [
        "| task (cases) | margin | safe | true state safe (continuous) | QP failures | fuel "
        "| true-state dips: substeps / dense |",
        "|---|---|--:|--:|--:|--:|--:|",
    ]
    tasks = ("cruise", "docking", "docking_adversarial", "inspection", "inspection_adversarial")
    for f in sorted(folder.glob("*.json"), key=lambda f: (*tasks, f.stem).index(f.stem)):
        d = json.loads(f.read_text())
        if "rows" not in d:
            continue
        for name, r in d["rows"].items():
            dense = r["dense_violation_steps"]
            lines.append(
                f"| {d['task']} ({d['episodes']}) | {name} | {100 * r['safe_rate']:.1f} % "
                f"| {100 * r['h_safe_rate_continuous']:.1f} % | {100 * r['qp_failure_rate']:.1f} % "
                f"| {r['fuel_mean']:.3g} | {r['violation_steps_total']} / "
                f"{'--' if dense is None else dense} |"
            )
    return "\n".join(lines)


def write_table(doc: Path, text: str) -> None:
    """Replace the table that follows `TABLE_MARK` in `doc` (up to its first blank line)
    with `text`; a page without the mark is refused, so nothing is appended by mistake."""
    lines = doc.read_text().split("\n")
    if TABLE_MARK not in lines:
        raise SystemExit(f"{doc}: no line {TABLE_MARK!r} to put the table after")
    start = lines.index(TABLE_MARK) + 1
    end = start
    while end < len(lines) and lines[end].strip():
        end += 1
    doc.write_text("\n".join(lines[:start] + text.split("\n") + lines[end:]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task")
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--bank-seed", type=int, default=2026)
    ap.add_argument("--run", default=None, help="a training run directory (default: fixed gains)")
    ap.add_argument("--out", default=None, help=f"default: {OUT}/TASK.json")
    ap.add_argument("--plot", action="store_true", help=f"plot {OUT}/*.json")
    ap.add_argument("--table", action="store_true", help=f"print the docs table of {OUT}/*.json")
    ap.add_argument(
        "--write-docs",
        metavar="PAGE",
        help=f"with --table: put it into PAGE after the line {TABLE_MARK!r} (docs/robust.md)",
    )
    ap.add_argument("--figure", default="docs/img/robust_tradeoff.png")
    ap.add_argument(
        "--rows",
        default=None,
        help="comma-separated rows to run (replacing them), e.g. 'none,robust 1'",
    )
    ap.add_argument("--fixed-cache", default="results/fixed_cache",
                    help="where the fixed gains' da row is stored as the study's baseline "
                    "('' not to)")  # fmt: skip
    ap.add_argument(
        "--uncover-model-error",
        action="store_true",
        help="ablation: robust rows without the cover of parameters told late",
    )
    a = ap.parse_args()
    # one thread, the tuned allocator; its line on stderr, so the table can be piped
    print(configure_process({"threads": 1}), file=sys.stderr, flush=True)
    if a.write_docs and not a.table:
        ap.error("--write-docs goes with --table")
    if a.plot or a.table:
        if a.table:
            text = table()
            print(text)
            if a.write_docs:
                write_table(Path(a.write_docs), text)
                print(f"wrote the table into {a.write_docs}")
        if a.plot:
            plot(Path(a.figure))
        return
    if not a.task:
        ap.error("give --task (or --plot)")
    out = Path(a.out) if a.out else OUT / f"{a.task}.json"
    rows = None if a.rows is None else [r.strip() for r in a.rows.split(",") if r.strip()]
    cache = Path(a.fixed_cache) if a.fixed_cache else None
    run(a.task, a.episodes, a.bank_seed, a.run, a.uncover_model_error, rows, out, cache)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
