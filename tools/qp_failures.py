"""Where a task's fixed gains end in a failed QP: per failing episode the step, the QP
status, the margins, the hierarchy values, the true barriers, state and control there.

```
python tools/qp_failures.py --task inspection --episodes 50 --bank-seed 99 --noise false \
    --out results/probes/sun_barrier/angle_noiseoff_50_seed99.json task.settings.sun_barrier=angle
```

Extra arguments are Hydra overrides (the margin is on: `filter.margin=da`). Used in
session 10 to find the inspection failures at the Sun barrier's kink
(`docs/scenarios/inspection.md`, "The Sun barrier's kink").
"""

from __future__ import annotations

import argparse
import json
import time

from hydra import compose, initialize_config_module

from safe_metarl import keys
from safe_metarl.evaluation.rollout import fixed_policy, run_bank
from safe_metarl.runtime import configure_process

RECORDED = (
    ("next", keys.MARGIN),
    ("next", keys.ICCBF),
    ("next", keys.BARRIER_TRUE),
    keys.STATE,
    ("next", keys.CONTROL),
    ("next", keys.THRUST),
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="inspection")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--bank-seed", type=int, default=99)
    ap.add_argument("--noise", default="false")
    ap.add_argument("--out", required=True)
    ap.add_argument("overrides", nargs="*")
    a = ap.parse_args()
    configure_process({"threads": 1})  # one thread, the tuned allocator
    over = [f"task={a.task}", f"task.noise={a.noise}", "filter.margin=da", "progress=false",
            f"eval.episodes={a.episodes}", f"eval.bank_seed={a.bank_seed}", *a.overrides]  # fmt: skip
    with initialize_config_module("safe_metarl.conf", version_base=None):
        cfg = compose("config", overrides=over)
    t = time.time()
    summary, _, ro = run_bank(cfg, fixed_policy(cfg), progress=False)
    st = ro.get(("next", keys.QP_STATUS)).reshape(a.episodes, -1)
    out = {"overrides": over, "seconds": time.time() - t, "failures": []}
    out.update({k: summary.get(k) for k in ("qp_failure_rate", "safe_rate", "fuel_mean",
                                            "completion_rate")})  # fmt: skip
    have = ro.keys(include_nested=True)
    for e in range(a.episodes):
        bad = (st[e] != 0).nonzero()
        if len(bad) == 0:
            continue
        k = int(bad[0])
        row = {"episode": e, "step": k, "qp_status": int(st[e, k])}
        for key in RECORDED:
            if key in have:
                name = "/".join(key) if isinstance(key, tuple) else key
                row[name] = ro.get(key)[e, k].tolist()
        if k > 0:
            row["margin_prev"] = ro.get(("next", keys.MARGIN))[e, k - 1].tolist()
            row["iccbf_prev"] = ro.get(("next", keys.ICCBF))[e, k - 1].tolist()
        out["failures"].append(row)
    with open(a.out, "w") as f:
        json.dump(out, f, indent=1)
    print(f"{len(out['failures'])} of {a.episodes} failed; wrote {a.out}")


if __name__ == "__main__":
    main()
