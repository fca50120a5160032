"""When an inspection policy covers the chief and what it spends to get there, beside the
fixed gains: mean coverage and cumulative delta-v at chosen times, on the first cases of
the run's evaluation bank (noise and filter as the run was trained with).

    python tools/coverage_profile.py results/study/ppo/mamba2/inspection/seed0 \\
        --episodes 16 --horizon 400 --times 50,100,200,300,400

`--horizon` cuts the episodes (policy steps) to keep the probe short; the bank's cases,
the noise stream and the filter are those of a full evaluation. Prints a markdown table,
then for each side the cases that inspect every point, when, and the delta-v spent after
that (the episode runs on to its horizon); writes `--out` (JSON) when given.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from safe_metarl import keys
from safe_metarl.evaluate import load_run
from safe_metarl.evaluation.metrics import first_episode_mask
from safe_metarl.evaluation.rollout import fixed_policy, run_bank
from safe_metarl.runtime import tune_allocator


def after_full_coverage(cov: torch.Tensor, dv: torch.Tensor, n_points: int, dt: float) -> dict:
    """The cases that inspect every point, when, and the delta-v they spend after that.

    `cov` `(E, T)`: points inspected after each step; `dv` `(E, T)`: cumulative delta-v
    after each step. Returns `full_coverage_rate`, `full_coverage_time_s` (per case, the
    time after the step that completed the coverage, `None` where it never did),
    `dv_after_full` (mean over every case, 0 where never full) and `dv_after_full_share`
    (its share of all the delta-v)."""
    E, T = cov.shape
    steps = torch.arange(T).expand(E, T)
    first = torch.where(cov >= n_points, steps, torch.full_like(steps, T)).min(1).values
    full = first < T
    total = dv[:, -1]
    before = torch.gather(dv, 1, first.clamp(max=T - 1)[:, None])[:, 0]
    after = torch.where(full, total - before, torch.zeros_like(total))
    return {
        "full_coverage_rate": float(full.to(torch.float64).mean()),
        "full_coverage_time_s": [
            float((f + 1) * dt) if ok else None for f, ok in zip(first.tolist(), full.tolist())
        ],
        "dv_after_full": float(after.mean()),
        "dv_after_full_share": float(after.sum() / total.sum()) if float(total.sum()) > 0 else 0.0,
    }


def profile(run_cfg, policy, times: list[int]) -> dict:
    """`{"coverage": [...], "dv": [...], "safe_rate", "fuel_mean"}` at the step counts
    `times` (1-based: after that many policy steps), means over the bank's cases; an
    episode that ended earlier keeps its last values. Also `after_full_coverage`'s
    entries over the whole (cut) episodes."""
    summary, _, ro = run_bank(run_cfg, policy, progress=False)
    valid = first_episode_mask(ro.get(("next", keys.DONE)))
    pts = ro.get(("next", "points_inspected")).to(torch.float64)
    cov = pts.sum(-1) if pts.ndim == 3 else pts  # (E, T): points inspected so far
    dt = float(run_cfg.task.settings.get("dt") or 10.0)
    mass = ro.get((keys.PARAMS, "mass")).to(torch.float64)
    dv = ((ro.get(("next", keys.THRUST_NORM)).squeeze(-1) * dt / mass) * valid).cumsum(1)
    # after the episode's end, hold its last values (the mask keeps later steps out)
    last = valid.cumsum(1).clamp(min=1) - 1  # index of the last valid step so far
    cov = torch.gather(cov, 1, last)
    n_points = int(run_cfg.task.settings.get("n_points") or 100)
    T = cov.shape[1]
    out = {"times": [], "coverage": [], "dv": []}
    for t in times:
        if not 1 <= t <= T:
            raise ValueError(f"time {t} is outside the probe's 1..{T} steps")
        out["times"].append(t)
        out["coverage"].append(float(cov[:, t - 1].mean()) / n_points)
        out["dv"].append(float(dv[:, t - 1].mean()))
    out.update(after_full_coverage(cov, dv, n_points, dt))
    out["safe_rate"] = float(summary["safe_rate"])
    out["fuel_mean"] = float(summary["fuel_mean"])
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", type=Path, help="a training run directory (inspection task)")
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--horizon", type=int, default=400, help="policy steps per episode")
    p.add_argument("--times", default="50,100,200,300,400", help="policy steps to report")
    p.add_argument("--bank-seed", type=int, default=None, help="default: the run's")
    p.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    tune_allocator("tuned")
    run_cfg, actor = load_run(args.run_dir)
    if "n_points" not in run_cfg.task.settings:
        raise SystemExit(f"{args.run_dir}: not an inspection run (no task.settings.n_points)")
    run_cfg.task.settings.horizon = int(args.horizon)
    run_cfg.eval.episodes = int(args.episodes)
    if args.bank_seed is not None:
        run_cfg.eval.bank_seed = int(args.bank_seed)
    times = [int(t) for t in args.times.split(",") if t.strip()]
    dt = float(run_cfg.task.settings.get("dt") or 10.0)
    res = {
        "run_dir": str(args.run_dir),
        "episodes": args.episodes,
        "horizon": args.horizon,
        "bank_seed": int(run_cfg.eval.bank_seed),
        "policy": profile(run_cfg, actor, times),
        "fixed": profile(run_cfg, fixed_policy(run_cfg), times),
    }
    head = " | ".join(f"{t * dt:,.0f}" for t in times)
    print(f"| time (s) | {head} |")
    print("|---|" + "--:|" * len(times))
    for name in ("policy", "fixed"):
        r = res[name]
        cells = " | ".join(f"{c:.0%} / {d:.2f}" for c, d in zip(r["coverage"], r["dv"]))
        print(f"| {name}: coverage / delta-v (m/s) | {cells} |")
    for name in ("policy", "fixed"):
        r = res[name]
        times_full = [t for t in r["full_coverage_time_s"] if t is not None]
        when = f", at {min(times_full):,.0f}-{max(times_full):,.0f} s" if times_full else ""
        print(f"{name}: every point inspected in {r['full_coverage_rate']:.0%} of the cases{when}; "
              f"delta-v after that {r['dv_after_full']:.2f} m/s per case, "
              f"{r['dv_after_full_share']:.0%} of all")  # fmt: skip
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
