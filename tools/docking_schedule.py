"""A hand-written gain schedule on docking: what scheduling can do, without learning.

Reads the TRUE state (a probe of the filter, not a deployable policy) and sets, each step,

- the class-K gains, log-interpolated from `far` (beyond `d_far` m from the chief) to
  `near` (inside `d_near` m);
- the CLF gain: `cv_hi` while the speed is below `v_cap` (accelerate) or above the guidance
  law's `r / 10 s` (brake along the law), `cv_lo` otherwise (coast).

It runs on the tuning bank with the CLF enforced (`filter.slack_weight=1e6`), as the Results
page's table (docs/results.md, "Docking with the CLF enforced"):

```
python tools/docking_schedule.py --v-cap 3.5
python tools/docking_schedule.py --v-cap 2.5 --task docking_adversarial
```
"""

from __future__ import annotations

import argparse
import json

import torch
from omegaconf import OmegaConf
from tensordict.nn import TensorDictModuleBase

from safe_metarl import keys
from safe_metarl.algos.common import make_base_env
from safe_metarl.api import env_config
from safe_metarl.evaluation.rollout import run_bank
from safe_metarl.transforms.safety_filter import GainCodec


class DistanceSpeedSchedule(TensorDictModuleBase):
    """Gains from the true state's distance and speed, written as the filter's action."""

    def __init__(self, codec, far, near, d_far, d_near, cv_hi, cv_lo, v_cap):
        super().__init__()
        self.in_keys, self.out_keys = [keys.STATE], [keys.ACTION]
        self.codec = codec
        self.far = torch.tensor(far, dtype=torch.float64).log()
        self.near = torch.tensor(near, dtype=torch.float64).log()
        self.d_far, self.d_near = d_far, d_near
        self.cv_hi, self.cv_lo, self.v_cap = cv_hi, cv_lo, v_cap

    def forward(self, td):
        x = td.get(keys.STATE)
        speed, dist = x[:, 2:4].norm(dim=-1), x[:, :2].norm(dim=-1)
        w = ((self.d_far - dist) / (self.d_far - self.d_near)).clamp(0, 1).unsqueeze(-1)
        theta = torch.exp(self.far + (self.near - self.far) * w)
        fast = (speed > dist / 10.0) | (speed < self.v_cap)
        cv = torch.where(fast, self.cv_hi, self.cv_lo).to(torch.float64)
        (t0, t1), (c0, c1) = self.codec.theta_log, self.codec.cv_log
        a_theta = 2 * (theta.log() - t0) / (t1 - t0) - 1
        a_cv = 2 * (cv.log() - c0) / (c1 - c0) - 1
        td.set(keys.ACTION, torch.cat([a_theta, a_cv.unsqueeze(-1)], -1).float())
        return td


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="docking", choices=["docking", "docking_adversarial"])
    ap.add_argument("--far", type=float, nargs=3, default=[1.0, 0.3, 0.3])
    ap.add_argument("--near", type=float, nargs=3, default=[3.0, 3.0, 0.3])
    ap.add_argument("--d-far", type=float, default=60.0)
    ap.add_argument("--d-near", type=float, default=20.0)
    ap.add_argument("--cv-hi", type=float, default=3.0)
    ap.add_argument("--cv-lo", type=float, default=0.01)
    ap.add_argument("--v-cap", type=float, default=3.5)
    ap.add_argument("--horizon", type=int, default=None)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--bank-seed", type=int, default=777)
    a = ap.parse_args()
    torch.set_num_threads(1)
    extra = {"horizon": a.horizon} if a.horizon else {}
    cfg = env_config(a.task, slack_weight=1e6, **extra)
    cfg.eval = OmegaConf.create(
        {"episodes": a.episodes, "bank_seed": a.bank_seed, "bank_file": None}
    )
    system = make_base_env(cfg.task, 1, 0).system
    codec = GainCodec(
        system,
        orders=2,
        theta_range=tuple(cfg.task.theta_range),
        cv_range=tuple(cfg.task.cv_range),
    )
    policy = DistanceSpeedSchedule(
        codec, a.far, a.near, a.d_far, a.d_near, a.cv_hi, a.cv_lo, a.v_cap
    )
    summary, _, _ = run_bank(cfg, policy, progress=False)
    keep = ("safe_rate", "qp_failure_rate", "completion_rate", "fuel_mean", "tof_mean")
    print(json.dumps({k: summary.get(k) for k in keep}, indent=1))


if __name__ == "__main__":
    main()
