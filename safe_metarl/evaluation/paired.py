"""The paired comparison with the fixed gains on the same cases (common random numbers)."""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from functools import lru_cache
from pathlib import Path

import torch
from omegaconf import OmegaConf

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

    With `eval.fixed_cache=DIR` the baseline's per-episode results are kept in `DIR`
    under a key of everything they depend on ([`fixed_cache_key`][safe_metarl.evaluation.paired.fixed_cache_key]), so the cells of a
    study that share a task, filter and bank run it once (`vs_fixed_cache` in
    `eval.json` says whether this one was read from the cache).
    """
    cache = cfg.eval.get("fixed_cache")
    path = None if not cache else Path(str(cache)) / f"{cfg.task.name}-{fixed_cache_key(cfg)}.pt"
    fixed = _load_cached(path, per) if path is not None else None
    hit = fixed is not None
    if fixed is None:
        _, fixed, _ = run_bank(cfg, fixed_policy(cfg), progress=progress)
        if path is not None:
            _save_atomic(path, fixed)
    out = paired_difference(per, fixed)
    if path is not None:
        out["vs_fixed_cache"] = {"file": path.name, "hit": hit}
    return out


@lru_cache(maxsize=1)
def _source_digest() -> str:
    """SHA-256 of the package's code and packaged configs (any change gives a new key)."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256(torch.__version__.encode())
    for f in sorted(p for p in root.rglob("*") if p.suffix in (".py", ".yaml") and p.is_file()):
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def fixed_cache_key(cfg) -> str:
    """The key of the fixed-gain baseline's cached per-episode results.

    It covers everything the baseline's rollout reads: the task and filter configs, the
    bank (cases, seed, a bank file's bytes) and the package's code (so a cache never
    outlives a change that could move its numbers).
    """
    bank_file = cfg.eval.get("bank_file")
    blob = {
        "task": OmegaConf.to_container(cfg.task, resolve=True),
        "filter": OmegaConf.to_container(cfg.filter, resolve=True),
        "episodes": int(cfg.eval.episodes),
        "bank_seed": int(cfg.eval.bank_seed),
        "bank_file": None
        if not bank_file
        else hashlib.sha256(Path(str(bank_file)).read_bytes()).hexdigest(),
        "code": _source_digest(),
    }
    text = json.dumps(blob, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def _load_cached(path: Path, per: dict[str, torch.Tensor]) -> dict[str, torch.Tensor] | None:
    """The cached baseline, or `None` when absent or not of this bank's shape."""
    if not path.is_file():
        return None
    try:
        fixed = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # a truncated or foreign file: recompute (and overwrite) it
        return None
    ok = isinstance(fixed, dict) and all(
        k in fixed and fixed[k].shape[:1] == per["fuel"].shape[:1] for k in ("fuel", "safe")
    )
    return fixed if ok else None


def _save_atomic(path: Path, fixed: dict[str, torch.Tensor]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    os.close(fd)
    torch.save({k: v.detach().cpu() for k, v in fixed.items()}, tmp)
    os.replace(tmp, path)  # two cells finishing at once leave one whole file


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
