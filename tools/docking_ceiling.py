"""The physics' ceiling on a docking bank: which cases any controller could dock, how fast,
and with how little fuel (`safe_metarl.evaluation.ceiling`: one convex problem per case,
with the case's true parameters, no noise, the cone at every sample).

```
python tools/docking_ceiling.py --episodes 500 --bank-seed 2026 \\
    --out results/probes/docking_ceiling/bank2026.json
```

The bands of the initial `p_y` are those of `tools/docking_sides.py`, which prints the
trained policies' docked rate on the same cases, for a side-by-side reading.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from safe_metarl.envs.docking import DockingEnv, default_settings
from safe_metarl.evaluation.bank import EvalBank
from safe_metarl.evaluation.ceiling import Undecided, docking_plan, min_steps_to_dock

#: where the cases start across the cone (m; the side the cone turns away from is p_y < 0),
#: the bands of tools/docking_sides.py
SIDES = ((-20.0, -5.0), (-5.0, 0.0), (0.0, 5.0), (5.0, 20.0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--bank-seed", type=int, default=2026)
    ap.add_argument("--out", default=None, help="write the per-case results here (JSON)")
    a = ap.parse_args()
    s = default_settings()
    env = DockingEnv(1, settings=s, seed=0)
    bank = EvalBank.draw(env, size=a.episodes, seed=a.bank_seed)
    kw = dict(dt=s.dt, dock_radius=s.dock_radius, dock_speed=s.dock_speed)
    t0 = time.time()
    rows = []
    for i in range(len(bank)):
        x0 = bank.x0[i].numpy()
        p = {k: float(v[i]) for k, v in bank.params.items()}
        try:
            n_min, status = min_steps_to_dock(x0, p, s.horizon, **kw), "decided"
        except Undecided as err:
            n_min, status = None, str(err)
        least = docking_plan(x0, p, s.horizon, minimize_fuel=True, **kw) if n_min else None
        rows.append({"py0": float(x0[1]), "accel": p["u_max"] / p["mass"], "status": status,
                     "min_time": None if n_min is None else n_min * s.dt,
                     "min_fuel": None if least is None else least.fuel,
                     "min_fuel_status": None if least is None else least.status})  # fmt: skip
        if (i + 1) % 50 == 0:
            print(f"{i + 1}/{len(bank)} cases, {time.time() - t0:.0f} s", flush=True)
    ok = [r for r in rows if r["min_time"] is not None]
    tmin = np.array([r["min_time"] for r in ok])
    fuel = np.array([r["min_fuel"] for r in ok if r["min_fuel"] is not None])

    def stats(name, v):
        if len(v) == 0:  # nothing to summarise: say so rather than fail
            return {f"{name}_mean": None, f"{name}_min": None, f"{name}_max": None}
        return {f"{name}_mean": float(v.mean()), f"{name}_min": float(v.min()),
                f"{name}_max": float(v.max())}  # fmt: skip

    summary = {
        "episodes": len(rows), "bank_seed": a.bank_seed, "horizon_s": s.horizon * s.dt,
        "dockable_rate": len(ok) / len(rows),
        "undecided": sum(r["status"] != "decided" for r in rows),
        **stats("min_time", tmin), **stats("min_fuel", fuel), "min_fuel_defined": len(fuel),
        "seconds": time.time() - t0,
    }  # fmt: skip
    py0 = np.array([r["py0"] for r in rows])
    sides = []
    for lo, hi in SIDES:
        sel = [r for r in ok if lo <= r["py0"] < hi]
        sides.append({"py0": [lo, hi], "cases": int(((py0 >= lo) & (py0 < hi)).sum()),
                      "min_time_mean": float(np.mean([r["min_time"] for r in sel])) if sel else None})  # fmt: skip
    summary["by_side"] = sides
    print(json.dumps(summary, indent=1))
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps({"summary": summary, "cases": rows}, indent=1))


if __name__ == "__main__":
    main()
