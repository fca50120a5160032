"""What reusing one margin expansion per *policy* step would cost in feasibility.

```
python tools/margin_reuse.py --task inspection --episodes 32 --steps 40 --every 5 \
    --out results/probes/margin_reuse/inspection.json
```

With `filter.substeps=k` the filter re-solves its QP every `dt / k` and expands the ICCBF
hierarchy in Differential Algebra at every substep (`TimeSampledMargin`): on inspection
(`k = 10`) that is most of the cost of an env step. The cheaper scheme proposed in
`docs/filter.md` ("Cost") expands once per policy step, over the reachable box of the
whole `dt`, and reuses its gradient bounds at every substep: sound where a substep's box
lies inside the big one, since a supremum over a larger box bounds the one over a smaller
box. This probe measures what it gives up. It runs the task's fixed gains (margin on,
noise on, the bank's first `--episodes` cases) and, every `--every` policy steps, on each
running episode's measured state $x$:

* the filter's margin for one substep: $\\nu_a$ over the box of $dt/k$ from $x$;
* the reused bound: the gradient bounds $A, G, B$ over the box of the whole $dt$ from $x$
  times the substep's radius from that box's speed bound,
  $\\nu_b = \\sum_i (A_i + G_i + \\theta_N B_i)(1 + \\gamma)(dt/k) S_i$;

and counts the barrier rows each leaves infeasible on their own
($\\max_{u \\in U} L_f b_N + L_g b_N u + \\theta_N b_N < \\nu$, a lower bound on the QP
failures, each with its own step's smoothing), and the ratio $\\nu_b / \\nu_a$. At $x$
itself (the first substep) the reused bound is at its best: later substeps reuse the
same bound.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import torch
from hydra import compose, initialize_config_module

from safe_metarl import keys
from safe_metarl.algos.common import fixed_gain_action, make_env
from safe_metarl.evaluation.rollout import load_bank
from safe_metarl.runtime import configure_process
from safe_metarl.transforms.safety_filter import SafetyFilter


def _infeasible(system, res, nu: torch.Tensor, theta_N: torch.Tensor, u_max) -> torch.Tensor:
    """`(B,)` bool: some barrier row cannot hold for any `u` in the input set."""
    h = res.hierarchy
    best = h.Lf_bN + theta_N * h.b_N + system.input_set.dual_norm(h.Lg_bN, u_max)
    return (best < nu).any(-1)


def probe_step(
    filt: SafetyFilter, x, params, action, dt: float, reuse: int | None = None
) -> dict[str, torch.Tensor]:
    """Both margins at the states `x` `(B, n)` under one action `(B, n_a)`: per env the
    certification (`ok_*`), the rows left infeasible (`infeasible_*`) and `nu_*`.
    `reuse`: substeps one expansion serves (default: all `k` of the policy step)."""
    system, margin = filt.system, filt.margin_fn
    thetas, _, _ = filt.codec.decode(action.to(torch.float64))
    inner = [t[:, :-1] for t in thetas]
    theta_N = torch.stack([t[:, -1] for t in thetas], dim=-1)
    k = filt.substeps
    reuse = k if reuse is None else int(reuse)
    if not 1 <= reuse <= k:
        raise ValueError(f"reuse must lie in [1, substeps={k}], got {reuse}")
    a = margin(x, params, inner, theta_N, dt / k)
    b = margin(x, params, inner, theta_N, reuse * dt / k)
    radius = (1.0 + margin.growth) * (dt / k) * b.speed  # the substep's box in the big one
    rate = b.lip_Lf + b.lip_Lg + theta_N.unsqueeze(-1) * b.lip_b
    nu_b = torch.where(b.ok[:, None], (rate * radius.unsqueeze(1)).sum(-1), float("inf"))
    u_max = system.u_max(params)
    return {
        "ok_substep": a.ok,
        "ok_reused": b.ok,
        "infeasible_substep": _infeasible(system, a, a.nu, theta_N, u_max) | ~a.ok,
        "infeasible_reused": _infeasible(system, b, nu_b, theta_N, u_max) | ~b.ok,
        "nu_substep": a.nu,
        "nu_reused": nu_b,
    }


def run_probe(cfg, steps: int, every: int, reuse: int | None = None) -> dict:
    """The module doc's rows for the composed `cfg` (its bank's first `eval.episodes`)."""
    if steps < 1 or every < 1:
        raise ValueError(f"need steps >= 1 and every >= 1, got {steps}, {every}")
    bank = load_bank(cfg)
    n = len(bank)
    env = make_env(cfg, n, bank.seed + 1)
    filt = next(t for t in env.transform if isinstance(t, SafetyFilter))
    if filt.margin_fn is None:
        raise ValueError("the probe compares margins: run it with filter.margin=da")
    dt = float(env.base_env.settings.dt)
    action = fixed_gain_action(cfg).expand(n, -1).clone()
    td = env.reset(bank.reset_td()).exclude(keys.INIT_STATE, keys.INIT_PARAMS)
    running = torch.ones(n, dtype=torch.bool)
    rows = []
    with torch.no_grad():
        for t in range(steps):
            if t % every == 0 and bool(running.any()):
                idx = torch.nonzero(running).flatten()
                x = td.get(keys.STATE_MEASURED)[idx].to(torch.float64)
                params = td.get(keys.PARAMS)[idx]
                p = probe_step(filt, x, params, action[idx], dt, reuse)
                both = p["ok_substep"] & p["ok_reused"]
                ratio = (p["nu_reused"][both] / p["nu_substep"][both]).flatten()
                ratio = ratio[torch.isfinite(ratio)].tolist()
                rows.append(
                    {
                        "step": t,
                        "episodes": len(idx),
                        "certified_substep": int(p["ok_substep"].sum()),
                        "certified_reused": int(p["ok_reused"].sum()),
                        "infeasible_substep": int(p["infeasible_substep"].sum()),
                        "infeasible_reused": int(p["infeasible_reused"].sum()),
                        "nu_ratio_median": statistics.median(ratio) if ratio else None,
                        "nu_ratio_max": max(ratio) if ratio else None,
                    }
                )
                print(json.dumps(rows[-1]), flush=True)
            td.set(keys.ACTION, action)
            td = env.step(td)
            running &= ~td.get(("next", keys.DONE)).reshape(n)
            td = td.get("next")
    total = {k: sum(r[k] for r in rows) for k in ("episodes", "infeasible_substep",
                                                  "infeasible_reused")}  # fmt: skip
    return {"task": str(cfg.task.name), "substeps": filt.substeps, "dt": dt,
            "reuse": filt.substeps if reuse is None else int(reuse),
            "steps": steps, "every": every, "rows": rows, "total": total}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", required=True)
    p.add_argument("--episodes", type=int, default=32, help="the bank's first cases")
    p.add_argument("--steps", type=int, default=40, help="policy steps run")
    p.add_argument("--every", type=int, default=5, help="probe every this many steps")
    p.add_argument(
        "--reuse",
        type=int,
        default=None,
        help="substeps one expansion serves (default: every substep of a policy step)",
    )
    p.add_argument("--out", type=Path, default=None, help="write the JSON here")
    p.add_argument("overrides", nargs="*", help="Hydra overrides")
    argv = sys.argv[1:] if argv is None else list(argv)
    args = p.parse_args(argv)
    with initialize_config_module("safe_metarl.conf", version_base=None):
        cfg = compose(
            config_name="config",
            overrides=[f"task={args.task}", "filter.margin=da", "threads=1",
                       f"eval.episodes={args.episodes}", *args.overrides],
        )  # fmt: skip
    configure_process(cfg)
    res = run_probe(cfg, args.steps, args.every, args.reuse)
    res["command"] = "python tools/margin_reuse.py " + " ".join(argv)
    print(json.dumps(res["total"]))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
