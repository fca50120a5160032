"""The paired comparison with the fixed gains on the same cases (common random numbers)."""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
import warnings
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


def _package_digest() -> str:
    """SHA-256 of the package's code and packaged configs, and of the library versions."""
    import tensordict
    import torchrl

    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256(
        f"{torch.__version__} {torchrl.__version__} {tensordict.__version__}".encode()
    )
    for f in sorted(p for p in root.rglob("*") if p.suffix in (".py", ".yaml") and p.is_file()):
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


#: taken when the package is imported (a run's start), so a baseline computed with the
#: code this process runs is never stored under the key of files edited since
_CODE_DIGEST = _package_digest()


def _file_digest(path: str) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def fixed_cache_key(cfg) -> str:
    """The key of the fixed-gain baseline's cached per-episode results.

    It covers everything the baseline's rollout reads: the task and filter configs, the
    device, the thread count, whether the compiled DA product is in use, the bank (cases,
    seed, a bank file's bytes), the package's code and library versions as imported by
    this process, and the code of a task registered outside the package (`task.module`).
    A cache never outlives a change that could move its numbers.
    """
    from safe_metarl.envs import get_task
    from safe_metarl.maths import da_native

    bank_file = cfg.eval.get("bank_file")
    spec = get_task(str(cfg.task.name))
    external = None
    if spec.external:
        import importlib

        mod = importlib.import_module(spec.module)
        external = (
            _file_digest(str(mod.__file__)) if getattr(mod, "__file__", None) else spec.module
        )
    blob = {
        "task": OmegaConf.to_container(cfg.task, resolve=True),
        "filter": OmegaConf.to_container(cfg.filter, resolve=True),
        "device": str(cfg.get("device", "cpu")),
        "threads": torch.get_num_threads(),
        "native_da": da_native.available(),
        "episodes": int(cfg.eval.episodes),
        "bank_seed": int(cfg.eval.bank_seed),
        "bank_file": None if not bank_file else _file_digest(str(bank_file)),
        "code": _CODE_DIGEST,
        "external_task": external,
    }
    text = json.dumps(blob, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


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
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
        os.close(fd)
        blob = {
            "key": path.stem.split("-", 1)[1],
            "per_episode": {k: v.detach().cpu() for k, v in fixed.items()},
        }
        torch.save(blob, tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)  # two cells finishing at once leave one whole file
        tmp = None
    except OSError as exc:
        warnings.warn(f"eval.fixed_cache: could not write {path}: {exc}", stacklevel=2)
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
