"""Docking policies under the two failure protocols: what a failed QP costs, measured.

Our episodes end at the first failed QP (`task.settings.qp_failure=terminate`, nothing
certifies the rest of the episode) and count as unsafe. The reference code applied its
control whether the QP solved or not and counted only a negative barrier
(`qp_failure=continue`: the filter's best-effort control is applied, the failure recorded
and penalised). This runs trained policies (their run directories), the study's fixed
gains and the teacher (`--baselines`, with the first run's config) on the same bank
under one `--protocol` (`ours`: the run's settings; `continue`: failed QPs do not end
the episode; `reference`: also the reference's success rule `task.settings.success=clf`
and its filter on the true state, `filter.state_source=true`), the run's own settings
otherwise, and writes one JSON row each:

```
python tools/protocols.py results/study/ppo/*/docking/seed0 --baselines \\
    --protocol reference --out results/protocols/docking.json
```

The rows keep the bank's per-protocol metrics: `safe_rate` (no failed QP, no violation),
`h_safe_rate` (no negative barrier at a sample, the paper's "safe"), its continuous
version, `qp_failure_rate`, `qp_failure_steps_mean`, `completion_rate` (docked, 3 m)
and the reference's own success rule (`ref_success_mean`: the CLF below `rho_V`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from omegaconf import OmegaConf, open_dict

from safe_metarl.algos.common import make_codec
from safe_metarl.algos.teachers import DockingSchedule, DockingScheduleOptions
from safe_metarl.evaluate import load_run
from safe_metarl.evaluation.rollout import fixed_policy, run_bank
from safe_metarl.runtime import configure_process

KEEP = (
    "safe_rate",
    "h_safe_rate",
    "h_safe_rate_continuous",
    "qp_failure_rate",
    "qp_failure_steps_mean",
    "violation_rate",
    "completion_rate",
    "tof_mean",
    "ref_success_mean",
    "ref_safe_mean",
    "ref_tof_mean",
    "fuel_mean",
    "ref_fuel_mean",
)


#: the protocols: ours (the run's settings), `continue` (a failed QP does not end the
#: episode) and the reference code's whole protocol (also its success rule and its filter
#: on the true state)
PROTOCOLS = {
    "ours": {},
    "continue": {"qp_failure": "continue"},
    "reference": {"qp_failure": "continue", "success": "clf", "state_source": "true"},
}


def _protocol(cfg, protocol: str, episodes: int, bank_seed: int | None):
    cfg = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    p = PROTOCOLS[protocol]
    with open_dict(cfg):
        for k in ("qp_failure", "success"):
            if k in p:
                cfg.task.settings[k] = p[k]
        if "state_source" in p:
            cfg.filter.state_source = p["state_source"]
        cfg.eval.episodes = episodes
        if bank_seed is not None:
            cfg.eval.bank_seed = bank_seed
        cfg.eval.bank_file = None
    return cfg


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="*", help="training run directories")
    ap.add_argument("--baselines", action="store_true", help="also the fixed gains, teacher")
    ap.add_argument("--protocol", default="continue", choices=list(PROTOCOLS))
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--bank-seed", type=int, default=None, help="default: the run's")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    if not a.runs:
        ap.error("give at least one run directory (its config is the baselines' too)")
    configure_process({"threads": 1})  # one thread, the tuned allocator
    out = Path(a.out)
    rows = json.loads(out.read_text()) if out.exists() else {}
    todo = []
    for run in a.runs:
        cfg, actor = load_run(Path(run))
        todo.append((str(run), cfg, actor))
    if a.baselines:
        cfg = todo[0][1]
        todo.append(("fixed gains", cfg, fixed_policy(cfg)))
        teacher = DockingSchedule(make_codec(cfg.task), DockingScheduleOptions())
        todo.append(("teacher docking_schedule", cfg, teacher))
    for name, cfg, policy in todo:
        pc = _protocol(cfg, a.protocol, a.episodes, a.bank_seed)
        summary, _, _ = run_bank(pc, policy, progress=False)
        row = {k: summary.get(k) for k in KEEP}
        row.update(
            {"protocol": a.protocol, "episodes": a.episodes, "bank_seed": summary["bank_seed"]}
        )
        rows[f"{name} | {a.protocol}"] = row
        print(
            name,
            a.protocol,
            json.dumps({k: round(v, 3) for k, v in row.items() if isinstance(v, float)}),
            flush=True,
        )
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(rows, indent=1, sort_keys=True) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
