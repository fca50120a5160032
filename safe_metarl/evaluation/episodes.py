"""Each case's results of a bank evaluation, beside its `eval.json`: `eval_episodes.npz`.

`eval.json` holds the bank's summary. This file holds one row per case (fuel, the safety
flags, QP failures, completion, length, return: [`episode_metrics`][safe_metarl.evaluation.metrics.episode_metrics]
and the task's completion), with the digest of the bank's cases, so two evaluations of the
same bank can be compared case by case later without running either again:

```
python tools/paired.py results/study/ppo/mamba2/inspection/seed0 results/study/ppo/lstm/inspection/seed0
python tools/paired.py RUN results/fixed_cache/inspection-81a28ed3c8e5e2a686af.pt
```

It is small (500 cases: about 30 kB) and is committed with a study cell's `eval.json`.
`train` (its evaluation at the end) and `evaluate` write it; `eval.save_episodes=false`
turns it off.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import torch

#: the file's name beside `eval.json`
FILE = "eval_episodes.npz"


def save_episodes(path: Path, per: dict[str, torch.Tensor], bank, meta: dict) -> Path:
    """Write `per` (each `(n,)`, one entry per case of `bank`) to `path` with the bank's
    digest and `meta` (task, policy, ...); through a temporary file, so a stopped run never
    leaves half a file."""
    from safe_metarl.evaluation.digest import bank_digest

    n = len(bank)
    arrays = {}
    for k, v in per.items():
        a = v.detach().cpu().numpy()
        if a.shape[:1] != (n,):
            raise ValueError(f"per-episode {k!r} has shape {a.shape}, expected ({n}, ...)")
        arrays[f"per/{k}"] = a
    info = {**meta, "episodes": n, "bank_seed": int(bank.seed), "bank_digest": bank_digest(bank)}
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.npz")
    np.savez_compressed(tmp, meta=np.array(json.dumps(info, sort_keys=True)), **arrays)
    tmp.replace(path)
    return path


def load_episodes(src: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """`(per_episode, meta)` from a run or evaluation folder (its `eval_episodes.npz`), an
    `eval_episodes.npz`, or a fixed-gain cache file (`results/fixed_cache/*.pt`, whose
    meta has no bank digest: its key covers the bank, but cannot be read back)."""
    p = Path(src)
    if p.is_dir():
        p = p / FILE
    if not p.is_file():
        raise FileNotFoundError(
            f"{src}: no {FILE} (evaluations before it existed have none: re-run "
            "`python -m safe_metarl.evaluate run_dir=DIR`) and not a fixed-cache .pt"
        )
    if p.suffix == ".pt":
        blob = torch.load(p, map_location="cpu", weights_only=True)
        if not isinstance(blob, dict) or "per_episode" not in blob:
            raise ValueError(f"{p}: not a fixed-gain cache file (no 'per_episode')")
        per = {k: v.numpy() for k, v in blob["per_episode"].items()}
        meta = {"policy": "fixed gains (cache)", "cache_key": blob.get("key"),
                "episodes": len(per["fuel"]), "bank_digest": None}  # fmt: skip
        return per, meta
    with np.load(p, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        per = {k.removeprefix("per/"): z[k] for k in z.files if k.startswith("per/")}
    return per, meta


def _se(d: np.ndarray) -> float:
    return float(d.std(ddof=1) / math.sqrt(d.size)) if d.size > 1 else 0.0


def compare(a: tuple[dict, dict], b: tuple[dict, dict]) -> dict:
    """Case-by-case comparison of two evaluations `(per, meta)` of the same bank: the
    mean and paired standard error of `a - b` in fuel (and completion, where both have
    it), and the count of cases safe in both, in `a` only, in `b` only and in neither.

    Raises `ValueError` when the banks differ (case counts, or digests where both are
    known); `bank_checked` says whether the digests were compared.
    """
    (pa, ma), (pb, mb) = a, b
    if len(pa["fuel"]) != len(pb["fuel"]):
        raise ValueError(f"different banks: {len(pa['fuel'])} against {len(pb['fuel'])} cases")
    da, db = ma.get("bank_digest"), mb.get("bank_digest")
    if da is not None and db is not None and da != db:
        raise ValueError("different banks: the digests of their cases differ")
    sa, sb = pa["safe"].astype(bool), pb["safe"].astype(bool)
    out = {
        "cases": int(sa.size),
        "bank_checked": da is not None and db is not None,
        "safe_both": int((sa & sb).sum()),
        "safe_a_only": int((sa & ~sb).sum()),
        "safe_b_only": int((~sa & sb).sum()),
        "safe_neither": int((~sa & ~sb).sum()),
    }
    for k in ("fuel", "completion"):
        if k in pa and k in pb:
            d = pa[k].astype(np.float64) - pb[k].astype(np.float64)
            out[f"{k}_a_mean"] = float(pa[k].mean())
            out[f"{k}_b_mean"] = float(pb[k].mean())
            out[f"{k}_diff_mean"] = float(d.mean())
            out[f"{k}_diff_se"] = _se(d)
            out[f"{k}_a_lower_rate"] = float((d < 0).mean())
            both = sa & sb  # on the cases both keep safe: not biased by where one stops
            out[f"{k}_diff_mean_safe_both"] = float(d[both].mean()) if both.any() else None
            out[f"{k}_diff_se_safe_both"] = _se(d[both]) if both.any() else None
    return out
