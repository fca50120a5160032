"""The fixed gains under N = 1 and the input-aware order, margin off and on (issue "The
paper's filter, faithfully", item 6): one bank, noise on, four filters per task.

```
python tools/filter_table.py --task docking --episodes 500   # -> results/filter_table/docking.json
python tools/filter_table.py --table                          # the docs table of every JSON
```

Rows: `N` = the packaged order (the input-aware default: the barriers' relative degree,
2 on docking and inspection; cruise control keeps the paper's 2) and `N = 1` (the
high-order CBF of the earlier code on docking and inspection, blind to the thrust bound),
each with `filter.margin=none` and `da`. The `N = 1` gains are the packaged ones with the
middle gain removed: `(theta_0, theta_N)` per barrier (not re-tuned; stated in the table).
Each row holds the bank's safe rates at the samples and between them (the env's RK4
substeps), the QP failures, fuel, completion, the true state's violating steps and, where
the recorded parameters are the integrated ones, a dense re-integration of every step at
64 stages (`safe_metarl.evaluation.dense`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from omegaconf import OmegaConf
from robust_study import bank_row  # tools/ is on the path when this script runs

from safe_metarl.api import env_config
from safe_metarl.evaluation.rollout import fixed_policy
from safe_metarl.runtime import configure_process

KEEP = (
    "safe_rate",
    "safe_rate_continuous",
    "h_safe_rate_continuous",
    "qp_failure_rate",
    "violation_steps_total",
    "fuel_mean",
    "completion_rate",
)
OUT = Path("results/filter_table")


def n1_gains(theta: list[list[float]]) -> list[list[float]]:
    """`(theta_0, theta_N)` of each barrier's packaged gains (N >= 1)."""
    return [[row[0], row[-1]] if len(row) > 2 else list(row) for row in theta]


def run(
    task: str, episodes: int, bank_seed: int, n1_theta=None, n1_source=None, orders=None
) -> dict:
    """The four rows of `task`; `n1_theta`: `{"theta", "cv"}` for the N = 1 rows;
    `orders`: the orders to run (`"default"`, `"1"`; `None`: both)."""
    orders_run = orders
    base_cfg = env_config(task, noise=True)
    default_order = base_cfg.task.iccbf_order
    if not isinstance(default_order, int):
        default_order = OmegaConf.to_container(default_order)
    gains = OmegaConf.to_container(base_cfg.task.fixed_gains, resolve=True)
    orders = [("default", default_order, gains)]
    g1 = (
        dict(gains, theta=n1_gains(gains["theta"])) if n1_theta is None else dict(gains, **n1_theta)
    )
    if g1["theta"] != gains["theta"]:
        orders.append(("1", 1, g1))
    if orders_run is not None:
        unknown = set(orders_run) - {"default", "1"}
        if unknown:
            raise ValueError(f"orders must be 'default' and/or '1', got {sorted(unknown)}")
        orders = [o for o in orders if o[0] in orders_run]
    rows = {}
    for order_name, order, fg in orders:
        for margin in ("none", "da"):
            cfg = env_config(task, noise=True, margin=margin, iccbf_order=order, fixed_gains=fg)
            cfg.eval = OmegaConf.create(
                {"episodes": episodes, "bank_seed": bank_seed, "bank_file": None}
            )
            row = bank_row(cfg, fixed_policy(cfg), KEEP)
            row["order"] = order
            row["theta"] = fg["theta"]
            name = f"N={order_name}, margin {margin}"
            rows[name] = row
            print(task, name, json.dumps(row), flush=True)
    return {
        "task": task,
        "episodes": episodes,
        "bank_seed": bank_seed,
        "n1_gains": n1_source or "the packaged gains without the middle one",
        "rows": rows,
    }


def write(out: Path, res: dict) -> None:
    """Write `res` to `out`, keeping the rows of an earlier run of the same task, bank and
    case count that `res` does not replace (a run of some orders only)."""
    if out.exists():
        old = json.loads(out.read_text())
        same = all(old.get(k) == res[k] for k in ("task", "episodes", "bank_seed"))
        if same:
            rows = {**old["rows"], **res["rows"]}
            n1 = (
                res["n1_gains"]
                if any(r["order"] == 1 for r in res["rows"].values())
                else old.get("n1_gains", res["n1_gains"])
            )
            res = {**res, "rows": rows, "n1_gains": n1}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1) + "\n")


def _pct(v) -> str:
    return "--" if v is None else f"{100 * v:.1f} %"


def table() -> str:
    """The docs table of every `results/filter_table/*.json`."""
    lines = [
        "| task (cases) | ICCBF order, gains | margin | safe | safe (continuous) | QP failures "
        "| fuel | completion | true-state dips: substeps / dense | s |",
        "|---|---|---|--:|--:|--:|--:|--:|--:|--:|",
    ]
    order = {"cruise": 0, "docking": 1, "docking_adversarial": 2, "inspection": 3}
    for f in sorted(OUT.glob("*.json"), key=lambda f: order.get(f.stem, 9)):
        d = json.loads(f.read_text())
        for name, r in d["rows"].items():
            dense = r["dense_violation_steps"]
            n = r["order"]
            lines.append(
                f"| {d['task']} ({d['episodes']}) | N = {n}, θ = {r['theta']} | "
                f"{name.split('margin ')[1]} | {_pct(r['safe_rate'])} "
                f"| {_pct(r['safe_rate_continuous'])} | {_pct(r['qp_failure_rate'])} "
                f"| {'--' if r['fuel_mean'] is None else format(r['fuel_mean'], '.3g')} "
                f"| {_pct(r['completion_rate'])} "
                f"| {r['violation_steps_total']} / {'--' if dense is None else dense} "
                f"| {r['seconds']:.0f} |"
            )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task")
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--bank-seed", type=int, default=2026)
    ap.add_argument("--out", default=None, help=f"default: {OUT}/TASK.json")
    ap.add_argument(
        "--n1-tune",
        default=None,
        help="a tune.json (python -m safe_metarl.tune ... task.iccbf_order=1) whose choice "
        "gives the N = 1 gains and CLF gain",
    )
    ap.add_argument(
        "--orders",
        default=None,
        help="comma-separated orders to run, 'default' and/or '1' (default: both); the "
        "rows are merged into the task's JSON, the others kept",
    )
    ap.add_argument("--table", action="store_true", help=f"print the docs table of {OUT}/*.json")
    a = ap.parse_args()
    configure_process({"threads": 1})  # one thread, the tuned allocator
    if a.table:
        print(table())
        return
    if not a.task:
        ap.error("give --task (or --table)")
    n1 = None
    if a.n1_tune:
        choice = json.loads(Path(a.n1_tune).read_text())["choice"]
        n1 = {"theta": choice["theta"], "cv": choice["cv"]}
    orders = None if a.orders is None else [o.strip() for o in a.orders.split(",") if o.strip()]
    res = run(a.task, a.episodes, a.bank_seed, n1, a.n1_tune, orders)
    out = Path(a.out) if a.out else OUT / f"{a.task}.json"
    write(out, res)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
