"""The paired comparison with the fixed gains on the same cases (common random numbers)."""

from __future__ import annotations

import math
from pathlib import Path

import torch

from safe_metarl.algos.common import without_prior
from safe_metarl.evaluation.digest import bank_key, save_atomic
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


def paired_vs_fixed(
    cfg, per: dict[str, torch.Tensor], progress: bool = False, partial: Path | None = None
) -> dict:
    """Compare per-episode results with the fixed-gain baseline on the same cases.

    The baseline runs on the same bank with the same noise stream (common random numbers),
    so the per-episode fuel difference removes the spread between cases: its mean and
    standard error say whether a policy that is "0.5 % better on average" is better at all.
    Returns the `vs_fixed_*` entries of `eval.json` (fuel differences in the task's
    fuel unit; negative is better).

    With `eval.fixed_cache=DIR` the baseline's per-episode results are kept in `DIR`
    under a key of everything they depend on ([`fixed_cache_key`][safe_metarl.evaluation.paired.fixed_cache_key]), so the cells of a
    study that share a task, filter and bank run it once (`vs_fixed_cache` in
    `eval.json` says whether this one was read from the cache).

    `partial`: the baseline rollout's progress file (`run_bank(partial=...)`); with a
    cache it sits beside the cache file instead, so cells share it too.
    """
    cfg = without_prior(cfg)  # the baseline is the paper's filter, with no prior
    cache = cfg.eval.get("fixed_cache")
    path = None if not cache else fixed_cache_path(Path(str(cache)), cfg)
    fixed = _load_cached(path, per) if path is not None else None
    hit = fixed is not None
    if fixed is None:
        if path is not None:
            partial = path.with_name(path.stem + ".partial.pt")
        _, fixed, _ = run_bank(cfg, fixed_policy(cfg), progress=progress, partial=partial)
        if path is not None:
            _save_atomic(path, fixed)
    out = paired_difference(per, fixed)
    if path is not None:
        out["vs_fixed_cache"] = {"file": path.name, "hit": hit}
    return out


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


def fixed_cache_key(cfg) -> str:
    """The key of the fixed-gain baseline's cached per-episode results
    ([`bank_key`][safe_metarl.evaluation.digest.bank_key]: the task and filter configs,
    the device and threads, the compiled DA product, the bank, the code as imported by
    this process). A cache never outlives a change that could move its numbers."""
    return bank_key(cfg)


def fixed_cache_path(cache: Path, cfg) -> Path:
    """The file in the folder `cache` that holds the fixed-gain baseline of `cfg`."""
    return Path(cache) / f"{cfg.task.name}-{fixed_cache_key(cfg)}.pt"


def store_fixed(cache: Path, cfg, per: dict[str, torch.Tensor]) -> Path:
    """Store `per`, the fixed gains' per-episode results of a bank rollout under `cfg`,
    as the baseline `paired_vs_fixed` reads with `eval.fixed_cache=cache` (a rollout of
    the same task, filter and bank, run elsewhere: `tools/robust_study.py`'s `da` row)."""
    path = fixed_cache_path(cache, without_prior(cfg))
    _save_atomic(path, per)
    return path


def _load_cached(path: Path, per: dict[str, torch.Tensor]) -> dict[str, torch.Tensor] | None:
    """The cached baseline, or `None` (recompute) when absent, unreadable, of another key
    (the file stores its own) or not of this bank's shape."""
    if not path.is_file():
        return None
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
        fixed = blob["per_episode"]
        n = per["fuel"].shape[:1]
        ok = blob["key"] == path.stem.split("-", 1)[1] and all(
            isinstance(fixed.get(k), torch.Tensor) and fixed[k].shape[:1] == n
            for k in ("fuel", "safe")
        )
        ok = ok and all(isinstance(v, torch.Tensor) for v in fixed.values())
    except Exception:  # a truncated, foreign or older file: recompute (and overwrite) it
        return None
    return fixed if ok else None


def _save_atomic(path: Path, fixed: dict[str, torch.Tensor]) -> None:
    """Write the cache file (a failure is logged, never fails the finished evaluation)."""
    blob = {
        "key": path.stem.split("-", 1)[1],
        "per_episode": {k: v.detach().cpu() for k, v in fixed.items()},
    }
    save_atomic(blob, path, "eval.fixed_cache")
