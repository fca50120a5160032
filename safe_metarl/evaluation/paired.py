"""The paired comparison with the fixed gains on the same cases (common random numbers)."""

from __future__ import annotations

import math

import torch

from safe_metarl.evaluation.rollout import fixed_policy, run_bank


def paired_difference(per: dict[str, torch.Tensor], fixed: dict[str, torch.Tensor]) -> dict:
    """The `vs_fixed_*` entries from the per-episode metrics of a policy (`per`) and of
    the fixed gains (`fixed`) on the same cases (fuel differences; negative is better)."""
    d = (per["fuel"] - fixed["fuel"]).double()
    n = d.numel()
    return {
        "vs_fixed_fuel_diff_mean": float(d.mean()),
        "vs_fixed_fuel_diff_se": float(d.std() / math.sqrt(n)) if n > 1 else 0.0,
        "vs_fixed_less_fuel_rate": float((d < 0).double().mean()),
        "vs_fixed_fuel_mean": float(fixed["fuel"].double().mean()),
        "vs_fixed_safe_rate": float(fixed["safe"].double().mean()),
    }


def paired_vs_fixed(cfg, per: dict[str, torch.Tensor], progress: bool = False) -> dict:
    """Compare per-episode results with the fixed-gain baseline on the same cases.

    The baseline runs on the same bank with the same noise stream (common random numbers),
    so the per-episode fuel difference removes the spread between cases: its mean and
    standard error say whether a policy that is "0.5 % better on average" is better at all.
    Returns the `vs_fixed_*` entries of `eval.json` (fuel differences in the task's
    fuel unit; negative is better).
    """
    _, fixed, _ = run_bank(cfg, fixed_policy(cfg), progress=progress)
    return paired_difference(per, fixed)


def format_paired(summary: dict) -> str:
    """One line on the paired comparison with the fixed gains (`paired_vs_fixed`)."""
    d, se = summary["vs_fixed_fuel_diff_mean"], summary["vs_fixed_fuel_diff_se"]
    z = d / se if se > 0 else float("nan")
    return (
        f"vs fixed gains on the same cases: fuel {d:+.4f} ± {se:.4f} {summary['fuel_unit']} "
        f"(paired s.e., z = {z:+.1f}; fixed {summary['vs_fixed_fuel_mean']:.3f}, "
        f"safe {100 * summary['vs_fixed_safe_rate']:.1f}%), less fuel on "
        f"{100 * summary['vs_fixed_less_fuel_rate']:.0f}% of cases"
    )
