"""Docking success by where the chaser starts relative to the turning cone axis.

The port spins at +0.6 deg/s, so a chaser that starts at `p_y < 0` must chase an axis that
moves away from it. This runs the teacher and trained policies on the first cases of the
evaluation bank (the first run's config: the study's docking rules) and prints the docked
rate per band of the initial `p_y`:

```
python tools/docking_sides.py results/study/ppo/mlp/docking/seed0 --episodes 200
```
"""

from __future__ import annotations

import argparse
from pathlib import Path

from omegaconf import open_dict

from safe_metarl import keys
from safe_metarl.algos.common import make_codec
from safe_metarl.algos.teachers import DockingSchedule, DockingScheduleOptions
from safe_metarl.evaluate import load_run
from safe_metarl.evaluation.rollout import run_bank
from safe_metarl.runtime import configure_process

BANDS = ((-20.0, -5.0), (-5.0, 0.0), (0.0, 5.0), (5.0, 20.0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", help="training run directories (docking)")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--no-teacher", action="store_true")
    a = ap.parse_args()
    configure_process({"threads": 1})  # one thread, the tuned allocator
    loaded = [(run, *load_run(Path(run))) for run in a.runs]
    cfg0 = loaded[0][1]
    todo = [(run, cfg, actor) for run, cfg, actor in loaded]
    if not a.no_teacher:
        teacher = DockingSchedule(make_codec(cfg0.task), DockingScheduleOptions())
        todo.insert(0, ("teacher docking_schedule", cfg0, teacher))
    for name, cfg, policy in todo:
        with open_dict(cfg):
            cfg.eval.episodes = a.episodes
            cfg.eval.bank_file = None
        summary, per, rollout = run_bank(cfg, policy, progress=False)
        py0 = rollout.get(keys.STATE)[:, 0, 1]
        docked = per["completion"].double()
        cells = []
        for lo, hi in BANDS:
            m = (py0 >= lo) & (py0 < hi)
            rate = f"{100 * float(docked[m].mean()):.1f} %" if bool(m.any()) else "--"
            cells.append(f"p_y in [{lo:g}, {hi:g}) m: {int(m.sum())} cases, {rate}")
        print(
            f"{name}: {100 * summary['completion_rate']:.1f} % docked, "
            f"{100 * summary['safe_rate']:.1f} % safe; docked by start: " + "; ".join(cells)
        )


if __name__ == "__main__":
    main()
