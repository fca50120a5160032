"""A hand-written docking teacher on a bank: what scheduling (or guidance) can do, without learning.

Runs the library's teacher `docking_schedule` (`safe_metarl.algos.teachers.DockingSchedule`,
the one `algo.clone.teacher=docking_schedule` clones) on a bank with the CLF enforced
(`filter.slack_weight=1e6`); see its docstring for the rule. `--teacher docking_guidance`
runs the nominal-thrust teacher instead (`DockingGuidance`, with `task.nominal_control=true`
and the shared slack weight 100: the CLF is not what brings the chaser in). By default it reads the
measured state, as a policy would; `--true-state` reads the true state (a probe of the
filter, not a deployable policy). `--noise 0` and `--margin none` switch those off.

```
python tools/docking_schedule.py                      # the teacher's defaults
python tools/docking_schedule.py --set v_cap=2.5 --task docking_adversarial --horizon 1000
python tools/docking_schedule.py --teacher docking_guidance --episodes 500 --bank-seed 2026
```
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from omegaconf import OmegaConf

from safe_metarl import keys
from safe_metarl.algos.common import make_codec
from safe_metarl.algos.teachers import (
    DockingGuidance,
    DockingGuidanceOptions,
    DockingSchedule,
    DockingScheduleOptions,
)
from safe_metarl.api import env_config
from safe_metarl.evaluation.rollout import run_bank
from safe_metarl.runtime import configure_process
from safe_metarl.systems.docking import BARRIER_FORMS


def _value(text: str):
    v = json.loads(text)
    return [float(x) for x in v] if isinstance(v, list) else float(v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="docking", choices=["docking", "docking_adversarial"])
    ap.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="teacher options (the fields of DockingScheduleOptions or DockingGuidanceOptions)",
    )
    ap.add_argument(
        "--teacher", default="docking_schedule", choices=["docking_schedule", "docking_guidance"]
    )
    ap.add_argument(
        "--slack-weight",
        type=float,
        default=None,
        help="filter.slack_weight (default: 1e6 for the schedule, 100 for the guidance)",
    )
    ap.add_argument("--horizon", type=int, default=None)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--bank-seed", type=int, default=777)
    ap.add_argument("--noise", type=int, default=1, choices=[0, 1])
    ap.add_argument("--margin", default="da", choices=["da", "none"])
    ap.add_argument("--true-state", action="store_true")
    ap.add_argument("--barrier", default="cosine", choices=list(BARRIER_FORMS))
    ap.add_argument(
        "--filter-substeps", type=int, default=1, help="filter.substeps: QPs per policy step"
    )
    ap.add_argument("--json", default=None, help="also write the summary here")
    a = ap.parse_args()
    if a.json:  # before the rollout: a missing folder must not cost a finished run
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    configure_process({"threads": 1})  # one thread, the tuned allocator
    extra = {"horizon": a.horizon} if a.horizon else {}
    guidance = a.teacher == "docking_guidance"
    slack = a.slack_weight if a.slack_weight is not None else (100.0 if guidance else 1e6)
    if guidance:
        extra["nominal_control"] = True
    cfg = env_config(
        a.task,
        noise=bool(a.noise),
        barrier=a.barrier,
        filter={"slack_weight": slack, "margin": a.margin, "substeps": a.filter_substeps},
        **extra,
    )
    cfg.eval = OmegaConf.create(
        {"episodes": a.episodes, "bank_seed": a.bank_seed, "bank_file": None}
    )
    opts = {k: _value(v) for k, v in (item.split("=", 1) for item in a.set)}
    key = keys.STATE if a.true_state else keys.STATE_MEASURED
    codec = make_codec(cfg.task)
    if guidance:
        policy = DockingGuidance(codec, DockingGuidanceOptions(**opts), state_key=key)
    else:
        policy = DockingSchedule(codec, DockingScheduleOptions(**opts), state_key=key)
    summary, _, _ = run_bank(cfg, policy, progress=False)
    keep = ("safe_rate", "qp_failure_rate", "completion_rate", "fuel_mean", "tof_mean")
    out = {k: summary.get(k) for k in keep}
    print(json.dumps(out, indent=1))
    if a.json:
        record = {"args": vars(a), "summary": summary}
        with open(a.json, "w") as fh:
            json.dump(record, fh, indent=1, default=float)


if __name__ == "__main__":
    main()
