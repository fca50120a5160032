"""`python -m safe_metarl.tune task=T`: the fixed-gain baseline's grid search.

Every fixed-gain row of the docs comes from this command. The grid is the Cartesian
product of the candidate gains of each hierarchy level (shared by all barriers: one
triple $(	heta_0, 	heta_1, 	heta_2)$ for every barrier at $N = 2$) and, where the task
has a CLF, of the CLF gain $c_V$. All grid points run on the same tuning bank (seed
`tune.bank_seed`, separate from the evaluation bank) and the same noise stream, as one
batched rollout of `points x cases` environments.

The rule (`tune.rule`, default the task's `tune_rule`):

* `fuel`: among the points with no QP failure and every episode safe between samples
  (`safe_rate_continuous = 1`), the least mean fuel;
* `completion`: among the same points, the highest completion rate, ties broken by the
  least fuel (docking: no safe constant gains dock in the paper's setting, so "the gains
  that get closest to docking safely" is the only meaningful baseline there, and fuel alone
  would pick the gains that never approach).

When no point qualifies, the one with the fewest QP failures, then the most safe episodes,
then the least fuel is reported as the best available and `qualified` is false: the
result is written, never hidden. Writes `tune.json` (settings, every point's metrics, the
choice) in the output directory and prints the table and the YAML lines to commit.
"""

from __future__ import annotations

import itertools
import json
import sys
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig

from safe_metarl.algos.common import make_base_env, make_codec
from safe_metarl.envs.registry import get_task, load_task_module
from safe_metarl.errors import ConfigError, exits_on_config_error
from safe_metarl.evaluation.bank import EvalBank
from safe_metarl.evaluation.rollout import FixedGainPolicy, run_bank
from safe_metarl.runtime import configure_process

RULES = ("fuel", "completion")
DEFAULT_CANDIDATES = (0.1, 0.3, 1.0)


def grid_points(cfg) -> list[tuple[list[list[float]], float | None]]:
    """The grid: a list of `(theta per barrier, c_V or None)`."""
    codec = make_codec(cfg.task)
    levels = max(codec.orders) + 1
    theta = cfg.tune.get("theta")
    theta = [list(DEFAULT_CANDIDATES)] * levels if theta is None else [list(t) for t in theta]
    if len(theta) != levels:
        raise ConfigError(
            f"tune.theta needs {levels} candidate lists (one per hierarchy level "
            f"theta_0..theta_{levels - 1}), got {len(theta)}"
        )
    cvs = [None]
    if codec.has_clf:
        cv = cfg.tune.get("cv")
        cvs = list(DEFAULT_CANDIDATES) if cv is None else [float(v) for v in cv]
    points = []
    for combo in itertools.product(*theta, cvs):
        gains, cv = [float(v) for v in combo[:-1]], combo[-1]
        points.append(([gains[: o + 1] for o in codec.orders], cv))
    return points


def _choose(rows: list[dict], rule: str) -> tuple[int, bool]:
    ok = [
        i
        for i, r in enumerate(rows)
        if r["qp_failure_rate"] == 0.0 and r["safe_rate_continuous"] == 1.0
    ]
    if ok:
        if rule == "completion":
            best = min(ok, key=lambda i: (-(rows[i]["completion_rate"] or 0.0), rows[i]["fuel"]))
        else:
            best = min(ok, key=lambda i: rows[i]["fuel"])
        return best, True
    best = min(
        range(len(rows)),
        key=lambda i: (
            rows[i]["qp_failure_rate"],
            -rows[i]["safe_rate_continuous"],
            rows[i]["fuel"],
        ),
    )
    return best, False


def tune(cfg: DictConfig) -> dict:
    """The `tune` entry point's body (Hydra-free: pass any composed config)."""
    load_task_module(cfg.task.get("module"))  # a task registered outside the package
    print(configure_process(cfg), file=sys.stderr)
    rule = cfg.tune.get("rule") or cfg.task.get("tune_rule", "fuel")
    if rule not in RULES:
        raise ConfigError(f"tune.rule must be one of {list(RULES)}, got {rule!r}")
    points = grid_points(cfg)
    codec = make_codec(cfg.task)
    C, seed = int(cfg.tune.episodes), int(cfg.tune.bank_seed)
    cases = EvalBank.draw(make_base_env(cfg.task, 1, seed), C, seed)
    per_chunk = max(1, int(cfg.tune.max_envs) // C)
    rows = []
    for start in range(0, len(points), per_chunk):
        chunk = points[start : start + per_chunk]
        G = len(chunk)
        bank = EvalBank(
            x0=cases.x0.repeat(G, 1),
            params={k: v.repeat(G) for k, v in cases.params.items()},
            seed=seed,
        )
        actions = torch.stack([codec.encode(t, cv) for t, cv in chunk])  # (G, n_a)
        policy = FixedGainPolicy(actions.repeat_interleave(C, 0))
        print(f"tune {cfg.task.name}: points {start + 1}-{start + G} of {len(points)}")
        _, per, _ = run_bank(cfg, policy, progress=bool(cfg.get("progress", True)), bank=bank)
        for g, (theta, cv) in enumerate(chunk):
            sl = slice(g * C, (g + 1) * C)
            comp = per.get("completion")
            rows.append(
                {
                    "theta": theta,
                    "cv": cv,
                    "fuel": float(per["fuel"][sl].double().mean()),
                    "safe_rate": float(per["safe"][sl].double().mean()),
                    "safe_rate_continuous": float(per["safe_continuous"][sl].double().mean()),
                    "qp_failure_rate": float(per["qp_failure"][sl].double().mean()),
                    "completion_rate": None if comp is None else float(comp[sl].double().mean()),
                }
            )
    best, qualified = _choose(rows, rule)
    out = {
        "task": str(cfg.task.name),
        "rule": rule,
        "episodes": C,
        "bank_seed": seed,
        "margin": str(cfg.filter.margin),
        "substeps": int(cfg.filter.get("substeps", 1)),
        "orders": codec.orders,
        "fuel_unit": get_task(str(cfg.task.name)).fuel_unit,
        "points": rows,
        "choice": rows[best],
        "qualified": qualified,
    }
    path = Path(str(cfg.output_dir)) / "tune.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2, sort_keys=True) + "\n")
    _print_table(out)
    print(f"wrote {path}")
    return out


def _print_table(out: dict) -> None:
    print(f"{'theta':<34} {'cv':>6} {'fuel':>9} {'safe_c':>7} {'QPfail':>7} {'compl':>7}")
    for r in out["points"]:
        comp = "--" if r["completion_rate"] is None else f"{100 * r['completion_rate']:.0f}%"
        cv = "--" if r["cv"] is None else f"{r['cv']:g}"
        print(
            f"{json.dumps(r['theta']):<34} {cv:>6} {r['fuel']:>9.4f} "
            f"{100 * r['safe_rate_continuous']:>6.0f}% {100 * r['qp_failure_rate']:>6.0f}% "
            f"{comp:>7}"
        )
    c = out["choice"]
    verdict = "meets the rule" if out["qualified"] else "NO point meets the rule; best available"
    print(f"choice ({out['rule']}, {verdict}): theta {c['theta']} cv {c['cv']}")
    print("task YAML:\nfixed_gains:\n  theta: " + json.dumps(c["theta"]) + f"\n  cv: {c['cv']}")


@exits_on_config_error
@hydra.main(version_base=None, config_path="conf", config_name="tune")
def main(cfg: DictConfig) -> None:
    tune(cfg)


if __name__ == "__main__":
    sys.exit(main())

__all__ = ["RULES", "grid_points", "main", "tune"]
