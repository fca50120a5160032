"""Where and why a docking policy's episodes fail, from an evaluation's `trajectories.npz`.

Prints each failed episode (the step it ended, the distance to the chief, the speed, the
barrier values, the initial `p_y`), then the failure rate by band of the initial `p_y`
(the bands of `tools/docking_sides.py`) and by tercile of the thrust-to-mass ratio
`u_max / m`, the hidden parameter a policy that assumes the nominal one gets wrong:

```
python -m safe_metarl.evaluate run_dir=DIR save_trajectories=true out_dir=OUT
python tools/docking_failures.py OUT/trajectories.npz
```
"""

from __future__ import annotations

import argparse

import numpy as np

BANDS = ((-20.0, -5.0), (-5.0, 0.0), (0.0, 5.0), (5.0, 20.0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("npz", help="trajectories.npz of a docking evaluation")
    a = ap.parse_args()
    d = np.load(a.npz)
    if str(d["task"]) not in ("docking", "docking_adversarial"):
        raise SystemExit(f"{a.npz}: a {d['task']} evaluation, not docking")
    failed = ~d["episode_safe_continuous"]
    length, state, h = d["episode_length"], d["state"], d["h"]
    names = list(d["barrier_names"])
    dt = float(d["dt"])
    print(f"{int(failed.sum())} of {failed.size} episodes not safe (continuous)")
    for i in np.flatnonzero(failed):
        k = int(length[i]) - 1
        x = state[i, k]
        hs = ", ".join(f"{n} {v:.2f}" for n, v in zip(names, h[i, k]))
        print(
            f"  episode {i}: ends at {k * dt:5.1f} s, {np.hypot(*x[:2]):6.1f} m at "
            f"{np.hypot(*x[2:4]):.2f} m/s ({hs}); started at p_y {state[i, 0, 1]:+.1f} m; "
            f"QP failure {bool(d['episode_qp_failure'][i])}"
        )
    py0 = state[:, 0, 1]
    for lo, hi in BANDS:
        m = (py0 >= lo) & (py0 < hi)
        print(f"p_y in [{lo:+g}, {hi:+g}) m: {int(failed[m].sum())} of {int(m.sum())} failed")
    ratio = d["u_max"] / d["mass"]
    edges = np.quantile(ratio, [0, 1 / 3, 2 / 3, 1])
    for j in range(3):
        m = (ratio >= edges[j]) & (ratio <= edges[j + 1])
        print(
            f"u_max / m in [{edges[j]:.4f}, {edges[j + 1]:.4f}] m/s^2: "
            f"{int(failed[m].sum())} of {int(m.sum())} failed"
        )


if __name__ == "__main__":
    main()
