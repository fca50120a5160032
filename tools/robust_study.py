"""What the noise-robust margin costs and buys: a task's fixed gains (or a trained policy)
on one bank with noise on, for `filter.margin=none`, `da` and `filter.robust=k`.

```
python tools/robust_study.py --task docking --episodes 500      # -> results/robust/docking.json
python tools/robust_study.py --plot --table                      # -> docs/img/robust_tradeoff.png
python tools/robust_study.py --task docking_adversarial --uncover-model-error \
    --out results/robust/ablation/docking_adversarial_spin_uncovered.json
```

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
import json
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf, open_dict

from safe_metarl.algos.common import make_base_env
from safe_metarl.api import env_config
from safe_metarl.evaluate import load_run
from safe_metarl.evaluation.dense import dense_violations
from safe_metarl.evaluation.rollout import fixed_policy, run_bank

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


def label(margin: str, robust: float | None) -> str:
    return margin if robust is None else f"robust {robust:g}"


def bank_row(cfg, policy, keep: tuple[str, ...]) -> dict:
    """One bank rollout of `policy` under `cfg`: the `keep` entries of its summary, the
    dense re-integration's violating steps (`None`, with the reason, where it does not
    apply) and the wall time. `tools/filter_table.py` uses it too."""
    t0 = time.perf_counter()
    summary, _, rollout = run_bank(cfg, policy, progress=False)
    row = {k: summary.get(k) for k in keep}
    try:
        base = make_base_env(cfg.task, int(cfg.eval.episodes), 0)
        steps, _ = dense_violations(base, rollout, filter_substeps=int(cfg.filter.substeps))
        row["dense_violation_steps"] = int(steps.sum())
    except ValueError as e:  # a push, or parameters the filter is told late
        row["dense_violation_steps"] = None
        row["dense_note"] = str(e)
    row["seconds"] = round(time.perf_counter() - t0, 1)
    return row


def run(task: str, episodes: int, bank_seed: int, run_dir: str | None,
        uncover_model_error: bool = False) -> dict:  # fmt: skip
    rows = {}
    # the ablation: the robust rows only, without the cover of parameters told late
    settings = [s for s in SETTINGS if s[1] is not None] if uncover_model_error else SETTINGS
    for margin, robust in settings:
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
        row = bank_row(cfg, policy, KEEP)
        rows[label(margin, robust)] = row
        print(task, label(margin, robust), json.dumps(row), flush=True)
    return {
        "task": task,
        "model_error": "not covered (ablation)" if uncover_model_error else "covered",
        "policy": run_dir or "fixed gains",
        "episodes": episodes,
        "bank_seed": bank_seed,
        "rows": rows,
    }


def plot(out_png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = [f for f in sorted(OUT.glob("*.json")) if "rows" in json.loads(f.read_text())]
    if not files:
        raise SystemExit(f"no {OUT}/*.json: run the study first")
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6))
    for f in files:
        d = json.loads(f.read_text())
        names = list(d["rows"])
        xs = range(len(names))
        fuel0 = d["rows"]["da"]["fuel_mean"]
        name = f"{d['task']} ({d['episodes']} cases)"
        axes[0].plot(xs, [100 * d["rows"][n]["safe_rate"] for n in names], "o-", label=name)
        axes[1].plot(xs, [100 * d["rows"][n]["qp_failure_rate"] for n in names], "o-")
        axes[2].plot(xs, [d["rows"][n]["fuel_mean"] / fuel0 for n in names], "o-")
        compl = [d["rows"][n]["completion_rate"] for n in names]
        axes[3].plot(xs, [float("nan") if c is None else 100 * c for c in compl], "o-")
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


def table() -> str:
    """The docs table of every `results/robust/*.json`."""
    lines = [
        "| task (cases) | margin | safe | true state safe (continuous) | QP failures | fuel "
        "| true-state dips: substeps / dense |",
        "|---|---|--:|--:|--:|--:|--:|",
    ]
    order = {"cruise": 0, "docking": 1, "docking_adversarial": 2, "inspection": 3}
    for f in sorted(OUT.glob("*.json"), key=lambda f: order.get(f.stem, 9)):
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task")
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--bank-seed", type=int, default=2026)
    ap.add_argument("--run", default=None, help="a training run directory (default: fixed gains)")
    ap.add_argument("--out", default=None, help=f"default: {OUT}/TASK.json")
    ap.add_argument("--plot", action="store_true", help=f"plot {OUT}/*.json")
    ap.add_argument("--table", action="store_true", help=f"print the docs table of {OUT}/*.json")
    ap.add_argument("--figure", default="docs/img/robust_tradeoff.png")
    ap.add_argument(
        "--uncover-model-error",
        action="store_true",
        help="ablation: robust rows without the cover of parameters told late",
    )
    a = ap.parse_args()
    torch.set_num_threads(1)
    if a.plot or a.table:
        if a.table:
            print(table())
        if a.plot:
            plot(Path(a.figure))
        return
    if not a.task:
        ap.error("give --task (or --plot)")
    res = run(a.task, a.episodes, a.bank_seed, a.run, a.uncover_model_error)
    out = Path(a.out) if a.out else OUT / f"{a.task}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
